"""localize() and navigate(): what /v1/localize and /v1/navigate run (issue 17).

The routes are plain `def` functions, so FastAPI runs them, and this code, in its thread pool:
inference never blocks the event loop. Here: which models and maps serve (the area's active
map and active models, looked up per request so a promotion shows at once), the frame's
checks (JPEG or PNG, not empty, not huge: read from the header before any pixel is decoded),
the session's history, and the calls into ml.infer (imported lazily: no torch in the routes).
"""

import base64
import io
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from PIL import Image, UnidentifiedImageError
from sqlalchemy.orm import Session

from app import areas, registry
from app.errors import Problem
from app.models import Area, MapVersion, ModelVersion
from app.runtime.maps import MAP_DOCUMENT, LoadedMap, MapCache
from app.runtime.models import ModelCache, ModelRef
from app.runtime.sessions import SessionStore
from app.schemas import LocalizationRead, PositionRead, ServingModelRead
from ml.geo import heading_rad_to_bearing_deg

if TYPE_CHECKING:
    from ml.infer import Observation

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


@dataclass(frozen=True)
class Runtime:
    """The per-process state the inference routes share (app.state.runtime)."""

    maps: MapCache
    models: ModelCache
    sessions: SessionStore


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


def serving(session: Session, runtime: Runtime, fleet_id: str, area_id: str, kind: str) -> Serving:
    area = areas.get_area(session, fleet_id, area_id)
    active = areas.require_active(session, area)
    model = registry.active_model(session, area.id, kind)
    if model is None:
        raise Problem(
            409,
            "no_active_model",
            f"Area {area.id!r} has no active {kind} yet.",
            fix=f"Train one (POST /v1/areas/{area.id}/train) and promote it "
            "(POST /v1/models/{id}/promote).",
            field="area_id",
        )
    active_map = runtime.maps.get(active.id, active.files[MAP_DOCUMENT]["storage_key"])
    learned = session.get(MapVersion, model.map_version_id) if model.map_version_id else None
    # The model decodes on the grid of the map it learned (its output grid is that map's
    # extent); positions and routes are then on the active map, in the same area frame.
    model_map = (
        runtime.maps.get(learned.id, learned.files[MAP_DOCUMENT]["storage_key"])
        if learned is not None
        else active_map
    )
    return Serving(area, active, active_map, model, model_map)


def model_ref(model: ModelVersion) -> ModelRef:
    return ModelRef(model.id, model.kind, {n: f["storage_key"] for n, f in model.files.items()})


# --------------------------------------------------------------------------- localize


@dataclass(frozen=True)
class Located:
    read: LocalizationRead
    pose: tuple[float, float, float] | None  # x_m, y_m, heading_rad on the active map
    gray: list[tuple[float, U8Array]]  # the session's kept gray frames before this one


def _observations(state: dict[str, Any], t_s: float) -> "list[Observation]":
    from ml.infer import Observation

    obs = [Observation(**o) for o in state.get("obs", [])]
    # A clock that went back is a new drive (an app restart): start the history again. The
    # same time again is the same frame sent again (a retry, or a second request about it):
    # its new answer replaces the old one.
    if not obs or obs[-1].t_s > t_s:
        return []
    return [o for o in obs if t_s - HISTORY_S <= o.t_s < t_s]


def _gray_frames(state: dict[str, Any], t_s: float) -> list[tuple[float, U8Array]]:
    h, w = GRAY_HW_PX
    out = []
    for t, b64 in state.get("gray", []):
        if t_s - GRAY_KEEP_S <= t < t_s:
            raw = np.frombuffer(base64.b64decode(b64), dtype=np.uint8)
            out.append((float(t), raw.reshape(h, w)))
    return out


def localize(
    serving_: Serving,
    runtime: Runtime,
    image: U8Array,
    session_key: str | None,
    session_id: str | None,
    t_s: float | None,
) -> Located:
    from ml import infer

    t = float(t_s) if t_s is not None else time.time()
    loaded = runtime.models.localizer(model_ref(serving_.model), serving_.model_map)
    raw = infer.localize_frame(loaded, image)
    state = (runtime.sessions.get(session_key) or {}) if session_key else {}
    history = [*_observations(state, t), infer.Observation.of(t, raw.estimate)][-MAX_HISTORY:]
    gray = _gray_frames(state, t)
    road_map = serving_.active_map.road_map
    est = infer.smooth_history(history, road_map, serving_.active_map.smoothing_projector)
    if session_key:
        kept = [*gray, (t, infer.to_gray(image, GRAY_HW_PX))]
        runtime.sessions.put(
            session_key,
            {
                "obs": [o.__dict__ for o in history],
                "gray": [[gt, base64.b64encode(g.tobytes()).decode()] for gt, g in kept],
            },
        )
    active = serving_.active
    common = {
        "confidence": round(raw.confidence, 4),
        "smoothed": session_key is not None and len(history) > 1,
        "session": session_id,
        "frames_in_session": len(history) if session_key else 0,
        "t_s": t,
        "model": serving_.model_read(),
        "map_version": active.version,
        "stale": registry.is_stale(serving_.model, active.version),
    }
    if not est.valid:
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
    heading = est.heading_rad if est.heading_valid else None
    place = infer.place_on_map(serving_.active_map.projector, est.x_m, est.y_m, heading)
    heading_rad = heading if heading is not None else (place.heading_rad if place else math.nan)
    lat, lon = serving_.active_map.frame.to_wgs84(est.x_m, est.y_m)
    read = LocalizationRead(
        localized=True,
        reason=None,
        position=PositionRead(
            x_m=round(est.x_m, 3), y_m=round(est.y_m, 3), lat=float(lat), lon=float(lon)
        ),
        heading_deg=(
            round(float(heading_rad_to_bearing_deg(heading_rad)), 2)
            if math.isfinite(heading_rad)
            else None
        ),
        segment=str(place.segment) if place else None,
        dist_along_m=round(place.dist_along_m, 3) if place else None,
        **common,
    )
    return Located(read, (est.x_m, est.y_m, heading_rad), gray)


# --------------------------------------------------------------------------- navigate


def past_offsets_s(serving_: Serving, runtime: Runtime) -> tuple[float, ...]:
    """How far back the active navigator's 3 past frames are (as it was trained)."""
    loaded = runtime.models.navigator(model_ref(serving_.model), serving_.model_map)
    return loaded.spec.past_offsets_s


def past_from_session(
    gray: list[tuple[float, U8Array]], t_s: float, offsets_s: tuple[float, ...]
) -> list[U8Array] | None:
    """The kept gray frames nearest t - offset for each of the navigator's past offsets
    (in that order), or None when one is missing."""
    out = []
    for offset in offsets_s:
        if not gray:
            return None
        t, frame = min(gray, key=lambda g: abs(g[0] - (t_s - offset)))
        if abs(t - (t_s - offset)) > PAST_TOLERANCE_S:
            return None
        out.append(frame)
    return out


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
