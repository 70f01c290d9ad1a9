"""localize() and guidance(): what /v1/localize, /v1/navigate and /v1/stream run (issue 17).

The HTTP routes are plain `def` functions, so FastAPI runs them, and this code, in its thread
pool; the stream calls it through anyio.to_thread: inference never blocks the event loop.
Here: which models and maps serve (the area's active map and active models, looked up per
request so a promotion shows at once), the frame's checks (JPEG or PNG, not empty, not huge:
read from the header before any pixel is decoded), the session's history and its smoothing
(Ours3, or Ours4's particles), the route and the trajectory, and the calls into ml.infer
(imported lazily: no torch in the routes).
"""

import collections
import hashlib
import io
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt
from PIL import Image, UnidentifiedImageError
from sqlalchemy import and_, bindparam, select
from sqlalchemy.orm import Session, aliased

from app import areas, registry
from app.errors import Problem
from app.models import Area, MapVersion, ModelState, ModelVersion
from app.runtime.maps import MAP_DOCUMENT, LoadedMap, MapCache, route_read
from app.runtime.models import ModelCache, ModelRef
from app.runtime.sessions import SessionStore
from app.schemas import (
    LocalizationRead,
    NavigateRead,
    PositionRead,
    ServingModelRead,
    TrajectoryPointRead,
)
from ml.geo import heading_rad_to_bearing_deg
from ml.roadmap.graph import RoadId
from ml.roadmap.routing import NoRouteError, plan_route

if TYPE_CHECKING:
    from ml.infer import FrameLocalization, LoadedLocalizer, Observation

U8Array = npt.NDArray[np.uint8]

MAX_FRAME_BYTES = 10 * 1024**2
MAX_FRAME_SIDE_PX = 4096
MIN_FRAME_SIDE_PX = 16
FRAME_FORMATS = ("JPEG", "PNG")
HISTORY_S = 10.0  # Ours3 fits the last 4 s and may extrapolate 2 s; keep a little more
MAX_HISTORY = 200
GRAY_HW_PX = (54, 96)  # gray frames kept for the navigator (ml.nets.navigator.GRAY_HW_PX)
GRAY_KEEP_S = 2.6  # the navigator looks back 2 s
PAST_TOLERANCE_S = 0.4  # a kept gray frame stands for t - offset when this close
PAST_FRAMES = 3  # the navigator's past frames (ml.infer.GRAY_FRAMES)
Smoothing = Literal["ours3", "ours4"]
SMOOTHINGS: tuple[Smoothing, ...] = ("ours3", "ours4")
# The localization benchmark's best post-processing (bench/results/localize.json: ours4
# 96 m mean / 11 m median against ours3's 109 / 20), so a session gets it unless the request
# or the model's serving spec says otherwise.
DEFAULT_SMOOTHING: Smoothing = "ours4"
OURS4_COAST_S = HISTORY_S  # Ours4 answers this long after its last informative frame, no more


class FilterTemplates:
    """(map version, model) -> the Ours4 filter built on that map for that model's grid,
    without particles (ml.infer.session_filter); least recently used evicted."""

    def __init__(self, size: int = 8) -> None:
        self.size = size
        self._items: collections.OrderedDict[tuple[str, str], Any] = collections.OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple[str, str], build: Callable[[], Any]) -> Any:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        made = build()  # outside the lock: a map table takes a moment; a race builds twice
        with self._lock:
            self._items[key] = made
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return made


@dataclass(frozen=True)
class Runtime:
    """The per-process state the inference routes share (app.state.runtime)."""

    maps: MapCache
    models: ModelCache
    sessions: SessionStore
    filters: FilterTemplates = field(default_factory=FilterTemplates)
    rows: "ServingRows" = field(default_factory=lambda: ServingRows())


# --------------------------------------------------------------------------- frames


def decode_image(data: bytes, field: str) -> U8Array:
    """A JPEG or PNG upload -> (H, W, 3) uint8 RGB, or a 4xx problem naming the field."""
    if not data:
        raise Problem(
            400,
            "empty_frame",
            f"{field} is empty (0 bytes).",
            fix="Send a JPEG or PNG frame.",
            field=field,
        )
    if len(data) > MAX_FRAME_BYTES:
        raise Problem(
            413,
            "frame_too_large",
            f"{field} is {len(data)} bytes; at most {MAX_FRAME_BYTES} are accepted.",
            fix="Send the frame scaled down (the nets read 160 x 90 pixels) or compressed.",
            field=field,
        )
    try:
        image = Image.open(io.BytesIO(data))
        fmt, (width, height) = image.format, image.size
    except Image.DecompressionBombError as exc:
        # Pillow refuses headers claiming > ~179 Mpx before reading them further.
        raise Problem(
            422,
            "frame_size_out_of_range",
            f"{field} claims more pixels than any camera frame ({exc}).",
            fix="Send the camera frame scaled to at most 4096 pixels a side.",
            field=field,
        ) from exc
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise Problem(
            415,
            "not_an_image",
            f"{field} is not a JPEG or PNG image.",
            fix="Send the camera frame encoded as JPEG or PNG.",
            field=field,
        ) from exc
    if fmt not in FRAME_FORMATS:
        raise Problem(
            415,
            "unsupported_image_format",
            f"{field} is {fmt}; only JPEG and PNG are accepted.",
            fix="Encode the frame as JPEG or PNG.",
            field=field,
        )
    # From the header, before decoding: a small file can claim gigapixels.
    if max(width, height) > MAX_FRAME_SIDE_PX or min(width, height) < MIN_FRAME_SIDE_PX:
        raise Problem(
            422,
            "frame_size_out_of_range",
            f"{field} is {width} x {height} pixels; each side must be within "
            f"[{MIN_FRAME_SIDE_PX}, {MAX_FRAME_SIDE_PX}].",
            fix="Send the camera frame scaled to at most 4096 pixels a side.",
            field=field,
        )
    try:
        rgb = np.asarray(image.convert("RGB"), dtype=np.uint8)
    except (OSError, ValueError) as exc:
        raise Problem(
            422,
            "corrupt_image",
            f"{field} could not be decoded: {exc}.",
            fix="Send a complete, undamaged JPEG or PNG.",
            field=field,
        ) from exc
    return np.ascontiguousarray(rgb)


# --------------------------------------------------------------------------- serving models


@dataclass(frozen=True)
class Serving:
    """The area, its active map, and one kind's active model with the map it learned."""

    area: Area
    active: MapVersion
    active_map: LoadedMap
    model: ModelVersion
    model_map: LoadedMap

    def model_read(self) -> ServingModelRead:
        return ServingModelRead(
            id=self.model.id,
            kind=self.model.kind,
            config_name=self.model.config_name,
            version=self.model.version,
            map_version=self.model.map_version,
            stale=registry.is_stale(self.model, self.active.version),
        )


class ServingRows:
    """(area id, active map version id, active model id) -> those rows, loaded once: map and
    model versions are immutable in every field serving reads (files, versions, the map a
    model learned), and of the area only its id is read. The ids are looked up on every
    request, so a promotion, a rollback or a new active map is a new key, served at once;
    least recently used evicted."""

    def __init__(self, size: int = 64) -> None:
        self.size = size
        self._items: collections.OrderedDict[tuple[str, str, str], _Rows] = (
            collections.OrderedDict()
        )
        self._lock = threading.Lock()

    def get(self, key: tuple[str, str, str], load: "Callable[[], _Rows]") -> "_Rows":
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        rows = load()  # outside the lock: a race loads the same rows twice, harmlessly
        with self._lock:
            self._items[key] = rows
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return rows


@dataclass(frozen=True)
class _Rows:
    area: Area
    active: MapVersion
    model: ModelVersion
    learned: MapVersion | None  # the map version the model learned, when recorded


# Built once, with bound parameters: building this select per request cost ~0.2 ms of CPU
# (more than executing it), a quarter of a tiny net's forward pass.
_ACTIVE_MAP = aliased(MapVersion, name="active_map")
_SERVING_IDS = (
    select(Area.id, _ACTIVE_MAP.id, ModelVersion.id)
    .outerjoin(_ACTIVE_MAP, and_(_ACTIVE_MAP.area_id == Area.id, _ACTIVE_MAP.active.is_(True)))
    .outerjoin(
        ModelVersion,
        and_(
            ModelVersion.area_id == Area.id,
            ModelVersion.kind == bindparam("kind"),
            ModelVersion.state == ModelState.active.value,
        ),
    )
    .where(Area.id == bindparam("area_id"), Area.fleet_id == bindparam("fleet_id"))
)


def _serving_ids(
    session: Session, fleet_id: str, area_id: str, kind: str
) -> tuple[str, str | None, str | None] | None:
    """(area id, active map version id, active `kind` model id) in one indexed query of ids
    only, or None for no such area in the fleet."""
    params = {"kind": kind, "area_id": area_id, "fleet_id": fleet_id}
    row = session.execute(_SERVING_IDS, params).first()
    return None if row is None else (row[0], row[1], row[2])


def _load_rows(session: Session, area_id: str, active_id: str, model_id: str) -> _Rows:
    area = session.get(Area, area_id)
    active = session.get(MapVersion, active_id)
    model = session.get(ModelVersion, model_id)
    if area is None or active is None or model is None:  # deleted since the ids were read
        raise Problem(
            409,
            "serving_changed",
            f"Area {area_id!r}'s active map or model changed during the request.",
            fix="Send the request again.",
            field="area_id",
        )
    learned = session.get(MapVersion, model.map_version_id) if model.map_version_id else None
    return _Rows(area, active, model, learned)


def serving(session: Session, runtime: Runtime, fleet_id: str, area_id: str, kind: str) -> Serving:
    """The area, its active map and its active `kind` model with the map that model learned.
    One query of ids per request (four ORM loads before: ~2 ms of a localize's CPU, more than
    the net's forward pass), the rows themselves from runtime.rows; the refusals are
    areas.get_area's (404) and require_active's (409)."""
    ids = _serving_ids(session, fleet_id, area_id, kind)
    if ids is None:
        areas.get_area(session, fleet_id, area_id)  # raises its 404
        raise AssertionError("unreachable: get_area found no area above")
    found_area, active_id, model_id = ids
    if active_id is None:
        areas.require_active(session, areas.get_area(session, fleet_id, area_id))  # its 409
        raise AssertionError("unreachable: require_active found no active map above")
    if model_id is None:
        raise Problem(
            409,
            "no_active_model",
            f"Area {found_area!r} has no active {kind} yet.",
            fix=f"Train one (POST /v1/areas/{found_area}/train) and promote it "
            "(POST /v1/models/{id}/promote).",
            field="area_id",
        )
    rows = runtime.rows.get(
        (found_area, active_id, model_id),
        lambda: _load_rows(session, found_area, active_id, model_id),
    )
    active_map = runtime.maps.get(rows.active.id, rows.active.files[MAP_DOCUMENT]["storage_key"])
    # The model decodes on the grid of the map it learned (its output grid is that map's
    # extent); positions and routes are then on the active map, in the same area frame.
    model_map = (
        runtime.maps.get(rows.learned.id, rows.learned.files[MAP_DOCUMENT]["storage_key"])
        if rows.learned is not None
        else active_map
    )
    return Serving(rows.area, rows.active, active_map, rows.model, model_map)


def model_ref(model: ModelVersion) -> ModelRef:
    return ModelRef(model.id, model.kind, {n: f["storage_key"] for n, f in model.files.items()})


# --------------------------------------------------------------------------- localize


@dataclass(frozen=True)
class Located:
    read: LocalizationRead
    pose: tuple[float, float, float] | None  # x_m, y_m, heading_rad on the active map
    # The session's kept gray frames before this one: (t_s, the frame's key in the session
    # store). Only /v1/navigate reads pixels, of 3 of them (past_from_session).
    gray: list[tuple[float, str]]


def _observations(state: dict[str, Any], t_s: float) -> "list[Observation]":
    from ml.infer import Observation

    obs = [Observation(**o) for o in state.get("obs", [])]
    # A clock that went back is a new drive (an app restart): start the history again. The
    # same time again is the same frame sent again (a retry, or a second request about it):
    # its new answer replaces the old one.
    if not obs or obs[-1].t_s > t_s:
        return []
    return [o for o in obs if t_s - HISTORY_S <= o.t_s < t_s]


def _gray_frames(state: dict[str, Any], t_s: float) -> list[tuple[float, str]]:
    """(time, key) of the session's gray frames still within GRAY_KEEP_S before t_s."""
    return [(float(t), key) for t, key in state.get("gray", []) if t_s - GRAY_KEEP_S <= t < t_s]


def gray_frame_key(session_key: str, t_s: float) -> str:
    # The same time again is the same frame sent again: its key, and so its entry, too.
    return f"{session_key}:gray:{t_s!r}"


def decode_gray(data: bytes) -> U8Array:
    h, w = GRAY_HW_PX
    return np.frombuffer(data, dtype=np.uint8).reshape(h, w)


def smoothing_of(requested: str | None, model: "LoadedLocalizer") -> Smoothing:
    """The session's smoothing: the request's, else the model's serving spec's, else the
    default; Ours4 reads dot maps, so a PoseNet (regression) localizer gets Ours3."""
    chosen = requested or model.spec.smoothing or DEFAULT_SMOOTHING
    if chosen not in SMOOTHINGS:
        raise Problem(
            422,
            "unknown_smoothing",
            f"smoothing {chosen!r} is not one of {', '.join(SMOOTHINGS)}.",
            fix="Send smoothing=ours3 or smoothing=ours4, or leave it out.",
            field="smoothing",
        )
    if chosen == "ours4" and model.spec.regression:
        return "ours3"
    return "ours4" if chosen == "ours4" else "ours3"


def _session_seed(session_key: str) -> int:
    # Deterministic across workers and restarts (Python's hash() is salted per process).
    return int(hashlib.sha256(session_key.encode()).hexdigest()[:15], 16)


def _ours4_start(entry: dict[str, Any] | None, track: str, t_s: float) -> dict[str, Any] | None:
    """Which particle state this frame continues: the last frame's after its step; the state
    before it when this is the same frame again (a retry must not weigh it twice); none for a
    new track (another map or model, a clock that went back, a gap longer than the history)."""
    if not entry or entry.get("track") != track:
        return None
    last = float(entry["t_s"])
    if t_s == last:
        before: dict[str, Any] | None = entry.get("before")
        return before
    if t_s < last or t_s - last > HISTORY_S:
        return None
    after: dict[str, Any] = entry["after"]
    return after


@dataclass(frozen=True)
class _Smoothed:
    x_m: float
    y_m: float
    heading_rad: float | None
    segment: str | None = None  # known when the smoother runs on the graph (Ours4)
    dist_along_m: float | None = None
    confidence: float | None = None  # Ours4: the particles' weight near the estimate


def _ours4(
    serving_: Serving,
    runtime: Runtime,
    loaded: "LoadedLocalizer",
    raw: "FrameLocalization",
    state: dict[str, Any],
    session_key: str,
    t: float,
) -> tuple[_Smoothed | None, dict[str, Any]]:
    from ml import infer

    track = f"{serving_.active.id}:{serving_.model.id}"
    template = runtime.filters.get(
        (serving_.active.id, serving_.model.id),
        lambda: infer.session_filter(serving_.active_map.road_map, loaded),
    )
    entry = state.get("ours4")
    start = _ours4_start(entry, track, t)
    step = infer.filter_step(template, start, _session_seed(session_key), t, raw)
    kept = {"track": track, "t_s": t, "before": start, "after": step.state}
    last = step.last_informative_t_s
    # Before its first informative frame the particles are spread over the whole map, and
    # long after its last one they are a guess: no position then, rather than a made-up one.
    if last is None or t - last > OURS4_COAST_S:
        return None, kept
    out = step.output
    return (
        _Smoothed(
            out.x_m, out.y_m, out.heading_rad, str(out.segment), float(out.s_m), out.confidence
        ),
        kept,
    )


def localize(
    serving_: Serving,
    runtime: Runtime,
    image: U8Array,
    session_key: str | None,
    session_id: str | None,
    t_s: float | None,
    smoothing: str | None = None,
) -> Located:
    """One frame -> its localization; with a session, smoothed over the session's recent
    frames (Ours3 or Ours4: smoothing_of) and the session's state updated."""
    from ml import infer

    t = float(t_s) if t_s is not None else time.time()
    loaded = runtime.models.localizer(model_ref(serving_.model), serving_.model_map)
    method = smoothing_of(smoothing, loaded)
    raw = infer.localize_frame(loaded, image)
    state = (runtime.sessions.get(session_key) or {}) if session_key else {}
    history = [*_observations(state, t), infer.Observation.of(t, raw.estimate)][-MAX_HISTORY:]
    gray = _gray_frames(state, t)
    road_map = serving_.active_map.road_map
    smoothed: _Smoothed | None
    ours4_entry = None
    if session_key and method == "ours4":
        smoothed, ours4_entry = _ours4(serving_, runtime, loaded, raw, state, session_key, t)
    else:
        # Without a session this is the frame's own estimate projected onto the map.
        est = infer.smooth_history(history, road_map, serving_.active_map.smoothing_projector)
        smoothed = (
            _Smoothed(est.x_m, est.y_m, est.heading_rad if est.heading_valid else None)
            if est.valid
            else None
        )
    if session_key:
        this_gray = gray_frame_key(session_key, t)
        runtime.sessions.put_frame(this_gray, infer.to_gray(image, GRAY_HW_PX).tobytes())
        new_state: dict[str, Any] = {
            "obs": [o.__dict__ for o in history],
            "gray": [[gt, g] for gt, g in [*gray, (t, this_gray)]],
        }
        if ours4_entry is not None:
            new_state["ours4"] = ours4_entry
        runtime.sessions.put(session_key, new_state)
    active = serving_.active
    # With Ours4 the position is the track's, so is the confidence: a frame without a dot of
    # its own may still be placed by the frames before it.
    track_confidence = smoothed.confidence if smoothed is not None else None
    common = {
        "confidence": round(
            track_confidence if track_confidence is not None else raw.confidence, 4
        ),
        "smoothed": session_key is not None and len(history) > 1,
        "smoothing": method if session_key else "none",
        "session": session_id,
        "frames_in_session": len(history) if session_key else 0,
        "t_s": t,
        "model": serving_.model_read(),
        "map_version": active.version,
        "stale": registry.is_stale(serving_.model, active.version),
    }
    if smoothed is None:
        reason = "off_map" if any(o.x_m is not None for o in history) else "no_dot_found"
        read = LocalizationRead(
            localized=False,
            reason=reason,
            position=None,
            heading_deg=None,
            segment=None,
            dist_along_m=None,
            **common,
        )
        return Located(read, None, gray)
    heading = smoothed.heading_rad
    segment: str | None
    if smoothed.segment is not None:
        segment, dist_along = smoothed.segment, smoothed.dist_along_m
        heading_rad = heading if heading is not None else math.nan
    else:
        place = infer.place_on_map(
            serving_.active_map.projector, smoothed.x_m, smoothed.y_m, heading
        )
        segment = str(place.segment) if place else None
        dist_along = place.dist_along_m if place else None
        heading_rad = heading if heading is not None else (place.heading_rad if place else math.nan)
    lat, lon = serving_.active_map.frame.to_wgs84(smoothed.x_m, smoothed.y_m)
    read = LocalizationRead(
        localized=True,
        reason=None,
        position=PositionRead(
            x_m=round(smoothed.x_m, 3),
            y_m=round(smoothed.y_m, 3),
            lat=float(lat),
            lon=float(lon),
        ),
        heading_deg=(
            round(float(heading_rad_to_bearing_deg(heading_rad)), 2)
            if math.isfinite(heading_rad)
            else None
        ),
        segment=segment,
        dist_along_m=round(dist_along, 3) if dist_along is not None else None,
        **common,
    )
    return Located(read, (smoothed.x_m, smoothed.y_m, heading_rad), gray)


# --------------------------------------------------------------------------- navigate


def past_offsets_s(serving_: Serving, runtime: Runtime) -> tuple[float, ...]:
    """How far back the active navigator's 3 past frames are (as it was trained)."""
    loaded = runtime.models.navigator(model_ref(serving_.model), serving_.model_map)
    return loaded.spec.past_offsets_s


def past_from_session(
    sessions: SessionStore,
    gray: list[tuple[float, str]],
    t_s: float,
    offsets_s: tuple[float, ...],
) -> list[U8Array] | None:
    """The kept gray frames nearest t - offset for each of the navigator's past offsets
    (in that order), or None when one is missing (never kept, or expired)."""
    keys = []
    for offset in offsets_s:
        if not gray:
            return None
        t, key = min(gray, key=lambda g: abs(g[0] - (t_s - offset)))
        if abs(t - (t_s - offset)) > PAST_TOLERANCE_S:
            return None
        keys.append(key)
    frames = sessions.get_frames(keys)
    if any(f is None or len(f) != GRAY_HW_PX[0] * GRAY_HW_PX[1] for f in frames):
        return None
    return [decode_gray(f) for f in frames if f is not None]


@dataclass(frozen=True)
class Guided:
    traj_m: npt.NDArray[np.float64]  # (7, 2) car frame
    traj_latlon: list[tuple[float, float]]
    speed_mps: list[float]
    steering_deg: list[float]


def guide(
    serving_: Serving,
    runtime: Runtime,
    image: U8Array,
    past: list[U8Array],
    pose: tuple[float, float, float],
    route_segments: list[Any],
) -> Guided:
    from ml import infer

    loaded = runtime.models.navigator(model_ref(serving_.model), serving_.model_map)
    out = infer.navigate_frame(
        loaded, serving_.active_map.road_map, image, past, pose, route_segments
    )
    local = infer.ego_to_local(out.traj_m, pose)
    lat, lon = serving_.active_map.frame.to_wgs84(local[:, 0], local[:, 1])
    return Guided(
        out.traj_m,
        [(float(a), float(b)) for a, b in zip(lat, lon, strict=True)],
        [round(float(v), 3) for v in out.speed_mps],
        [round(math.degrees(float(v)), 2) for v in out.steering_rad],
    )


def check_destination(nav: Serving, destination: str) -> None:
    """404 when the active map has no such node (before any frame is processed)."""
    if destination not in nav.active_map.road_map.nodes.ids():
        raise Problem(
            404,
            "node_not_found",
            f"The active map (version {nav.active.version}) has no node {destination!r}.",
            fix=f"Pick a node from GET /v1/areas/{nav.area.id}/nodes or the map document.",
            field="destination",
        )


def _route(nav: Serving, pose: tuple[float, float, float], destination: str) -> Any:
    """plan_route, with its refusals told apart: the car on no road (its heading agrees with
    no mapped direction near it), no mapped road into the node, or none reachable from the
    car's road on the directed graph (one-way: a road is mapped in the directions driven)."""
    x, y, heading = pose
    loaded = nav.active_map
    proj = loaded.projector.project([[x, y]], [heading] if math.isfinite(heading) else None)
    if not bool(proj.valid[0]):
        raise Problem(
            422,
            "not_on_a_road",
            f"The car's position ({x:.1f}, {y:.1f}) m, heading {math.degrees(heading):.0f} deg, "
            "is on no mapped road in that direction: no route starts there.",
            fix="Send the next frame; the route starts once the car is placed on a road.",
            field="frame",
        )
    start = loaded.projector.seg_ids[int(proj.segment[0])]
    segments = loaded.road_map.segments
    if not any(isinstance(s, RoadId) and s.to_node == destination for s in segments):
        raise Problem(
            422,
            "destination_unreachable",
            f"No mapped road enters node {destination!r} on map version {nav.active.version}: "
            "it cannot be driven to.",
            fix=f"Pick a node that a mapped road enters (GET /v1/areas/{nav.area.id}/nodes), "
            "or map more drives through it.",
            field="destination",
        )
    try:
        return plan_route(
            loaded.road_map, loaded.projector, (x, y), heading, destination, graph=loaded.graph
        )
    except NoRouteError as exc:
        raise Problem(
            422,
            "destination_unreachable",
            f"Node {destination!r} cannot be reached from the car's road ({start}) on the "
            f"directed road graph of map version {nav.active.version} ({exc}).",
            fix="Pick a destination ahead of the car on a connected road, or map more drives "
            "(only the directions driven are mapped).",
            field="destination",
        ) from exc


def guidance(
    nav: Serving,
    runtime: Runtime,
    located: Located,
    image: U8Array,
    past_given: list[U8Array] | None,
    destination: str,
) -> NavigateRead:
    """What /v1/navigate answers for a localized frame: the route from the car's pose to
    `destination`, the navigator's 7-point trajectory (car frame and lat/lon) with speed and
    steering; past frames from the request, else the session's. 4xx problems when the frame
    is not localized, the session lacks history, or no route leads there."""
    if located.pose is None:
        raise Problem(
            422,
            "not_localized",
            f"The frame could not be localized ({located.read.reason}); no route without "
            "a position.",
            fix="Send the next frame; with a session, a frame without a dot is bridged by "
            "the recent ones.",
            field="frame",
            extra={"localization": located.read.model_dump(mode="json")},
        )
    offsets = past_offsets_s(nav, runtime)
    past_frames = past_given or past_from_session(
        runtime.sessions, located.gray, located.read.t_s, offsets
    )
    if not past_frames:
        back = ", ".join(f"{o:g}" for o in offsets)
        raise Problem(
            409,
            "not_enough_history",
            f"The navigator needs frames from about {back} s ago; the session lacks some.",
            fix="Send `past` (3 frames), or keep sending frames with the same `session` "
            "(to /v1/localize or here) for 2 s first.",
            field="session",
        )
    route = _route(nav, located.pose, destination)
    guided = guide(nav, runtime, image, past_frames, located.pose, list(route.segments))
    return NavigateRead(
        localization=located.read,
        route=route_read(nav.active_map, nav.active.version, destination, route),
        trajectory=[
            TrajectoryPointRead(
                t_s=float(k + 1),
                x_m=round(float(p[0]), 3),
                y_m=round(float(p[1]), 3),
                lat=lat,
                lon=lon,
            )
            for k, (p, (lat, lon)) in enumerate(zip(guided.traj_m, guided.traj_latlon, strict=True))
        ],
        speed_mps=guided.speed_mps,
        steering_deg=guided.steering_deg,
        past_frames="request" if past_given else "session",
        model=nav.model_read(),
        map_version=nav.active.version,
        stale=nav.model_read().stale or located.read.model.stale,
    )
