"""POST /v1/localize on a real trained localizer (issue 17): answers on the active map,
sessions smoothed across two API workers through a real Redis, bad frames, roles, staleness.
"""

import io
import json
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
from tests.app.serving_world import (
    Registered,
    Served,
    direct_localizer,
    first_localized_frame,
    frame_png,
    new_map_version,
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
