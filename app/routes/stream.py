"""WebSocket /v1/stream: localization and guidance for every frame a phone streams (issue 17).

Protocol (JSON text messages and binary messages on one socket):

1. Connect to `/v1/stream`. Authenticate with the same API key as the HTTP routes, either in
   the handshake (`Authorization: Bearer <key>` or `X-API-Key: <key>`, for native apps) or,
   since a browser's WebSocket cannot set headers, as `key` in the start message. Not in the
   URL: a query string ends up in access logs and proxies. The key needs the driver role (or
   admin), and is checked again for every frame: a revoked key ends the stream.
2. The first message is `{"type": "start", "area_id": "...", "session": "...",
   "destination": "...", "smoothing": "ours4", "key": "..."}`: `area_id` is required; the
   rest optional (`session`: as on /v1/localize, a new id is made when absent; `destination`:
   a node to guide to; `smoothing`: ours3 | ours4). The server answers
   `{"type": "ready", "session", "area_id", "destination", "smoothing", "localizer"}`.
   A refused start (no, unknown or revoked key; a role other than driver/admin; an area of
   another fleet or none; no active model; a malformed start) is answered with
   `{"type": "error", "problem": {...}}` (the HTTP problem's shape, `status` included) and
   the socket is closed with code 1008 (policy violation) and the problem's `code` as reason.
   Another fleet's area is `area_not_found`, exactly as on /v1/localize.
3. Then frames, at the phone's rate: a binary message is one JPEG or PNG frame, timed by the
   server's clock at arrival; or `{"type": "frame", "t_s": 12.3, "image": "<base64 JPEG or
   PNG>"}` with the phone's clock. `{"type": "settings", "destination": "..." | null,
   "smoothing": "ours3" | "ours4"}` changes the destination or smoothing from the next frame.
4. Each processed frame is answered with `{"type": "answer", "frame_seq", "t_s",
   "localization": <as /v1/localize>, "guidance": <as /v1/navigate> | null,
   "guidance_problem": <problem> | null, ...counters}`: guidance when a destination is set and
   the frame could be guided (past frames come from the session, so the first ~2 s have
   `not_enough_history`); the problem /v1/navigate would answer otherwise.
   A frame that cannot be processed (not an image, empty, too large) is answered with
   `{"type": "error", "frame_seq", "problem", ...counters}`, and the socket stays open; so is a
   malformed text message (without `frame_seq`), and so is a frame over the key's inference
   rate (`rate_limited`, the limit /v1/localize counts against: NAVLOC_RATE_INFER_PER_S).
5. Frames are never queued: while one frame is processed, a newer one replaces the waiting
   one, which is dropped. Every answer and frame error carries `dropped_since_last` (frames
   dropped since the previous answer or frame error), `dropped_total`, `frames_received` and
   `frames_answered`; received = answered (answers + frame errors) + dropped, once the last
   frame is answered (the newest frame is always processed).

Inference runs in a worker thread (anyio.to_thread), one frame at a time per socket, through
app/runtime/service.py, the code /v1/localize and /v1/navigate run; the event loop only moves
messages. No torch is imported here.
"""

import base64
import binascii
import json
import logging
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Literal

import anyio
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy.orm import Session, sessionmaker

from app.access import STREAMS
from app.auth import Principal, authenticate, check_role
from app.db import session_scope
from app.deps import _bearer as bearer_token  # the HTTP routes' header rule, reused
from app.errors import Problem
from app.ratelimit import RateKind, enforce_rate_limit
from app.routes.localize import SESSION_PATTERN
from app.runtime.service import (
    Runtime,
    check_destination,
    decode_image,
    guidance,
    localize,
    serving,
)
from app.runtime.sessions import session_key

log = logging.getLogger(__name__)
router = APIRouter()

PATH = "/v1/stream"
POLICY_VIOLATION = 1008  # RFC 6455 § 7.4.1
START_TIMEOUT_S = 30.0  # a socket that never starts is closed, not held open


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StartMessage(_Message):
    type: Literal["start"]
    area_id: str
    session: str | None = Field(None, pattern=SESSION_PATTERN)
    destination: str | None = None
    smoothing: Literal["ours3", "ours4"] | None = None
    key: str | None = None


class SettingsMessage(_Message):
    type: Literal["settings"]
    destination: str | None = None
    smoothing: Literal["ours3", "ours4"] | None = None


class FrameMessage(_Message):
    type: Literal["frame"]
    t_s: float = Field(allow_inf_nan=False)
    image: str = Field(description="base64 of the JPEG or PNG frame")


@dataclass(frozen=True)
class Frame:
    seq: int
    data: bytes
    t_s: float


class _Fatal(Exception):  # noqa: N818  (not an error kind: ends the stream)
    def __init__(self, problem: Problem) -> None:
        super().__init__(problem.detail)
        self.problem = problem


def _invalid(exc: ValidationError | ValueError, what: str) -> Problem:
    if isinstance(exc, ValidationError):
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ())) or what
        detail = f"{what}.{where}: {err.get('msg', 'invalid')}"
        return Problem(
            422,
            "invalid_message",
            detail,
            fix="See the message types in the /v1/stream docs.",
            field=where,
        )
    return Problem(422, "invalid_message", f"{what}: {exc}", fix="Send JSON text messages.")


def parse_text(text: str) -> StartMessage | SettingsMessage | FrameMessage:
    """A text message -> its model, or a 422 invalid_message problem."""
    try:
        raw = json.loads(text)
    except ValueError as exc:
        raise _invalid(ValueError("not JSON"), "message") from exc
    kinds: dict[str, type[StartMessage | SettingsMessage | FrameMessage]] = {
        "start": StartMessage,
        "settings": SettingsMessage,
        "frame": FrameMessage,
    }
    kind = kinds.get(str(raw.get("type"))) if isinstance(raw, dict) else None
    if kind is None:
        raise Problem(
            422,
            "invalid_message",
            "A text message must be a JSON object whose type is start, settings or frame.",
            fix="Send {'type': 'frame', ...} or binary frames; see the /v1/stream docs.",
            field="type",
        )
    try:
        return kind.model_validate(raw)
    except ValidationError as exc:
        raise _invalid(exc, str(raw.get("type"))) from exc


@dataclass
class FrameSlot:
    """A mailbox of one: the newest frame waits, an older waiting one is dropped. All on the
    event loop (no locks needed); `take` waits for a frame or the end."""

    waiting: Frame | None = None
    received: int = 0
    answered: int = 0
    dropped_total: int = 0
    dropped_pending: int = 0  # since the last answer or frame error
    closed: bool = False
    _wake: anyio.Event = field(default_factory=anyio.Event)

    def put(self, data: bytes, t_s: float) -> None:
        self.received += 1
        if self.waiting is not None:
            self.dropped_total += 1
            self.dropped_pending += 1
        self.waiting = Frame(self.received, data, t_s)
        self._wake.set()

    def close(self) -> None:
        self.closed = True
        self._wake.set()

    async def take(self) -> Frame | None:
        while self.waiting is None:
            if self.closed:
                return None
            self._wake = anyio.Event()
            await self._wake.wait()
        frame, self.waiting = self.waiting, None
        return frame

    def counters(self) -> dict[str, int]:
        """For one answer: counts it, and hands over the drops since the previous one."""
        self.answered += 1
        since, self.dropped_pending = self.dropped_pending, 0
        return {
            "dropped_since_last": since,
            "dropped_total": self.dropped_total,
            "frames_received": self.received,
            "frames_answered": self.answered,
        }


@dataclass
class StreamState:
    """One socket's settings (changed by settings messages between frames)."""

    token: str
    fleet_id: str
    area_id: str
    session_id: str
    destination: str | None
    smoothing: str | None


def _authorize(session: Session, token: str | None) -> Principal:
    try:
        principal = authenticate(session, token)
        check_role(principal, STREAMS[PATH])
    except Problem as problem:
        raise _Fatal(problem) from problem
    return principal


def start_stream(
    factory: sessionmaker[Session], runtime: Runtime, start: StartMessage, header_token: str | None
) -> tuple[StreamState, dict[str, Any]]:
    """Authenticate, find the area's active localizer (404 for another fleet's area, as
    /v1/localize) and the destination; -> the stream's state and its ready message."""
    token = header_token or start.key
    with session_scope(factory) as session:
        principal = _authorize(session, token)
        try:
            loc = serving(session, runtime, principal.fleet_id, start.area_id, "localizer")
            if start.destination is not None:
                nav = serving(session, runtime, principal.fleet_id, start.area_id, "navigator")
                check_destination(nav, start.destination)
        except Problem as problem:
            raise _Fatal(problem) from problem
    assert token is not None  # authenticate refused a missing one
    state = StreamState(
        token,
        principal.fleet_id,
        loc.area.id,
        start.session or uuid.uuid4().hex,
        start.destination,
        start.smoothing,
    )
    ready = {
        "type": "ready",
        "session": state.session_id,
        "area_id": state.area_id,
        "destination": state.destination,
        "smoothing": state.smoothing,
        "localizer": loc.model_read().model_dump(mode="json"),
    }
    return state, ready


def process_frame(
    factory: sessionmaker[Session],
    runtime: Runtime,
    state: StreamState,
    frame: Frame,
    app: Any = None,
) -> dict[str, Any]:
    """One frame -> its answer (in a worker thread). Raises _Fatal when the key no longer
    holds, Problem when the frame cannot be processed or is over the key's inference rate
    (`app`'s limiter, the one /v1/localize charges: a stream is no way around it)."""
    with session_scope(factory) as session:
        principal = _authorize(session, state.token)
        if app is not None:
            enforce_rate_limit(app, principal, RateKind.infer)
        image = decode_image(frame.data, "frame")
        loc = serving(session, runtime, principal.fleet_id, state.area_id, "localizer")
        key = session_key(principal.fleet_id, state.area_id, state.session_id)
        located = localize(loc, runtime, image, key, state.session_id, frame.t_s, state.smoothing)
        guided: dict[str, Any] | None = None
        refused: dict[str, Any] | None = None
        if state.destination is not None:
            try:
                nav = serving(session, runtime, principal.fleet_id, state.area_id, "navigator")
                check_destination(nav, state.destination)
                read = guidance(nav, runtime, located, image, None, state.destination)
                guided = read.model_dump(mode="json")
            except Problem as problem:
                refused = problem.body(PATH)
    return {
        "type": "answer",
        "frame_seq": frame.seq,
        "t_s": located.read.t_s,
        "localization": located.read.model_dump(mode="json"),
        "guidance": guided,
        "guidance_problem": refused,
    }


class _Socket:
    """Sends from the receiver and the processor, one message at a time."""

    def __init__(self, websocket: WebSocket) -> None:
        self.websocket = websocket
        self._lock = anyio.Lock()

    async def send(self, message: dict[str, Any]) -> None:
        async with self._lock:
            await self.websocket.send_json(message)

    async def refuse(self, problem: Problem) -> None:
        try:
            await self.send({"type": "error", "problem": problem.body(PATH)})
            async with self._lock:
                # A close reason is at most 123 bytes; the code says it, the message more.
                await self.websocket.close(code=POLICY_VIOLATION, reason=problem.code[:100])
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass  # the phone is already gone: nobody to tell


async def _receive_start(websocket: WebSocket) -> StartMessage:
    with anyio.fail_after(START_TIMEOUT_S):
        message = await websocket.receive()
    if message["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(int(message.get("code", 1000)))
    text = message.get("text")
    if text is None:
        raise Problem(
            422,
            "start_expected",
            "The first message must be the JSON start message, not a frame.",
            fix='Send {"type": "start", "area_id": "..."} first, then frames.',
            field="type",
        )
    parsed = parse_text(text)
    if not isinstance(parsed, StartMessage):
        raise Problem(
            422,
            "start_expected",
            f"The first message must be of type start, not {parsed.type}.",
            fix='Send {"type": "start", "area_id": "..."} first, then frames.',
            field="type",
        )
    return parsed


@router.websocket(PATH)
async def stream(websocket: WebSocket) -> None:
    """The protocol of the module docstring."""
    await websocket.accept()
    sock = _Socket(websocket)
    app = websocket.app
    factory: sessionmaker[Session] = app.state.sessionmaker
    runtime: Runtime = app.state.runtime
    header_token = bearer_token(
        websocket.headers.get("authorization"), websocket.headers.get("x-api-key")
    )
    try:
        start = await _receive_start(websocket)
        state, ready = await anyio.to_thread.run_sync(
            start_stream, factory, runtime, start, header_token
        )
    except WebSocketDisconnect:
        return
    except TimeoutError:
        await sock.refuse(
            Problem(
                408,
                "start_timeout",
                f"No start message within {START_TIMEOUT_S:g} s.",
                fix="Send the start message as soon as the socket opens.",
            )
        )
        return
    except _Fatal as fatal:
        await sock.refuse(fatal.problem)
        return
    except Problem as problem:
        await sock.refuse(problem)
        return
    await sock.send(ready)
    slot = FrameSlot()
    async with anyio.create_task_group() as tasks:
        tasks.start_soon(_process_loop, sock, slot, factory, runtime, state, tasks.cancel_scope)
        await _receive_loop(sock, slot, factory, runtime, state)
        # The phone is gone (or the key was refused): nobody to answer what is waiting.
        slot.close()
        tasks.cancel_scope.cancel()


async def _receive_loop(
    sock: _Socket,
    slot: FrameSlot,
    factory: sessionmaker[Session],
    runtime: Runtime,
    state: StreamState,
) -> None:
    websocket = sock.websocket
    while True:
        try:
            message = await websocket.receive()
        except RuntimeError:  # the processor closed the socket (a revoked key)
            return
        if message["type"] == "websocket.disconnect":
            return
        data = message.get("bytes")
        if data is not None:
            slot.put(data, time.time())
            continue
        try:
            parsed = parse_text(message.get("text") or "")
            if isinstance(parsed, FrameMessage):
                try:
                    image = base64.b64decode(parsed.image, validate=True)
                except (binascii.Error, ValueError) as exc:
                    raise Problem(
                        422,
                        "invalid_message",
                        "frame.image is not base64.",
                        fix="Send the JPEG or PNG bytes base64-encoded, or as a binary message.",
                        field="image",
                    ) from exc
                slot.put(image, parsed.t_s)
            elif isinstance(parsed, SettingsMessage):
                await _apply_settings(sock, factory, runtime, state, parsed)
            else:
                raise Problem(
                    409,
                    "already_started",
                    "The stream has started; a second start message is not accepted.",
                    fix="Send settings to change the destination, or open a new socket.",
                    field="type",
                )
        except Problem as problem:
            await sock.send({"type": "error", "problem": problem.body(PATH)})


async def _apply_settings(
    sock: _Socket,
    factory: sessionmaker[Session],
    runtime: Runtime,
    state: StreamState,
    settings: SettingsMessage,
) -> None:
    if settings.destination is not None:

        def check() -> None:
            with session_scope(factory) as session:
                nav = serving(session, runtime, state.fleet_id, state.area_id, "navigator")
                check_destination(nav, settings.destination or "")

        await anyio.to_thread.run_sync(check)
    fields = settings.model_fields_set
    if "destination" in fields:
        state.destination = settings.destination
    if "smoothing" in fields:
        state.smoothing = settings.smoothing
    await sock.send(
        {"type": "settings", "destination": state.destination, "smoothing": state.smoothing}
    )


async def _process_loop(
    sock: _Socket,
    slot: FrameSlot,
    factory: sessionmaker[Session],
    runtime: Runtime,
    state: StreamState,
    scope: anyio.CancelScope,
) -> None:
    while (frame := await slot.take()) is not None:
        try:
            answer = await anyio.to_thread.run_sync(
                process_frame, factory, runtime, state, frame, sock.websocket.app
            )
        except _Fatal as fatal:
            await sock.refuse(fatal.problem)
            scope.cancel()
            return
        except Problem as problem:
            answer = {"type": "error", "frame_seq": frame.seq, "problem": problem.body(PATH)}
        except Exception:
            # The HTTP routes answer a bug with a 500 and go on; the socket does the same
            # for this frame and stays open.
            log.exception("stream frame %d failed", frame.seq)
            answer = {
                "type": "error",
                "frame_seq": frame.seq,
                "problem": Problem(
                    500, "internal_error", "The frame could not be processed.", fix="Retry."
                ).body(PATH),
            }
        answer.update(slot.counters())
        try:
            await sock.send(answer)
        except (WebSocketDisconnect, RuntimeError, OSError):
            return  # the phone went away mid-frame
