"""A served area for the inference route tests: a simulated town, prepared as the product's
jobs would (ml.sim.prepared), a localizer (seg) and a navigator (ours) trained on it for a
few dozen steps by the real trainer, exported, and registered as the area's active models.

Built once per test session (`served` fixture, imported by the test modules that use it);
each test then registers it under its own fleet (`register`).

Also the rows every serving test writes as the product's jobs would leave them, in one place
(test_models.py, test_models_train.py, the route tests): stored files (`file_entry`), an
area (`add_area`, `area_around`), its map versions (`add_map_version`, `next_map_version`).
"""

import io
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import Area, MapVersion, ModelState, ModelVersion, utcnow
from app.storage import storage_from_settings
from ml import export, infer
from ml.data.frames import FrameStore
from ml.data.record import read_manifest
from ml.geo import LocalFrame
from ml.roadmap.map import RoadMap
from ml.roadmap.mapjson import road_map_from_json
from ml.sim.prepared import prepare_world
from ml.sim.world import WorldConfig, simulate_world
from ml.train import TrainConfig, train
from tests.conftest import FleetKeys

WORLD = WorldConfig(
    drives=3,
    minutes=1.0,
    seed=11,
    width_px=160,
    height_px=90,
    plan_simulations=30,
    test_share=0.34,
    town="grid",
)
# Small and short, for 2 shared cores: a segmentation localizer on a 64 x 64 output grid
# (a dot there is drawn after a few dozen steps), the paper's navigator for a handful.
LOCALIZER_OPTIONS = {
    "method": "seg",
    "out_width_px": 64,
    "out_height_px": 64,
    "dot_radius_px": 8.0,
    "width": 8,
}
LOCALIZER_STEPS = 120  # fewer leave the dots off the roads (no position to route from)
NAVIGATOR_STEPS = 3
RUN_FILES = ("checkpoint.pt", "config.json", "serving.json", "model.onnx")


@dataclass(frozen=True)
class Served:
    prepared: Path
    runs: dict[str, Path]  # kind -> run folder
    test_frames: Path  # the held-out drive's frames folder
    nodes: list[str]
    # A training drive's frames: a net trained for a few dozen steps finds the dot on a good
    # part of these, and on few held-out frames; the route tests need positions.
    seen_frames: Path


def export_run(run_dir: Path, first_frames: Path) -> None:
    """serving.json and model.onnx (parity-checked against torch), as the train job writes."""
    raw = infer.write_serving_spec(run_dir, first_frames)
    if raw["kind"] == "localizer":
        spec: Any = infer.localizer_spec(raw)
        names = (export.LOCALIZER_INPUTS, export.LOCALIZER_OUTPUTS)
    else:
        spec = infer.navigator_spec(raw)
        names = (export.NAVIGATOR_INPUTS, export.NAVIGATOR_OUTPUTS)
    module = infer.load_module(run_dir)
    export.export_checked(module, infer.example_inputs(spec), *names, run_dir / "model.onnx")


def build_served(root: Path) -> Served:
    simulate_world(WORLD, root / "world")
    manifest = prepare_world(root / "world", root / "prepared", say=lambda message: None)
    records = read_manifest(manifest)
    first = next(r.frames_dir for r in records if r.split == "train")
    runs = {}
    for kind, options, steps in (
        ("localizer", LOCALIZER_OPTIONS, LOCALIZER_STEPS),
        ("navigator", {"method": "ours"}, NAVIGATOR_STEPS),
    ):
        config = TrainConfig(
            task=kind,
            task_options={**options, "manifest": str(manifest)},
            steps=steps,
            batch_size=8,
            log_every=0,
        )
        runs[kind] = root / kind
        train(config, runs[kind])
        export_run(runs[kind], first)
    road_map, _ = road_map_from_json(json.loads((root / "prepared" / "map.json").read_text()))
    test = next(r.frames_dir for r in records if r.split == "test")
    return Served(root / "prepared", runs, test, sorted(road_map.nodes.ids()), first)


def _built(root: Path) -> Served | None:
    """A world build_served finished in root before (its last file written), or None."""
    if not (root / "navigator" / "model.onnx").is_file():
        return None
    records = read_manifest(root / "prepared" / "manifest.json")
    road_map, _ = road_map_from_json(json.loads((root / "prepared" / "map.json").read_text()))
    test = next(r.frames_dir for r in records if r.split == "test")
    first = next(r.frames_dir for r in records if r.split == "train")
    runs = {"localizer": root / "localizer", "navigator": root / "navigator"}
    return Served(root / "prepared", runs, test, sorted(road_map.nodes.ids()), first)


@pytest.fixture(scope="session")
def served(tmp_path_factory: pytest.TempPathFactory) -> Served:
    """Built in a temp folder; NAVLOC_TEST_SERVED_DIR names a folder to build it in once and
    reuse across runs (it takes minutes on 2 shared cores)."""
    keep = os.environ.get("NAVLOC_TEST_SERVED_DIR")
    if keep:
        return _built(Path(keep)) or build_served(Path(keep))
    return build_served(tmp_path_factory.mktemp("served"))


def frame_png(store: FrameStore, i: int) -> bytes:
    rgb, _, _ = store[i]
    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb)).save(buf, format="PNG")
    return buf.getvalue()


@dataclass
class Registered:
    area_id: str
    map_ids: list[str]
    models: dict[str, str]  # kind -> model id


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
    config_names: dict[str, str] | None = None,
) -> Registered:
    """The prepared map as the area's active version 1 and the runs (default: both served
    runs) as its active models."""
    doc = json.loads((served.prepared / "map.json").read_text())
    road_map, frame = road_map_from_json(doc)
    names = {"localizer": "seg", "navigator": "ours", **(config_names or {})}
    with session_scope(db(settings)) as session:
        area = area_around(session, fleet.id, road_map, frame)
        files = {
            "map.json": file_entry(
                settings, f"test/{area.id}/map.json", (served.prepared / "map.json").read_bytes()
            )
        }
        version = add_map_version(session, area, 1, files)
        models = {}
        for kind, run in (runs or served.runs).items():
            files = {
                n: file_entry(settings, f"test/{area.id}/{kind}/{n}", (run / n).read_bytes())
                for n in RUN_FILES
            }
            model = ModelVersion(
                fleet_id=fleet.id,
                area_id=area.id,
                kind=kind,
                config_name=names[kind],
                version=1,
                state=ModelState.active.value,
                map_version_id=version.id,
                map_version=1,
                train_config={"task": kind},
                drive_ids=[],
                annotation_versions={},
                files=files,
                metrics={},
            )
            session.add(model)
            session.flush()
            models[kind] = model.id
        return Registered(area.id, [version.id], models)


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
