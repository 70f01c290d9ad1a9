"""The runtime's two inference backends (issue 17): a served model loaded through
app/runtime/models.py with torch and with onnxruntime answers the same real frames the same,
within 1e-4 (the API serves with onnxruntime by default: bench/serve.py measured it faster)."""

from pathlib import Path
from typing import Any

import numpy as np

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import MapVersion
from app.registry import active_model
from app.runtime.maps import MAP_DOCUMENT, MapCache
from app.runtime.models import ModelCache
from app.runtime.service import model_ref
from app.storage import storage_from_settings
from ml import infer
from ml.data.frames import FrameStore
from tests.app.serving_world import (
    Served,
    register,
    served,  # noqa: F401  (the session fixture)
)
from tests.conftest import FleetKeys

TOL = 1e-4
FRAMES = range(10, 60, 5)


def _loaded(settings: Settings, area_id: str, root: Path) -> dict[str, dict[str, Any]]:
    """backend -> kind -> the runtime's loaded model, each backend in its own cache folder."""
    storage = storage_from_settings(settings)
    maps = MapCache(storage)
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    out: dict[str, dict[str, Any]] = {}
    with session_scope(factory) as session:
        for backend in ("torch", "onnx"):
            cache = ModelCache(storage, root / backend, backend)
            out[backend] = {}
            for kind in ("localizer", "navigator"):
                model = active_model(session, area_id, kind)
                assert model is not None and model.map_version_id is not None
                version = session.get(MapVersion, model.map_version_id)
                assert version is not None
                model_map = maps.get(version.id, version.files[MAP_DOCUMENT]["storage_key"])
                out[backend][kind] = (
                    cache.localizer(model_ref(model), model_map)
                    if kind == "localizer"
                    else cache.navigator(model_ref(model), model_map)
                )
                out[backend]["map"] = model_map
    return out


def test_torch_and_onnx_answer_the_same(
    settings: Settings,
    fleet: FleetKeys,
    served: Served,  # noqa: F811
    tmp_path: Path,
) -> None:
    reg = register(settings, fleet, served)
    loaded = _loaded(settings, reg.area_id, tmp_path)
    torch_loc, onnx_loc = loaded["torch"]["localizer"], loaded["onnx"]["localizer"]
    # Each backend really is what it says (not the same object twice).
    assert isinstance(torch_loc.forward, infer.TorchForward)
    assert isinstance(onnx_loc.forward, infer.OnnxForward)
    store = FrameStore(served.seen_frames)
    valid = 0
    for i in FRAMES:
        rgb = np.asarray(store[i][0])
        x = infer.prepare_rgb(rgb, torch_loc.spec.rgb_size_px)
        (a, *_), (b, *_) = torch_loc.forward(x), onnx_loc.forward(x)
        assert a.shape == b.shape and float(np.max(np.abs(a - b))) <= TOL
        ea = infer.localize_frame(torch_loc, rgb).estimate
        eb = infer.localize_frame(onnx_loc, rgb).estimate
        assert ea.valid == eb.valid
        if ea.valid:
            valid += 1
            assert abs(ea.x_m - eb.x_m) <= TOL and abs(ea.y_m - eb.y_m) <= TOL
    # Some frames decode to a position, so the comparison above covered the estimates too.
    assert valid > 0
    torch_nav, onnx_nav = loaded["torch"]["navigator"], loaded["onnx"]["navigator"]
    road_map = loaded["torch"]["map"].road_map
    segment = next(iter(road_map.segments))
    xy = road_map.samples(segment)[1][0]
    pose = (float(xy[0]), float(xy[1]), 0.3)
    for i in FRAMES:
        rgb = np.asarray(store[i][0])
        past = [np.asarray(store[i - k][0]) for k in (3, 6, 9)]
        ta = infer.navigate_frame(torch_nav, road_map, rgb, past, pose, [segment]).traj_m
        tb = infer.navigate_frame(onnx_nav, road_map, rgb, past, pose, [segment]).traj_m
        assert ta.shape == (7, 2) and float(np.max(np.abs(ta - tb))) <= TOL
