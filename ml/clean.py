"""GPS cleaning: fixes in the local frame, invalid/duplicate/jump fixes dropped, gaps cut.

`clean_fixes` drops invalid, duplicate, out-of-order, low-accuracy and impossible-jump fixes
(each counted by reason, `DROP_REASONS`) and splits the rest into segments at gaps longer than
``CleanConfig.max_gap_s``. Nothing is ever interpolated across a gap. `NoiseConfig` says how
far each GPS field is trusted; `fixes_from_track` applies it. The smoothers are in `ml.smooth`;
`ml.annotate` chains the two into labels.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ml.geo import LocalFrame, bearing_deg_to_heading_rad
from ml.track import Track

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

DROP_REASONS = (
    "invalid",
    "duplicate",
    "out_of_order",
    "low_accuracy",
    "speed_jump",
    "accel_jump",
    "short_segment",
)


def _require(ok: bool, what: str) -> None:
    if not ok:
        raise ValueError(what)


@dataclass(frozen=True)
class CleanConfig:
    """Which fixes to drop and where to cut the track."""

    max_accuracy_m: float = 50.0  # worse reported accuracy: the fix is noise
    max_speed_mps: float = 70.0  # 250 km/h
    max_accel_mps2: float = 12.0  # > 1.2 g: no car does that
    # A fix may wander this much (plus jump_sigmas x its sigma) without implying motion.
    jump_tolerance_m: float = 3.0
    jump_sigmas: float = 2.0
    max_gap_s: float = 5.0  # longer: a tunnel or dropout, never bridged
    min_segment_s: float = 8.0  # shorter pieces cannot carry a 7 s future
    min_segment_fixes: int = 4

    def __post_init__(self) -> None:
        _require(self.max_accuracy_m > 0 and self.max_speed_mps > 0, "CleanConfig bounds > 0")
        _require(self.max_accel_mps2 > 0 and self.max_gap_s > 0, "CleanConfig bounds > 0")
        _require(self.jump_tolerance_m >= 0 and self.jump_sigmas >= 0, "jump tolerances >= 0")
        _require(self.min_segment_s >= 0 and self.min_segment_fixes >= 2, "min segment sizes")


@dataclass(frozen=True)
class NoiseConfig:
    """How much to trust each GPS field; shared by both smoothers."""

    default_accuracy_m: float = 5.0  # when a fix reports none
    # Android's accuracy is the 68 % radius of a 2-D Gaussian, ~1.5 x the per-axis sigma.
    accuracy_to_sigma: float = 1.0 / 1.5
    min_sigma_m: float = 0.5
    use_doppler: bool = True  # speed/bearing are Doppler-derived: far better than positions
    speed_sigma_mps: float = 0.5
    bearing_sigma_deg: float = 5.0
    # Below this speed a reported bearing is noise; the fix then says "about stopped".
    min_doppler_speed_mps: float = 2.0

    def __post_init__(self) -> None:
        _require(self.default_accuracy_m > 0 and self.accuracy_to_sigma > 0, "noise > 0")
        _require(self.min_sigma_m > 0 and self.speed_sigma_mps > 0, "noise > 0")
        _require(self.bearing_sigma_deg > 0 and self.min_doppler_speed_mps >= 0, "noise > 0")


# --------------------------------------------------------------------------- fixes + cleaning


@dataclass(frozen=True, eq=False)
class Fixes:
    """GPS fixes in the local frame; all (N,), t_s increasing. NaN where a field is absent."""

    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    sigma_m: FloatArray  # per-axis 1-sigma position noise
    speed_mps: FloatArray
    heading_rad: FloatArray  # from the Doppler bearing

    def take(self, index: npt.ArrayLike) -> Fixes:
        i = np.asarray(index)
        return Fixes(*(np.asarray(getattr(self, f)[i]) for f in _FIX_FIELDS))

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


_FIX_FIELDS = ("t_s", "x_m", "y_m", "sigma_m", "speed_mps", "heading_rad")


def fixes_from_track(track: Track, frame: LocalFrame, noise: NoiseConfig) -> Fixes:
    """Project a track into the frame; bearings become headings here, once."""
    lat, lon = np.asarray(track.lat_deg), np.asarray(track.lon_deg)
    finite = np.isfinite(lat) & np.isfinite(lon)
    x, y = frame.to_local(np.where(finite, lat, frame.origin_lat_deg), np.where(finite, lon, 0.0))
    acc = np.where(np.isfinite(track.accuracy_m), track.accuracy_m, noise.default_accuracy_m)
    sigma = np.maximum(acc * noise.accuracy_to_sigma, noise.min_sigma_m)
    return Fixes(
        t_s=np.asarray(track.t_s, dtype=np.float64),
        x_m=np.where(finite, x, np.nan),
        y_m=np.where(finite, y, np.nan),
        sigma_m=sigma,
        speed_mps=np.asarray(track.speed_mps, dtype=np.float64),
        heading_rad=bearing_deg_to_heading_rad(track.bearing_deg),
    )


@dataclass(frozen=True, eq=False)
class CleanResult:
    """segment_id (N,) over the input fixes: -1 dropped, else the segment index (0, 1, ...)."""

    segment_id: IntArray
    drop_reason: list[str | None]  # per input fix
    n_segments: int

    def dropped(self) -> dict[str, int]:
        counts = dict.fromkeys(DROP_REASONS, 0)
        for reason in self.drop_reason:
            if reason is not None:
                counts[reason] += 1
        return counts


def clean_fixes(
    t_s: npt.ArrayLike,
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    x_m: npt.ArrayLike,
    y_m: npt.ArrayLike,
    accuracy_m: npt.ArrayLike,
    sigma_m: npt.ArrayLike,
    config: CleanConfig,
) -> CleanResult:
    """Decide per fix: drop (with a reason) or keep in a segment. Inputs (N,) in file order.

    Order of the tests matters: a fix already dropped is not tested again, so each fix has
    exactly one reason, and the jump tests only compare fixes that survived the cheap ones.
    """
    t = np.asarray(t_s, dtype=np.float64)
    n = t.shape[0]
    reason: list[str | None] = [None] * n

    def drop(mask: BoolArray, why: str) -> None:
        for i in np.flatnonzero(mask):
            if reason[i] is None:
                reason[i] = why

    lat, lon = np.asarray(lat_deg, dtype=np.float64), np.asarray(lon_deg, dtype=np.float64)
    acc = np.asarray(accuracy_m, dtype=np.float64)
    drop(_invalid(t, lat, lon, acc), "invalid")
    _drop_order(t, reason)
    drop(acc > config.max_accuracy_m, "low_accuracy")
    x, y = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
    tol = config.jump_tolerance_m + config.jump_sigmas * np.asarray(sigma_m, dtype=np.float64)
    _drop_jumps(t, x, y, tol, config, reason)
    segment_id = _segments(t, x, y, tol, config, reason)
    return CleanResult(segment_id, reason, int(segment_id.max(initial=-1)) + 1)


def _invalid(t: FloatArray, lat: FloatArray, lon: FloatArray, acc: FloatArray) -> BoolArray:
    bad = ~(np.isfinite(t) & np.isfinite(lat) & np.isfinite(lon))
    bad |= ~((np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0))
    # (0, 0) is what a phone writes before its first fix ("null island").
    bad |= (lat == 0.0) & (lon == 0.0)
    bad |= acc <= 0.0  # NaN (not reported) is fine; zero or negative is a broken logger
    return np.asarray(bad, dtype=bool)


def _drop_order(t: FloatArray, reason: list[str | None]) -> None:
    """Keep the first fix of each time; a fix earlier than one already kept is out of order."""
    last = -math.inf
    for i in range(t.shape[0]):
        if reason[i] is not None:
            continue
        if t[i] == last:
            reason[i] = "duplicate"
        elif t[i] < last:
            reason[i] = "out_of_order"
        else:
            last = float(t[i])


def _drop_jumps(
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    tol: FloatArray,
    config: CleanConfig,
    reason: list[str | None],
) -> None:
    """Remove isolated spikes: fixes whose neighbours agree with each other but not with them.

    A speed spike is far from both neighbours; an acceleration spike lies off the straight
    line between them by more than a car could curve in the time. Only the worst of adjacent
    suspects goes per round, because one spike also makes its neighbours look odd.
    """
    for _ in range(t.shape[0]):
        kept = np.flatnonzero([r is None for r in reason])
        score, why = _spike_scores(t[kept], x[kept], y[kept], tol[kept], config)
        if not np.any(score > 1.0):
            return
        padded = np.concatenate(([0.0], score, [0.0]))
        worst = (score > 1.0) & (score >= padded[:-2]) & (score >= padded[2:])
        for j in np.flatnonzero(worst):
            reason[int(kept[j])] = str(why[j])


def _spike_scores(
    t: FloatArray, x: FloatArray, y: FloatArray, tol: FloatArray, config: CleanConfig
) -> tuple[FloatArray, npt.NDArray[np.str_]]:
    """Per fix: how far over the limit (score > 1 means impossible) and which limit."""
    n = t.shape[0]
    score = np.zeros(n)
    why = np.full(n, "speed_jump", dtype="<U10")
    if n < 3:
        return score, why
    dt = np.diff(t)
    step = np.hypot(np.diff(x), np.diff(y))
    pair_tol = tol[:-1] + tol[1:]
    # Edges across a long gap say nothing about speed.
    v_edge = np.where(dt <= config.max_gap_s, np.maximum(step - pair_tol, 0) / dt, 0.0)
    over = v_edge / config.max_speed_mps
    # Interior: both edges impossible, the bypass possible.
    t0, t1, t2 = t[:-2], t[1:-1], t[2:]
    bypass = np.hypot(x[2:] - x[:-2], y[2:] - y[:-2])
    v_bypass = np.maximum(bypass - tol[:-2] - tol[2:], 0) / (t2 - t0)
    speed_score = np.where(v_bypass <= config.max_speed_mps, np.minimum(over[:-1], over[1:]), 0.0)
    # Deviation from linear interpolation; constant acceleration a gives a * dt1 * dt2 / 2.
    frac = (t1 - t0) / (t2 - t0)
    ex = x[1:-1] - (x[:-2] + frac * (x[2:] - x[:-2]))
    ey = y[1:-1] - (y[:-2] + frac * (y[2:] - y[:-2]))
    dev = np.maximum(np.hypot(ex, ey) - tol[1:-1], 0.0)
    accel = 2.0 * dev / ((t1 - t0) * (t2 - t1))
    short = (t2 - t0) <= config.max_gap_s
    accel_score = np.where(short, accel / config.max_accel_mps2, 0.0)
    score[1:-1] = np.maximum(speed_score, accel_score)
    # A fix too far to reach is a speed jump even though it also breaks the accel limit.
    why[1:-1] = np.where(speed_score > 1.0, "speed_jump", "accel_jump")
    # Ends: impossible first/last edge while the next one inward is fine.
    score[0] = over[0] if over[1] <= 1.0 else 0.0
    score[-1] = over[-1] if over[-2] <= 1.0 else 0.0
    return score, why


def _segments(
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    tol: FloatArray,
    config: CleanConfig,
    reason: list[str | None],
) -> IntArray:
    """Cut kept fixes at long gaps and at remaining impossible steps; drop short pieces."""
    kept = np.flatnonzero([r is None for r in reason])
    segment_id = np.full(t.shape[0], -1, dtype=np.int64)
    if kept.size == 0:
        return segment_id
    tk, xk, yk = t[kept], x[kept], y[kept]
    dt = np.diff(tk)
    step = np.hypot(np.diff(xk), np.diff(yk)) - tol[kept][:-1] - tol[kept][1:]
    # A step that is still impossible after spike removal is a jump to somewhere else
    # (e.g. a block of multipath fixes); which side is right is unknown, so cut.
    cut = (dt > config.max_gap_s) | (np.maximum(step, 0) / dt > config.max_speed_mps)
    piece = np.concatenate(([0], np.cumsum(cut)))
    next_id = 0
    for p in range(int(piece[-1]) + 1):
        members = kept[piece == p]
        long_enough = t[members[-1]] - t[members[0]] >= config.min_segment_s
        if long_enough and members.size >= config.min_segment_fixes:
            segment_id[members] = next_id
            next_id += 1
        else:
            for i in members:
                reason[int(i)] = "short_segment"
    return segment_id


def split_at_long_steps(track: Track, frame: LocalFrame, max_step_m: float) -> list[Track]:
    """The track cut wherever two consecutive fixes lie more than max_step_m apart.

    For map building from sparse fixes (issue 18): a smoother bridges a gap with a smooth
    curve, which stays on the road while the fixes are a few seconds apart but runs through
    the block once they are a block apart (a 20 s gap in Chicago's ~3 s shuttle fixes is
    ~200 m, around a corner). Such a gap is left unjoined rather than drawn. Pieces keep
    every field; a piece of one fix is kept too (callers drop what they cannot use).
    """
    if not (math.isfinite(max_step_m) and max_step_m > 0):
        raise ValueError(f"max_step_m must be finite and > 0, got {max_step_m}")
    x, y = frame.to_local(track.lat_deg, track.lon_deg)
    step = np.hypot(np.diff(x), np.diff(y))
    cut = np.flatnonzero(step > max_step_m) + 1
    bounds = np.concatenate(([0], cut, [len(track)]))
    return [
        Track(
            track.t_s[a:b],
            track.lat_deg[a:b],
            track.lon_deg[a:b],
            track.alt_m[a:b],
            track.speed_mps[a:b],
            track.bearing_deg[a:b],
            track.accuracy_m[a:b],
            track.source_format,
        )
        for a, b in itertools.pairwise(bounds)
        if b > a
    ]
