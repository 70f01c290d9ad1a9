"""Per-frame labels from a drive's GPS track: cleaning, smoothing, pose and 7 x 1 s future.

Pipeline (issue 5, items 1, 2, 5), all in the track's :class:`~ml.geo.LocalFrame`:

1. :func:`ml.clean.clean_fixes` drops invalid, duplicate, out-of-order, low-accuracy and
   impossible-jump fixes (each counted by reason) and splits the rest into segments at gaps
   longer than ``CleanConfig.max_gap_s``. Nothing is ever interpolated across a gap.
2. Each segment is smoothed (:func:`ml.smooth.rts_smooth` or :func:`ml.smooth.poly_smooth`)
   into a :class:`~ml.smooth.SmoothTrack`: position, velocity and acceleration at any time
   inside the segment.
3. :func:`annotate_track` samples the smooth tracks at the caller's frame times (GPS
   clock) and derives the labels; frames outside every segment get NaN and a False mask.

The single definition of per-second speed and steering (DESIGN.md, domain notes) lives in
:mod:`ml.trajectory`; the labels here use it, as do baselines and metrics.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from ml.clean import CleanConfig, CleanResult, Fixes, NoiseConfig, clean_fixes, fixes_from_track
from ml.geo import LocalFrame, world_to_ego, wrap_angle_rad
from ml.poly import fit_poly
from ml.smooth import PolySmoothConfig, RtsConfig, SmoothTrack, poly_smooth, rts_smooth
from ml.track import Track
from ml.trajectory import TRAJ_STEP_S, TRAJ_STEPS, traj_to_speed_steering

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

Smoother = Literal["rts", "poly"]
SMOOTHERS: tuple[Smoother, ...] = ("rts", "poly")


# --------------------------------------------------------------------------- configs


def _require(ok: bool, what: str) -> None:
    if not ok:
        raise ValueError(what)


@dataclass(frozen=True)
class AnnotateConfig:
    """Everything that decides a drive's labels; saved with them."""

    smoother: Smoother = "rts"  # the better of the two, measured: bench/annotate_gps.py
    clean: CleanConfig = field(default_factory=CleanConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    rts: RtsConfig = field(default_factory=RtsConfig)
    poly: PolySmoothConfig = field(default_factory=PolySmoothConfig)
    future_fit_hz: float = 10.0  # smoothed samples per second fed to the future cubic
    future_degree: int = 3  # paper: 3rd-order x(t), y(t)
    # Below this speed velocity direction is noise: heading is interpolated between moving instants.
    min_heading_speed_mps: float = 2.0

    def __post_init__(self) -> None:
        _require(self.smoother in SMOOTHERS, f"unknown smoother {self.smoother!r}")
        _require(self.future_fit_hz > 0 and 1 <= self.future_degree <= 5, "future fit")
        _require(self.min_heading_speed_mps > 0, "min_heading_speed_mps > 0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def smooth_fixes(fixes: Fixes, config: AnnotateConfig) -> SmoothTrack:
    """One segment with the configured smoother."""
    if config.smoother == "rts":
        return rts_smooth(fixes, config.rts, config.noise)
    return poly_smooth(fixes, config.poly, config.noise)


# --------------------------------------------------------------------------- labels


@dataclass(frozen=True, eq=False)
class SmoothedDrive:
    """A cleaned, smoothed drive: its frame, segments and what cleaning did."""

    frame: LocalFrame
    segments: list[SmoothTrack]
    fixes: Fixes  # all input fixes, in the frame
    clean: CleanResult


def smooth_track(
    track: Track, config: AnnotateConfig, frame: LocalFrame | None = None
) -> SmoothedDrive:
    """Clean a track and smooth each of its segments (frame default: the track's centroid)."""
    frame = frame or LocalFrame.for_track(track)
    fixes = fixes_from_track(track, frame, config.noise)
    clean = clean_fixes(
        track.t_s,
        track.lat_deg,
        track.lon_deg,
        fixes.x_m,
        fixes.y_m,
        track.accuracy_m,
        fixes.sigma_m,
        config.clean,
    )
    segments = [
        smooth_fixes(fixes.take(np.flatnonzero(clean.segment_id == s)), config)
        for s in range(clean.n_segments)
    ]
    return SmoothedDrive(frame, segments, fixes, clean)


def heading_speed(
    vel_mps: FloatArray, acc_mps2: FloatArray, min_speed_mps: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(Q, 2) velocity/acceleration -> heading_rad, speed_mps, accel_mps2 (along track), yaw_rate.

    Heading is NaN below min_speed_mps (the caller holds it); yaw rate divides by at least
    min_speed_mps^2, because a car that barely moves barely turns.
    """
    vx, vy = vel_mps[:, 0], vel_mps[:, 1]
    ax, ay = acc_mps2[:, 0], acc_mps2[:, 1]
    speed = np.hypot(vx, vy)
    heading = np.where(speed >= min_speed_mps, np.arctan2(vy, vx), np.nan)
    along = (vx * ax + vy * ay) / np.maximum(speed, 1e-9)
    accel = np.where(speed > 1e-6, along, np.hypot(ax, ay))
    yaw_rate = (vx * ay - vy * ax) / np.maximum(speed, min_speed_mps) ** 2
    return heading, speed, accel, yaw_rate


def _hold_heading(
    t_s: FloatArray, heading_rad: FloatArray, seg: SmoothTrack, min_speed: float
) -> FloatArray:
    """Headings of slow instants, interpolated between the segment's moving knots.

    A stopped car keeps the heading it had; interpolating (on the unwrapped angle) between
    the last moving knot before and the first after also covers a slow turn.
    """
    missing = ~np.isfinite(heading_rad) & np.isfinite(t_s)
    if not missing.any():
        return heading_rad
    speed = np.hypot(seg.vel_mps[:, 0], seg.vel_mps[:, 1])
    moving = np.flatnonzero(speed >= min_speed)
    if moving.size == 0:
        return heading_rad  # never moved: no heading to give
    knot_heading = np.unwrap(np.arctan2(seg.vel_mps[moving, 1], seg.vel_mps[moving, 0]))
    out = heading_rad.copy()
    out[missing] = wrap_angle_rad(np.interp(t_s[missing], seg.t_s[moving], knot_heading))
    return out


def future_trajectory(
    seg: SmoothTrack,
    t_s: FloatArray,
    pose_xy_m: FloatArray,
    heading_rad: FloatArray,
    config: AnnotateConfig,
) -> FloatArray:
    """(Q, 7, 2) ego-frame points at t+1..t+7 s from the paper's future cubic fit.

    The smoothed track is sampled over [t, t+7] and x(tau) - x(t), y(tau) - y(t) are fitted
    with T rows (tau^3, tau^2, tau) -- no constant, as in the paper -- so the fit passes
    through p_0 = origin. All frames share T, so one least-squares call fits them all.
    """
    horizon = TRAJ_STEPS * TRAJ_STEP_S
    tau = np.linspace(0.0, horizon, round(horizon * config.future_fit_hz) + 1)
    samples = seg.position_at((t_s[:, None] + tau[None, :]).ravel()).reshape(t_s.size, tau.size, 2)
    rel = samples - pose_xy_m[:, None, :]
    # One (tau, 2Q) right-hand side: columns are (frame, axis) pairs.
    poly = fit_poly(
        tau,
        rel.transpose(1, 0, 2).reshape(tau.size, -1),
        config.future_degree,
        through_origin=True,
        t0_s=0.0,
        scale_s=horizon,
    )
    steps = TRAJ_STEP_S * np.arange(1, TRAJ_STEPS + 1)
    fut = poly(steps).reshape(TRAJ_STEPS, t_s.size, 2).transpose(1, 0, 2)
    fwd, left = world_to_ego(fut[..., 0], fut[..., 1], 0.0, 0.0, heading_rad[:, None])
    return np.stack((fwd, left), axis=-1)


_FUTURE_CHUNK = 2048


def _empty_labels(n: int) -> dict[str, np.ndarray]:
    nan = np.full(n, np.nan)
    names = ("x_m", "y_m", "lat_deg", "lon_deg", "heading_rad", "speed_mps")
    labels: dict[str, np.ndarray] = {name: nan.copy() for name in names}
    labels["accel_mps2"] = nan.copy()
    labels["yaw_rate_radps"] = nan.copy()
    labels["segment"] = np.full(n, -1, dtype=np.int64)
    labels["state_valid"] = np.zeros(n, dtype=bool)
    labels["future_valid"] = np.zeros(n, dtype=bool)
    labels["future_xy_m"] = np.full((n, TRAJ_STEPS, 2), np.nan)
    labels["future_speed_mps"] = np.full((n, TRAJ_STEPS), np.nan)
    labels["future_steering_rad"] = np.full((n, TRAJ_STEPS), np.nan)
    return labels


def label_frames(
    drive: SmoothedDrive, frame_t_s: npt.ArrayLike, config: AnnotateConfig
) -> dict[str, np.ndarray]:
    """Labels for frame times (N,) on the GPS clock.

    Returns named arrays (N = number of frames):
      t_s, x_m, y_m, lat_deg, lon_deg, heading_rad, speed_mps, accel_mps2, yaw_rate_radps (N,)
        -- NaN where state_valid is False;
      segment (N,) int64, -1 outside every segment; state_valid (N,) bool: inside a
        segment that has moved at least once (a heading exists);
      future_xy_m (N, 7, 2) ego frame at t+1..t+7 s; future_speed_mps, future_steering_rad
        (N, 7) by traj_to_speed_steering -- NaN where future_valid (N,) is False, i.e. where
        t+7 s leaves the frame's (cleaned, unbroken) segment.
    """
    t = np.asarray(frame_t_s, dtype=np.float64).ravel()
    labels = _empty_labels(t.size)
    labels["t_s"] = t.copy()
    for s, seg in enumerate(drive.segments):
        rows = np.flatnonzero((t >= seg.t_start_s) & (t <= seg.t_end_s))
        if rows.size:
            _label_segment(labels, rows, s, seg, drive.frame, config)
    return labels


def _label_segment(
    labels: dict[str, np.ndarray],
    rows: IntArray,
    s: int,
    seg: SmoothTrack,
    frame: LocalFrame,
    config: AnnotateConfig,
) -> None:
    t = labels["t_s"][rows]
    kin = seg.at(t)
    heading, speed, accel, yaw_rate = heading_speed(
        kin.vel_mps, kin.acc_mps2, config.min_heading_speed_mps
    )
    heading = _hold_heading(t, heading, seg, config.min_heading_speed_mps)
    lat, lon = frame.to_wgs84(kin.pos_m[:, 0], kin.pos_m[:, 1])
    values = {
        "x_m": kin.pos_m[:, 0],
        "y_m": kin.pos_m[:, 1],
        "lat_deg": lat,
        "lon_deg": lon,
        "heading_rad": heading,
        "speed_mps": speed,
        "accel_mps2": accel,
        "yaw_rate_radps": yaw_rate,
    }
    for name, value in values.items():
        labels[name][rows] = value
    labels["segment"][rows] = s
    labels["state_valid"][rows] = np.isfinite(heading)
    fut = rows[(t + TRAJ_STEPS * TRAJ_STEP_S <= seg.t_end_s) & np.isfinite(heading)]
    if fut.size == 0:
        return
    sel = np.flatnonzero(np.isin(rows, fut))
    # Chunks bound memory: each frame samples its 7 s future at future_fit_hz.
    traj = np.concatenate(
        [
            future_trajectory(seg, t[c], kin.pos_m[c], heading[c], config)
            for c in np.array_split(sel, max(1, sel.size // _FUTURE_CHUNK))
        ]
    )
    speed_k, steering_k = traj_to_speed_steering(traj)
    labels["future_xy_m"][fut] = traj
    labels["future_speed_mps"][fut] = speed_k
    labels["future_steering_rad"][fut] = steering_k
    labels["future_valid"][fut] = True


def annotate_track(
    track: Track,
    frame_t_s: npt.ArrayLike,
    config: AnnotateConfig | None = None,
    frame: LocalFrame | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Clean + smooth the track, label the frames; returns (labels, JSON-safe report).

    labels: see :func:`label_frames`. frame: the area's local frame (default: the track's).
    """
    config = config or AnnotateConfig()
    drive = smooth_track(track, config, frame)
    labels = label_frames(drive, frame_t_s, config)
    return labels, annotation_report(drive, labels, config)


def annotation_report(
    drive: SmoothedDrive, labels: dict[str, np.ndarray], config: AnnotateConfig
) -> dict[str, Any]:
    """Counts by reason, segments and quality figures; only JSON types inside."""
    fixes, clean = drive.fixes, drive.clean
    kept = clean.segment_id >= 0
    resid = _fix_residuals_m(drive)
    segments = [
        {
            "t_start_s": seg.t_start_s,
            "t_end_s": seg.t_end_s,
            "duration_s": seg.t_end_s - seg.t_start_s,
            "n_fixes": int(np.sum(clean.segment_id == s)),
            "n_rejected_by_smoother": int(seg.n_rejected),
        }
        for s, seg in enumerate(drive.segments)
    ]
    n_frames = int(labels["t_s"].size)
    return {
        "n_fixes": len(fixes),
        "n_fixes_kept": int(kept.sum()),
        "dropped": clean.dropped(),
        "segments": segments,
        "smoother": config.smoother,
        "local_frame": drive.frame.to_dict(),
        "n_frames": n_frames,
        "n_frames_state_valid": int(labels["state_valid"].sum()),
        "n_frames_future_valid": int(labels["future_valid"].sum()),
        "figures": {
            "fix_residual_rms_m": _json_float(
                np.sqrt(np.mean(resid**2)) if resid.size else math.nan
            ),
            "fix_residual_p95_m": _json_float(np.percentile(resid, 95) if resid.size else math.nan),
            "median_sigma_m": _json_float(
                np.median(fixes.sigma_m[kept]) if kept.any() else math.nan
            ),
            "covered_s": float(sum(s["duration_s"] for s in segments)),
        },
        "config": config.to_dict(),
    }


def _fix_residuals_m(drive: SmoothedDrive) -> FloatArray:
    """Distance of each kept fix from its smoothed position (how hard the smoother pulled)."""
    out = []
    for s, seg in enumerate(drive.segments):
        idx = np.flatnonzero(drive.clean.segment_id == s)
        pos = seg.at(drive.fixes.t_s[idx]).pos_m
        out.append(np.hypot(pos[:, 0] - drive.fixes.x_m[idx], pos[:, 1] - drive.fixes.y_m[idx]))
    return np.concatenate(out) if out else np.zeros(0)


def _json_float(value: float | np.floating[Any]) -> float | None:
    """NaN is not JSON: report it as null."""
    v = float(value)
    return v if math.isfinite(v) else None
