"""POST /v1/localize on a real trained localizer (issue 17): answers on the active map,
sessions smoothed across two API workers through a real Redis, bad frames, roles, staleness.
"""

import io
import json
import math
import struct
import uuid
import zlib
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.main import create_app
from app.models import ModelState, ModelVersion
from app.server import serve_in_thread
from ml import infer
from ml.data.frames import FrameStore
from ml.geo import heading_rad_to_bearing_deg
from ml.roadmap.mapjson import road_map_from_json
from ml.train import TrainConfig, train
from tests.app.serving_world import (
    Registered,
    Served,
    copy_tree,
    direct_localizer,
    export_run,
    first_localized_frame,
    frame_png,
    new_map_version,
    register,
)
from tests.conftest import FleetKeys

REDIS_URL = "redis://127.0.0.1:6379/0"


def post_frame(
    client: httpx.Client,
    fleet: FleetKeys,
    area_id: str,
    png: bytes,
    *,
    session: str | None = None,
    t_s: float | None = None,
    role: str = "driver",
    name: str = "frame.png",
    media_type: str = "image/png",
    smoothing: str | None = None,
) -> httpx.Response:
    data: dict[str, Any] = {"area_id": area_id}
    if session is not None:
        data["session"] = session
    if smoothing is not None:
        data["smoothing"] = smoothing
    if t_s is not None:
        data["t_s"] = str(t_s)
    return client.post(
        "/v1/localize",
        files={"frame": (name, png, media_type)},
        data=data,
        headers=fleet.headers(role),
    )


def test_localize_answers_as_the_model_does(
    http: httpx.Client,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    """Without a session, each answer is the net's own decoded dot projected onto the map
    (ml.infer on the same frame): localized exactly when the net found a dot near a road."""
    model, road_map, frame = direct_localizer(served)
    projector = infer.smoothing_projector(road_map)
    store = FrameStore(served.seen_frames)
    localized = 0
    for i in range(0, len(store), 10):
        rgb = np.asarray(store[i][0])
        r = post_frame(http, fleet, reg.area_id, frame_png(store, i))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["model"]["id"] == reg.models["localizer"]
        assert (body["map_version"], body["stale"], body["smoothed"]) == (1, False, False)
        raw = infer.localize_frame(model, rgb)
        want = infer.smooth_history([infer.Observation.of(0.0, raw.estimate)], road_map, projector)
        assert body["localized"] == want.valid
        assert body["confidence"] == pytest.approx(raw.confidence, abs=1e-3)
        if not body["localized"]:
            reason = "off_map" if raw.estimate.valid else "no_dot_found"
            assert body["reason"] == reason and body["position"] is None
            continue
        localized += 1
        pos = body["position"]
        assert (pos["x_m"], pos["y_m"]) == pytest.approx((want.x_m, want.y_m), abs=1e-2)
        lat, lon = frame.to_wgs84(want.x_m, want.y_m)
        assert (pos["lat"], pos["lon"]) == pytest.approx((float(lat), float(lon)), abs=1e-6)
        assert body["reason"] is None and body["segment"]
        assert 0 <= body["heading_deg"] < 360 and body["dist_along_m"] >= 0
    assert localized > 0


@pytest.mark.parametrize("smoothing", ["ours4", "ours3"])
def test_session_smoothing_is_shared_by_two_workers_through_redis(
    settings: Settings,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
    smoothing: str,
) -> None:
    """Frames of one session alternate between two app instances sharing a Redis; a third
    instance, with its sessions in its own process, gets the same session's frames alone.
    With the state in Redis the two workers answer exactly as the lone one (Ours4 too: its
    particles travel in the session, their random stream seeded by the session), and the
    session's history grows by one on whichever worker a frame lands."""
    store = FrameStore(served.seen_frames)
    session = uuid.uuid4().hex
    redis_settings = settings.model_copy(update={"cache_url": REDIS_URL})
    with (
        serve_in_thread(create_app(redis_settings)) as url_a,
        serve_in_thread(create_app(redis_settings)) as url_b,
        serve_in_thread(create_app(settings)) as url_alone,
        httpx.Client(base_url=url_a, timeout=60) as a,
        httpx.Client(base_url=url_b, timeout=60) as b,
        httpx.Client(base_url=url_alone, timeout=60) as alone,
    ):
        # Start where the net places the car on a road, then 1 s apart for 10 s: every
        # frame stays in the session's history (HISTORY_S).
        start = first_localized_frame(served, store)
        localized = 0
        for k, i in enumerate(range(start, start + 50, 5)):
            png, t_s = frame_png(store, i), float(store[i][2])
            worker = a if k % 2 == 0 else b
            got = post_frame(
                worker, fleet, reg.area_id, png, session=session, t_s=t_s, smoothing=smoothing
            )
            want = post_frame(
                alone, fleet, reg.area_id, png, session=session, t_s=t_s, smoothing=smoothing
            )
            assert got.status_code == want.status_code == 200, got.text
            g, w = got.json(), want.json()
            assert g["frames_in_session"] == w["frames_in_session"] == k + 1
            assert g["smoothed"] == (k > 0) and g["smoothing"] == smoothing
            assert g == w
            localized += g["localized"]
        assert localized > 0
        # The same frame sent again (a retry) is answered as the first time: Ours4 redoes
        # its step from the state before it instead of weighing the frame twice.
        again = post_frame(
            b, fleet, reg.area_id, png, session=session, t_s=t_s, smoothing=smoothing
        )
        assert again.json() == g


def test_in_process_sessions_are_per_worker(
    settings: Settings,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    """The control for the Redis test: without a shared cache, a session's frames on the
    other worker start a history of their own."""
    store = FrameStore(served.test_frames)
    session = uuid.uuid4().hex
    with (
        serve_in_thread(create_app(settings)) as url_a,
        serve_in_thread(create_app(settings)) as url_b,
        httpx.Client(base_url=url_a, timeout=60) as a,
        httpx.Client(base_url=url_b, timeout=60) as b,
    ):
        counts = [
            post_frame(
                c, fleet, reg.area_id, frame_png(store, i), session=session, t_s=float(i)
            ).json()["frames_in_session"]
            for i, c in enumerate((a, b, a, b))
        ]
    assert counts == [1, 1, 2, 2]


def _png(width: int, height: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (width, height), (90, 90, 90)).save(buf, format="PNG")
    return buf.getvalue()


def _png_header(width: int, height: int) -> bytes:
    """A PNG claiming width x height with hardly any pixel data behind the header."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def test_bad_frames_are_clear_4xx(http: httpx.Client, fleet: FleetKeys, reg: Registered) -> None:
    cases = [
        (b"", "empty_frame", 400),
        (b"certainly not a picture", "not_an_image", 415),
        (_png(5000, 20), "frame_size_out_of_range", 422),
        (_png(8, 8), "frame_size_out_of_range", 422),
        (_png(160, 90)[:60], "corrupt_image", 422),  # truncated: the header only
        (_png_header(100_000, 100_000), "frame_size_out_of_range", 422),  # a "bomb"
        (_png_header(6000, 4000), "frame_size_out_of_range", 422),
    ]
    gif = io.BytesIO()
    Image.new("RGB", (160, 90)).save(gif, format="GIF")
    cases.append((gif.getvalue(), "unsupported_image_format", 415))
    for data, code, status in cases:
        r = post_frame(http, fleet, reg.area_id, data)
        assert r.status_code == status, (code, r.text)
        problem = r.json()
        assert r.headers["content-type"].startswith("application/problem+json")
        assert (problem["code"], problem["field"]) == (code, "frame") and problem["fix"]
    r = http.post(
        "/v1/localize",
        files={"frame": ("f.png", _png(160, 90), "image/png")},
        headers=fleet.headers("driver"),
    )
    assert r.status_code == 422 and r.json()["field"] == "body.area_id"
    r = post_frame(http, fleet, reg.area_id, _png(160, 90), session="no spaces allowed")
    assert r.status_code == 422 and r.json()["field"] == "body.session"


def test_roles_and_fleets(
    http: httpx.Client, fleet: FleetKeys, other_fleet: FleetKeys, reg: Registered
) -> None:
    png = _png(160, 90)
    assert http.post("/v1/localize", files={"frame": ("f.png", png)}).status_code == 401
    assert post_frame(http, fleet, reg.area_id, png, role="device").status_code == 403
    assert post_frame(http, fleet, reg.area_id, png, role="admin").status_code == 200
    r = post_frame(http, other_fleet, reg.area_id, png)
    assert r.status_code == 404 and r.json()["code"] == "area_not_found"


def test_stale_after_a_new_map_and_no_active_model(
    http: httpx.Client,
    settings: Settings,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    png = frame_png(FrameStore(served.test_frames), 0)
    first = post_frame(http, fleet, reg.area_id, png).json()
    assert (first["map_version"], first["stale"], first["model"]["stale"]) == (1, False, False)
    new_map_version(settings, fleet, reg)
    later = post_frame(http, fleet, reg.area_id, png).json()
    assert (later["map_version"], later["stale"], later["model"]["stale"]) == (2, True, True)
    assert later["model"]["map_version"] == 1
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    with session_scope(factory) as session:
        model = session.get(ModelVersion, reg.models["localizer"])
        assert model is not None
        model.state = ModelState.retired.value
    r = post_frame(http, fleet, reg.area_id, png)
    assert r.status_code == 409 and r.json()["code"] == "no_active_model"


def test_openapi_documents_the_guidance_and_model_routes() -> None:
    doc = json.loads((Path(__file__).resolve().parents[2] / "openapi" / "openapi.json").read_text())
    paths, schemas = doc["paths"], doc["components"]["schemas"]
    for path, response in (
        ("/v1/localize", "LocalizationRead"),
        ("/v1/navigate", "NavigateRead"),
    ):
        op = paths[path]["post"]
        assert "multipart/form-data" in op["requestBody"]["content"]
        ok = op["responses"]["200"]["content"]["application/json"]["schema"]
        assert ok["$ref"].endswith(f"/{response}")
    assert {"frame", "area_id", "session", "t_s"} <= set(
        schemas["Body_localize_frame_v1_localize_post"]["properties"]
    )
    assert {"frame", "past", "destination"} <= set(
        schemas["Body_navigate_v1_navigate_post"]["properties"]
    )
    for name in ("TrainRequest", "TrainQueued", "ModelVersionRead", "PromoteIn", "HeadlineRead"):
        assert name in schemas
    assert "202" in paths["/v1/areas/{area_id}/train"]["post"]["responses"]


POSENET_OPTIONS = {"method": "posenet15", "posenet_width": 8, "posenet_hidden": 64}


@pytest.fixture(scope="module")
def posenet_run(tmp_path_factory: pytest.TempPathFactory, served: Served) -> Path:
    """A PoseNet 2015 localizer trained for a few steps on the served world, exported as the
    train job exports it (serving.json, ONNX checked against torch)."""
    run = tmp_path_factory.mktemp("posenet") / "run"
    manifest = served.prepared / "manifest.json"
    config = TrainConfig(
        task="localizer",
        task_options={**POSENET_OPTIONS, "manifest": str(manifest)},
        steps=4,
        batch_size=8,
        log_every=0,
    )
    train(config, run)
    export_run(run, served.seen_frames)
    return run


def test_a_posenet_localizer_serves_its_regression(
    http: httpx.Client,
    settings: Settings,
    fleet: FleetKeys,
    served: Served,
    posenet_run: Path,
) -> None:
    """A regression localizer (no dot map) serves: the position and heading are the net's
    regressed pose (decoded as its trainer decodes it, ml.nets.posenet), projected onto the
    map like any frame's estimate; the confidence is exp(-d / 10 m), d its distance to the
    nearest road; a session asking for Ours4 is smoothed with Ours3 (Ours4 reads dot maps)."""
    import torch

    from ml.nets.posenet import decode_pose
    from ml.roadmap.project import MapProjector, ProjectConfig
    from ml.tasks.localizer import grid_pose_norm

    spec = infer.read_serving_spec(posenet_run)
    assert spec["method"] == "posenet15"
    reg = register(settings, fleet, served, runs={"localizer": posenet_run})
    model, road_map, _ = direct_localizer(served, posenet_run)
    module = infer.load_module(posenet_run)
    norm = grid_pose_norm(model.grid)
    roads = MapProjector.build(road_map, ProjectConfig(max_dist_m=math.inf))
    projector = infer.smoothing_projector(road_map)
    store = FrameStore(served.seen_frames)
    outcomes = set()
    for i in range(0, len(store), 40):
        rgb = np.asarray(store[i][0])
        with torch.inference_mode():
            out = module(torch.from_numpy(infer.prepare_rgb(rgb, model.spec.rgb_size_px)))
        xy, heading = decode_pose(out, norm)
        x_m, y_m, heading_rad = float(xy[0, 0]), float(xy[0, 1]), float(heading[0])
        r = post_frame(http, fleet, reg.area_id, frame_png(store, i))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["model"]["config_name"] == "posenet15"
        dist_m = float(roads.project([[x_m, y_m]]).dist_m[0])
        assert body["confidence"] == pytest.approx(math.exp(-dist_m / 10.0), abs=1e-3)
        want = infer.smooth_history(
            [infer.Observation(0.0, x_m, y_m, heading_rad)], road_map, projector
        )
        assert body["localized"] == want.valid
        outcomes.add(body["localized"])
        if not want.valid:
            assert body["reason"] == "off_map"
            continue
        pos = body["position"]
        assert (pos["x_m"], pos["y_m"]) == pytest.approx((want.x_m, want.y_m), abs=0.05)
        bearing = float(heading_rad_to_bearing_deg(want.heading_rad))
        assert body["heading_deg"] == pytest.approx(bearing, abs=0.05)
    session = uuid.uuid4().hex
    for k in range(2):
        png = frame_png(store, k * 5)
        r = post_frame(http, fleet, reg.area_id, png, session=session, t_s=k, smoothing="ours4")
        assert r.status_code == 200, r.text
        assert (r.json()["smoothing"], r.json()["frames_in_session"]) == ("ours3", k + 1)
    assert outcomes, "no frame was posted"


def _pin_output(run: Path, x_m: float, y_m: float, heading_rad: float) -> None:
    """Make the run's PoseNet regress (x_m, y_m, heading_rad) for every frame: its output
    layer's weights zero, its bias that pose in the net's normalised units."""
    import torch

    from ml.tasks.localizer import LocalizerTask
    from ml.train import CHECKPOINT, CONFIG

    # The trainer's own normalisation (ml.tasks.localizer.grid_pose_norm), not the server's.
    task = LocalizerTask.from_options(json.loads((run / CONFIG).read_text())["task_options"])
    norm = task.pose_norm
    state = torch.load(run / CHECKPOINT, map_location="cpu", weights_only=True)
    state["model"]["out.weight"].zero_()
    pose = [
        (x_m - norm.centre_x_m) / norm.half_extent_m,
        (y_m - norm.centre_y_m) / norm.half_extent_m,
        math.cos(heading_rad),
        math.sin(heading_rad),
    ]
    state["model"]["out.bias"].copy_(torch.tensor(pose))
    torch.save(state, run / CHECKPOINT)


def test_a_posenet_on_a_road_is_localized_there(
    http: httpx.Client,
    settings: Settings,
    fleet: FleetKeys,
    served: Served,
    posenet_run: Path,
    tmp_path: Path,
) -> None:
    """The PoseNet pinned to regress a pose on a road (mid-way along a segment, heading along
    it): every frame is localized there, on that segment, with that heading, confidence 1."""
    road_map, frame = road_map_from_json(json.loads((served.prepared / "map.json").read_text()))
    seg_id = sorted(road_map.segments, key=str)[0]
    seg = road_map.segments[seg_id]
    x_m, y_m = (float(v) for v in seg.xy_m(seg.length_m / 2))
    tx, ty = (float(v) for v in seg.tangent(seg.length_m / 2))
    heading_rad = math.atan2(ty, tx)
    pinned = copy_tree(posenet_run, tmp_path / "pinned")
    _pin_output(pinned, x_m, y_m, heading_rad)
    export_run(pinned, served.seen_frames)
    reg = register(settings, fleet, served, runs={"localizer": pinned})
    store = FrameStore(served.seen_frames)
    for i in (0, len(store) // 2):
        body = post_frame(http, fleet, reg.area_id, frame_png(store, i)).json()
        assert body["localized"] and body["segment"] == str(seg_id), body
        assert (body["position"]["x_m"], body["position"]["y_m"]) == pytest.approx(
            (x_m, y_m), abs=0.05
        )
        lat, lon = frame.to_wgs84(x_m, y_m)
        assert (body["position"]["lat"], body["position"]["lon"]) == pytest.approx(
            (float(lat), float(lon)), abs=1e-6
        )
        bearing = float(heading_rad_to_bearing_deg(heading_rad))
        assert body["heading_deg"] == pytest.approx(bearing, abs=0.5)
        assert body["dist_along_m"] == pytest.approx(seg.length_m / 2, abs=0.5)
        assert body["confidence"] == pytest.approx(1.0, abs=1e-3)
