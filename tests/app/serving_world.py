"""A served area for the inference route tests: a simulated town, prepared as the product's
jobs would (ml.sim.prepared), a localizer (seg) and a navigator (ours) trained on it for a
few dozen steps by the real trainer, exported, and registered as the area's active models.

Built once per test session (`served` fixture, imported by the test modules that use it);
each test then registers it under its own fleet (`register`).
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

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import Area, MapVersion, ModelState, ModelVersion, utcnow
from app.storage import storage_from_settings
from ml import export, infer
from ml.data.frames import FrameStore
from ml.data.record import read_manifest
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


def _export(run_dir: Path, first_frames: Path) -> None:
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
        _export(runs[kind], first)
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


def _put(settings: Settings, key: str, path: Path) -> dict[str, Any]:
    import hashlib

    data = path.read_bytes()
    storage_from_settings(settings).put_bytes(key, data)
    return {
        "storage_key": key,
        "sha256": hashlib.sha256(data).hexdigest(),
        "size_bytes": len(data),
        "media_type": "application/octet-stream",
    }


def register(settings: Settings, fleet: FleetKeys, served: Served) -> Registered:
    """The prepared map as the area's active version 1 and both runs as its active models."""
    doc = json.loads((served.prepared / "map.json").read_text())
    road_map, frame = road_map_from_json(doc)
    xy = np.concatenate([road_map.samples(s)[1] for s in road_map.segments])
    lat, lon = frame.to_wgs84(
        np.array([xy[:, 0].min() - 200, xy[:, 0].max() + 200]),
        np.array([xy[:, 1].min() - 200, xy[:, 1].max() + 200]),
    )
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    with session_scope(factory) as session:
        area = Area(
            fleet_id=fleet.id,
            name="town",
            origin_lat=frame.origin_lat_deg,
            origin_lon=frame.origin_lon_deg,
            min_lat=float(lat[0]),
            min_lon=float(lon[0]),
            max_lat=float(lat[1]),
            max_lon=float(lon[1]),
        )
        session.add(area)
        session.flush()
        version = MapVersion(
            area_id=area.id,
            fleet_id=fleet.id,
            version=1,
            active=True,
            input_sha256="0" * 64,
            node_source="accepted",
            files={
                "map.json": _put(settings, f"test/{area.id}/map.json", served.prepared / "map.json")
            },
            activated_at=utcnow(),
        )
        session.add(version)
        session.flush()
        models = {}
        for kind, run in served.runs.items():
            files = {n: _put(settings, f"test/{area.id}/{kind}/{n}", run / n) for n in RUN_FILES}
            model = ModelVersion(
                fleet_id=fleet.id,
                area_id=area.id,
                kind=kind,
                config_name="seg" if kind == "localizer" else "ours",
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


def new_map_version(settings: Settings, fleet: FleetKeys, reg: Registered) -> None:
    """The same map document as version 2, made active: the models become stale."""
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    with session_scope(factory) as session:
        old = session.get(MapVersion, reg.map_ids[-1])
        assert old is not None
        old.active = False
        session.flush()
        version = MapVersion(
            area_id=reg.area_id,
            fleet_id=fleet.id,
            version=old.version + 1,
            active=True,
            input_sha256="1" * 64,
            node_source="accepted",
            files=dict(old.files),
            activated_at=utcnow(),
        )
        session.add(version)
        session.flush()
        reg.map_ids.append(version.id)


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst
