"""The served world of the inference route tests: ml/sim/served.py's simulated town with a
localizer (seg) and a navigator (ours) trained on it for a few dozen steps by the real trainer
and exported, registered under each test's fleet by app/served.py as the area's active map and
models, the same code bench/serve.py serves.

Built once per test run (`served`, a session fixture defined for tests/app in its conftest.py);
each test then registers it under its own fleet (`register`, or the `reg` fixture).

Also the rows every serving test writes as the product's jobs would leave them, in one place
(test_models.py, test_models_train.py, the route tests): stored files (`file_entry`), an
area (`add_area`, `area_around`), its map versions (`add_map_version`, `next_map_version`).
"""

import dataclasses
import io
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import Area, MapVersion, utcnow
from app.served import ServedArea, register_served
from app.storage import storage_from_settings
from ml import infer
from ml.data.frames import FrameStore
from ml.geo import LocalFrame
from ml.roadmap.map import RoadMap
from ml.roadmap.mapjson import road_map_from_json
from ml.sim.served import Served, build_served, export_run, served_world
from tests.conftest import FleetKeys

__all__ = ["Served", "export_run"]

Registered = ServedArea  # area id, map version ids (oldest first), kind -> model id


@pytest.fixture(scope="session")
def served(tmp_path_factory: pytest.TempPathFactory) -> Served:
    """Built in a temp folder; NAVLOC_TEST_SERVED_DIR names a folder to build it in once and
    reuse across runs (it takes minutes on 2 shared cores)."""
    keep = os.environ.get("NAVLOC_TEST_SERVED_DIR")
    if keep:
        return served_world(Path(keep))
    return build_served(tmp_path_factory.mktemp("served"))


def frame_png(store: FrameStore, i: int) -> bytes:
    rgb, _, _ = store[i]
    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb)).save(buf, format="PNG")
    return buf.getvalue()


# --------------------------------------------------------------------------- rows


def db(settings: Settings) -> sessionmaker[Session]:
    return make_sessionmaker(make_engine(settings.resolved_database_url))


def file_entry(
    settings: Settings, key: str, data: bytes, media_type: str = "application/octet-stream"
) -> dict[str, Any]:
    """`data` stored under `key`, as the entry a model's or map's `files` holds."""
    import hashlib

    storage_from_settings(settings).put_bytes(key, data)
    return {
        "storage_key": key,
        "sha256": hashlib.sha256(data).hexdigest(),
        "size_bytes": len(data),
        "media_type": media_type,
    }


def add_area(
    session: Session,
    fleet_id: str,
    name: str,
    origin: tuple[float, float],
    bounds: tuple[float, float, float, float],
) -> Area:
    """An area: origin (lat, lon), bounds (min_lat, min_lon, max_lat, max_lon)."""
    area = Area(
        fleet_id=fleet_id,
        name=name,
        origin_lat=origin[0],
        origin_lon=origin[1],
        min_lat=bounds[0],
        min_lon=bounds[1],
        max_lat=bounds[2],
        max_lon=bounds[3],
    )
    session.add(area)
    session.flush()
    return area


def area_around(
    session: Session, fleet_id: str, road_map: RoadMap, frame: LocalFrame, margin_m: float = 200
) -> Area:
    """An area on the map's frame, its bounds the roads' extent and a margin."""
    xy = np.concatenate([road_map.samples(s)[1] for s in road_map.segments])
    lat, lon = frame.to_wgs84(
        np.array([xy[:, 0].min() - margin_m, xy[:, 0].max() + margin_m]),
        np.array([xy[:, 1].min() - margin_m, xy[:, 1].max() + margin_m]),
    )
    return add_area(
        session,
        fleet_id,
        "town",
        (frame.origin_lat_deg, frame.origin_lon_deg),
        (float(lat[0]), float(lon[0]), float(lat[1]), float(lon[1])),
    )


def add_map_version(
    session: Session,
    area: Area,
    version: int = 1,
    files: dict[str, Any] | None = None,
    drive_ids: list[str] | None = None,
    input_sha256: str = "0" * 64,
) -> MapVersion:
    """A map version of the area, made active (the caller deactivates the one before)."""
    row = MapVersion(
        area_id=area.id,
        fleet_id=area.fleet_id,
        version=version,
        active=True,
        input_sha256=input_sha256,
        node_source="accepted",
        files=files or {},
        drive_ids=drive_ids or [],
        activated_at=utcnow(),
    )
    session.add(row)
    session.flush()
    return row


def next_map_version(settings: Settings, map_ids: list[str]) -> None:
    """Version n + 1 of the area's map (the same files), made active; its id appended."""
    with session_scope(db(settings)) as session:
        old = session.get(MapVersion, map_ids[-1])
        assert old is not None
        old.active = False
        session.flush()
        area = session.get(Area, old.area_id)
        assert area is not None
        row = add_map_version(
            session, area, old.version + 1, dict(old.files), input_sha256="1" * 64
        )
        map_ids.append(row.id)


def register(
    settings: Settings,
    fleet: FleetKeys,
    served: Served,
    runs: dict[str, Path] | None = None,
) -> Registered:
    """The prepared map as the area's active version 1 and the runs (default: both served
    runs; their config name is the run's method) as its active models (app/served.py)."""
    chosen = dataclasses.replace(served, runs=runs) if runs is not None else served
    return register_served(settings, fleet.id, chosen)


@pytest.fixture
def reg(settings: Settings, fleet: FleetKeys, served: Served) -> Registered:
    """The served world registered under the test's fleet."""
    return register(settings, fleet, served)


def new_map_version(settings: Settings, fleet: FleetKeys, reg: Registered) -> None:
    """The same map document as version 2, made active: the models become stale."""
    next_map_version(settings, reg.map_ids)


# --------------------------------------------------------------------------- the served nets


def direct_localizer(
    served: Served, run: Path | None = None
) -> tuple[infer.LoadedLocalizer, RoadMap, LocalFrame]:
    """The served localizer (or `run`) and map loaded straight through ml.infer, as the
    runtime does: what the routes' answers are checked against."""
    road_map, frame = road_map_from_json(json.loads((served.prepared / "map.json").read_text()))
    run = run or served.runs["localizer"]
    spec = infer.localizer_spec(infer.read_serving_spec(run))
    model = infer.LoadedLocalizer.build(infer.TorchForward(infer.load_module(run)), spec, road_map)
    return model, road_map, frame


def first_localized_frame(served: Served, store: FrameStore, step: int = 5, room: int = 50) -> int:
    """The first frame (every `step`, `room` frames before the end) the served net places on
    a road (ml.infer on the same frame): a session started there has positions to smooth."""
    model, road_map, _ = direct_localizer(served)
    projector = infer.smoothing_projector(road_map)
    for i in range(0, len(store) - room, step):
        raw = infer.localize_frame(model, np.asarray(store[i][0]))
        first = [infer.Observation.of(0.0, raw.estimate)]
        if infer.smooth_history(first, road_map, projector).valid:
            return i
    raise AssertionError("the served localizer places no frame on a road")


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst
