"""WebSocket /v1/stream on a real uvicorn port with a real WebSocket client (issue 17): who may
open it, answers as /v1/localize and /v1/navigate give them, frames dropped rather than queued
(and counted), bad frames answered on an open socket."""

import base64
import json
import uuid
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from app.config import Settings
from app.main import create_app
from app.server import serve_in_thread
from ml.data.frames import FrameStore
from tests.app.serving_world import (
    Registered,
    Served,
    first_localized_frame,
    frame_png,
)
from tests.conftest import FleetKeys

RECV_TIMEOUT_S = 120  # one frame's inference on 2 loaded cores, with room


@pytest.fixture
def ws_url(base_url: str) -> str:
    return base_url.replace("http://", "ws://") + "/v1/stream"


def _open(url: str, key: str | None = None) -> ClientConnection:
    headers = {"Authorization": f"Bearer {key}"} if key else None
    return connect(url, additional_headers=headers, open_timeout=30, max_size=2**24)


def _recv(ws: ClientConnection) -> dict[str, Any]:
    message = ws.recv(timeout=RECV_TIMEOUT_S)
    assert isinstance(message, str), message
    body: dict[str, Any] = json.loads(message)
    return body


def _start(ws: ClientConnection, area_id: str, **fields: Any) -> dict[str, Any]:
    ws.send(json.dumps({"type": "start", "area_id": area_id, **fields}))
    return _recv(ws)


@pytest.fixture
def started(ws_url: str, fleet: FleetKeys, reg: Registered) -> Iterator[ClientConnection]:
    with _open(ws_url, fleet.driver) as ws:
        ready = _start(ws, reg.area_id)
        assert ready["type"] == "ready", ready
        yield ws


def _refused(ws: ClientConnection, error: dict[str, Any], code: str) -> None:
    """`error` is the server's error message with `code`; then it closes with 1008 and that
    reason."""
    assert error["type"] == "error" and error["problem"]["code"] == code, error
    assert error["problem"]["fix"]
    with pytest.raises(ConnectionClosed) as closed:
        ws.recv(timeout=RECV_TIMEOUT_S)
    assert closed.value.rcvd is not None
    assert (closed.value.rcvd.code, closed.value.rcvd.reason) == (1008, code)


def _json_frame(png: bytes, t_s: float) -> str:
    return json.dumps({"type": "frame", "t_s": t_s, "image": base64.b64encode(png).decode()})


def test_who_may_open_the_stream(
    ws_url: str,
    http: httpx.Client,
    fleet: FleetKeys,
    other_fleet: FleetKeys,
    reg: Registered,
) -> None:
    """The role test of the socket (it is not in the OpenAPI document, so not in
    test_roles.py): no key, an unknown or revoked key and a device key are refused; another
    fleet's driver is told the area does not exist, as /v1/localize says; a driver (header)
    and an admin (key in the start message, as a browser sends it) get `ready`."""
    with _open(ws_url) as ws:
        _refused(ws, _start(ws, reg.area_id), "missing_api_key")
    with _open(ws_url, "nvl_nothere_abc") as ws:
        _refused(ws, _start(ws, reg.area_id), "invalid_api_key")
    made = http.post("/v1/keys", json={"role": "driver"}, headers=fleet.headers("admin")).json()
    revoked = made["key"]
    assert http.delete(f"/v1/keys/{made['id']}", headers=fleet.headers("admin")).status_code == 204
    with _open(ws_url, revoked) as ws:
        _refused(ws, _start(ws, reg.area_id), "invalid_api_key")
    with _open(ws_url, fleet.device) as ws:
        _refused(ws, _start(ws, reg.area_id), "forbidden_role")
    with _open(ws_url, other_fleet.driver) as ws:
        _refused(ws, _start(ws, reg.area_id), "area_not_found")
    with _open(ws_url, other_fleet.driver) as ws:
        _refused(ws, _start(ws, "no-such-area"), "area_not_found")
    with _open(ws_url, fleet.driver) as ws:
        ready = _start(ws, reg.area_id)
        assert ready["type"] == "ready" and ready["area_id"] == reg.area_id
        assert ready["localizer"]["id"] == reg.models["localizer"] and ready["session"]
    with _open(ws_url) as ws:
        assert _start(ws, reg.area_id, key=fleet.admin)["type"] == "ready"
    with _open(ws_url, fleet.driver) as ws:
        ws.send(b"\x89PNG not first")
        _refused(ws, _recv(ws), "start_expected")
    with _open(ws_url, fleet.driver) as ws:
        _refused(ws, _start(ws, reg.area_id, destination="no-such-node"), "node_not_found")


def test_a_key_revoked_mid_stream_ends_it(
    ws_url: str,
    http: httpx.Client,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    made = http.post("/v1/keys", json={"role": "driver"}, headers=fleet.headers("admin")).json()
    png = frame_png(FrameStore(served.seen_frames), 0)
    with _open(ws_url, made["key"]) as ws:
        assert _start(ws, reg.area_id)["type"] == "ready"
        ws.send(png)
        assert _recv(ws)["type"] == "answer"
        gone = http.delete(f"/v1/keys/{made['id']}", headers=fleet.headers("admin"))
        assert gone.status_code == 204
        ws.send(png)
        _refused(ws, _recv(ws), "invalid_api_key")


def _localize(
    http: httpx.Client, fleet: FleetKeys, area_id: str, png: bytes, session: str, t_s: float
) -> dict[str, Any]:
    r = http.post(
        "/v1/localize",
        files={"frame": ("f.png", png, "image/png")},
        data={"area_id": area_id, "session": session, "t_s": str(t_s)},
        headers=fleet.headers("driver"),
    )
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def test_answers_are_what_localize_gives(
    ws_url: str,
    settings: Settings,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    """Frame by frame (each answered before the next is sent: nothing dropped), the
    stream's localization equals /v1/localize's for the same session fed the same frames at
    the same times on another app instance (its sessions in its own process): the same code,
    the same smoothing (Ours4 by default, its particles seeded by the session)."""
    store = FrameStore(served.seen_frames)
    session = uuid.uuid4().hex
    start = first_localized_frame(served, store)
    localized = 0
    with (
        serve_in_thread(create_app(settings)) as control_url,
        httpx.Client(base_url=control_url, timeout=60) as control,
        _open(ws_url, fleet.driver) as ws,
    ):
        assert _start(ws, reg.area_id, session=session)["session"] == session
        for k, i in enumerate(range(start, start + 40, 5)):
            png, t_s = frame_png(store, i), float(store[i][2])
            ws.send(_json_frame(png, t_s))
            answer = _recv(ws)
            assert answer["type"] == "answer", answer
            counts = ("frame_seq", "frames_received", "frames_answered")
            assert [answer[c] for c in counts] == [k + 1] * 3
            assert (answer["dropped_since_last"], answer["dropped_total"]) == (0, 0)
            assert answer["guidance"] is None and answer["guidance_problem"] is None
            got = answer["localization"]
            want = _localize(control, fleet, reg.area_id, png, session, t_s)
            assert got["smoothing"] == "ours4" and got["frames_in_session"] == k + 1
            assert got == want
            localized += got["localized"]
    assert localized > 0


def _chain_end(served: Served) -> str:
    """A node some mapped road enters and none leaves: the end of the driven roads, which
    every road before it reaches."""
    doc = json.loads((served.prepared / "map.json").read_text())
    ends = {r["to_node"] for r in doc["roads"]} - {r["from_node"] for r in doc["roads"]}
    return sorted(ends or {r["to_node"] for r in doc["roads"]})[0]


def test_guidance_to_a_destination(
    ws_url: str,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    """With a destination, answers carry /v1/navigate's content once the session holds 2 s
    of frames (its past frames), and the problem /v1/navigate would answer before."""
    store = FrameStore(served.seen_frames)
    destination = _chain_end(served)
    start = first_localized_frame(served, store)
    guided, problems = [], set()
    with _open(ws_url, fleet.driver) as ws:
        ready = _start(ws, reg.area_id, destination=destination)
        assert ready["destination"] == destination
        for i in range(start, min(start + 60, len(store))):
            ws.send(_json_frame(frame_png(store, i), float(store[i][2])))
            answer = _recv(ws)
            assert answer["type"] == "answer", answer
            if answer["guidance"] is None:
                problems.add(answer["guidance_problem"]["code"])
                continue
            guided.append(answer)
            if len(guided) == 3:
                break
        # Settings switch guidance off from the next frame.
        ws.send(json.dumps({"type": "settings", "destination": None}))
        assert _recv(ws) == {"type": "settings", "destination": None, "smoothing": None}
        ws.send(_json_frame(frame_png(store, i + 1), float(store[i + 1][2])))
        after = _recv(ws)
        assert after["guidance"] is None and after["guidance_problem"] is None
    assert guided, f"no frame was guided: {problems}"
    assert "not_enough_history" in problems  # the first frames: no 2 s of session yet
    assert problems <= {"not_enough_history", "not_localized", "not_on_a_road"}
    for answer in guided:
        nav = answer["guidance"]
        assert nav["localization"] == answer["localization"]
        assert nav["past_frames"] == "session" and nav["route"]["destination"] == destination
        assert nav["model"]["id"] == reg.models["navigator"]
        assert [p["t_s"] for p in nav["trajectory"]] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
        assert len(nav["speed_mps"]) == len(nav["steering_deg"]) == 7


def test_frames_are_dropped_not_queued(
    started: ClientConnection,
    served: Served,
) -> None:
    """30 frames sent at once, faster than inference: fewer than 30 answers, each saying how
    many frames were dropped since the one before; drops + answers = 30, and the newest
    frame is always answered."""
    store = FrameStore(served.seen_frames)
    sent = 30
    for i in range(sent):
        started.send(frame_png(store, i))
    answers = []
    while not answers or answers[-1]["frames_answered"] + answers[-1]["dropped_total"] < sent:
        answer = _recv(started)
        assert answer["type"] == "answer", answer
        answers.append(answer)
    assert len(answers) < sent
    assert sum(a["dropped_since_last"] for a in answers) == sent - len(answers)
    assert answers[-1]["dropped_total"] == sent - len(answers)
    assert answers[-1]["frame_seq"] == sent and answers[-1]["frames_received"] == sent
    seqs = [a["frame_seq"] for a in answers]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert [a["frames_answered"] for a in answers] == list(range(1, len(answers) + 1))
    # Each answer's total is the running sum of the drops each answer reported.
    running = 0
    for a in answers:
        running += a["dropped_since_last"]
        assert a["dropped_total"] == running


def test_bad_frames_get_an_error_and_the_stream_goes_on(
    started: ClientConnection,
    served: Served,
) -> None:
    store = FrameStore(served.seen_frames)
    started.send(b"certainly not a picture")
    error = _recv(started)
    assert error["type"] == "error" and error["frame_seq"] == 1
    assert (error["problem"]["code"], error["problem"]["status"]) == ("not_an_image", 415)
    assert error["problem"]["field"] == "frame" and error["problem"]["fix"]
    assert (error["frames_answered"], error["dropped_since_last"]) == (1, 0)
    started.send(b"")
    assert _recv(started)["problem"]["code"] == "empty_frame"
    started.send("{not json")
    assert _recv(started)["problem"]["code"] == "invalid_message"
    started.send(json.dumps({"type": "frame", "t_s": 1.0, "image": "***"}))
    bad = _recv(started)
    assert (bad["problem"]["code"], bad["problem"]["field"]) == ("invalid_message", "image")
    started.send(json.dumps({"type": "frame", "image": "AAAA"}))
    assert _recv(started)["problem"]["field"] == "t_s"
    started.send(json.dumps({"type": "settings", "smoothing": "kalman"}))
    assert _recv(started)["problem"]["field"] == "smoothing"
    started.send(json.dumps({"type": "start", "area_id": "x"}))
    assert _recv(started)["problem"]["code"] == "already_started"
    started.send(frame_png(store, 0))
    answer = _recv(started)
    assert answer["type"] == "answer" and answer["frame_seq"] == 3
    assert answer["localization"]["model"]["map_version"] == 1


def test_frames_over_the_keys_inference_rate_get_rate_limited(
    settings: Settings, fleet: FleetKeys, reg: Registered, served: Served
) -> None:
    """The stream charges each frame to the key's inference limit, as /v1/localize does:
    with a burst of 2 and a rate of one frame per ~17 minutes, the third frame is refused
    with the limit's problem, and the socket stays open."""
    limited = settings.model_copy(update={"rate_infer_per_s": 0.001, "rate_infer_burst": 2})
    store = FrameStore(served.seen_frames)
    with serve_in_thread(create_app(limited)) as url:
        ws_url = url.replace("http://", "ws://") + "/v1/stream"
        with _open(ws_url, fleet.driver) as ws:
            assert _start(ws, reg.area_id)["type"] == "ready"
            kinds = []
            for i in range(3):
                ws.send(frame_png(store, i))
                kinds.append(_recv(ws))
            assert [k["type"] for k in kinds] == ["answer", "answer", "error"], kinds
            problem = kinds[2]["problem"]
            assert (problem["status"], problem["code"]) == (429, "rate_limited"), problem
            assert problem["fix"]
            assert kinds[2]["frames_answered"] == 3 and kinds[2]["dropped_total"] == 0
            ws.send(json.dumps({"type": "settings", "smoothing": "kalman"}))
            assert _recv(ws)["problem"]["field"] == "smoothing"  # still open
