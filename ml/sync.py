"""Automatic video-GPS clock-offset estimation (issue 5, item 4).

Phones stamp the video and the GPS fixes with different clocks, and the drive's start time is
known only to a second or worse. No anchor system estimates the offset; they ask the user.
Here the camera's own motion, measured from the frames by `ml.motion` (a yaw-rate and a
forward-speed proxy from optical flow), is matched against the GPS:

- `estimate_offset` cross-correlates them with the GPS heading rate and speed over a search
  window (default +-5 s on a 0.05 s grid, then 0.005 s and a parabola). Both sides are
  compared as means over the same time intervals (a GPS heading difference over [t_a, t_b] is
  the integral of the yaw rate over [t_a, t_b]), over all baselines up to 20 s, so the 1 Hz
  GPS is not differentiated into noise and nothing is shifted by a one-sided filter. Weighted
  Pearson correlation makes both signals scale-free: the camera's field of view and the
  scene's depth only scale the proxies. A delete-a-block jackknife gives the offset's
  standard error; the result is `confident` only when the peak is strong, unique, inside the
  window and tight, and `apply_offset` applies nothing otherwise (the job flags the drive).

Convention: offset_s is added to a frame's time (drive start + pts * time_base) to put it on
the GPS clock: t_gps_s = t_frame_s + offset_s.

Synthetic drives whose camera motion is known (tests, bench) are in `ml.sim.synthetic` and
`ml.sim.synthetic_video`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

from ml.motion import MotionSeries
from ml.track import Track

FloatArray = npt.NDArray[np.float64]

_EARTH_RADIUS_M: Final = 6_371_008.8


# --------------------------------------------------------------------------- offset estimate


@dataclass(frozen=True)
class SyncConfig:
    search_s: float = 5.0  # offsets in [-search_s, +search_s] are tried
    step_s: float = 0.05
    refine_step_s: float = 0.005
    gps_min_dt_s: float = 0.9  # fixes are thinned to this spacing: heading needs a baseline
    max_gap_s: float = 2.5  # longer GPS intervals (dropouts) are not used
    # Heading differences over all baselines up to this: their noise does not grow with the
    # baseline while the turn does, but long ones also add up the video proxy's slow errors.
    # Drive world (3 x 4 min, corner yaw): 5 s errs -0.04..-0.15 s, 10 s -0.07..-0.01 s,
    # 20 s up to 0.11 s and not confident. With the true yaw the GPS alone allows 0.04-0.08 s.
    yaw_baseline_s: float = 10.0
    min_speed_mps: float = 2.0  # below this, GPS heading is noise
    speed_window_s: float = 1.0  # the video speed proxy is averaged over this window
    # 0: speed is not used. The ground-flow speed proxy needs a textured road; on the drive
    # world's rendered asphalt it correlates 0.4 with the true speed (on the synthetic ground
    # 0.9) and pulled every offset off by 0.2-1.3 s. Turns carry the offset.
    speed_weight: float = 0.0
    # The gates look at the video, not the GPS: GPS heading and speed from noisy fixes vary
    # by several deg/s and m/s on a straight road, while the flow proxies are clean.
    min_yaw_std_dps: float = 2.0  # video yaw-rate variation needed to use the yaw signal
    min_speed_cv: float = 0.1  # video speed-proxy std / mean needed to use the speed signal
    min_pairs: int = 12
    min_peak_corr: float = 0.5
    min_peak_margin: float = 0.15  # peak minus the best correlation away from it
    # Speed changes are slow (seconds): their correlation peak is broad, so speed alone must
    # correlate strongly to be trusted.
    min_speed_only_corr: float = 0.8
    jackknife_blocks: int = 8
    jackknife_window_s: float = 1.0  # the left-out peaks are searched this far around the best
    max_offset_std_s: float = 0.25

    def __post_init__(self) -> None:
        positive = (
            "search_s", "step_s", "refine_step_s", "gps_min_dt_s", "max_gap_s", "speed_window_s",
            "yaw_baseline_s",
        )  # fmt: skip
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"SyncConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.step_s > 0.05 or self.refine_step_s > self.step_s:
            raise ValueError("SyncConfig needs refine_step_s <= step_s <= 0.05")
        if self.jackknife_blocks < 3 or self.jackknife_window_s <= 0 or self.max_offset_std_s <= 0:
            raise ValueError(f"invalid SyncConfig jackknife settings {self}")
        if self.speed_weight < 0 or self.min_pairs < 3 or not -1 <= self.min_peak_corr <= 1:
            raise ValueError(f"invalid SyncConfig {self}")


@dataclass(frozen=True)
class SyncResult:
    offset_s: float  # best estimate, t_gps_s = t_frame_s + offset_s (even when not confident)
    offset_std_s: float  # its jackknife standard error (inf: could not be estimated)
    confident: bool
    reason: str  # why not confident; "" when confident
    peak_corr: float  # combined normalised correlation at the peak, in [-1, 1]
    second_corr: float  # best combined correlation outside the peak's lobe (-1: none)
    yaw_corr: float  # yaw-rate correlation at the peak (NaN when the signal was not used)
    speed_corr: float
    pairs: int  # GPS samples compared at the peak
    signals: tuple[str, ...]  # which signals were used: "yaw", "speed"
    offsets_s: FloatArray = field(repr=False)  # the coarse search grid, for plots
    corr: FloatArray = field(repr=False)  # combined correlation on it (NaN: too few pairs)

    @property
    def applied_offset_s(self) -> float:
        """The offset to apply: the estimate when confident, else 0 (and the drive is flagged)."""
        return self.offset_s if self.confident else 0.0

    def to_json(self) -> dict[str, object]:
        return {
            "offset_s": self.offset_s,
            "offset_std_s": _json_float(self.offset_std_s),
            "applied_offset_s": self.applied_offset_s,
            "confident": self.confident,
            "reason": self.reason,
            "peak_corr": self.peak_corr,
            "second_corr": self.second_corr,
            "yaw_corr": _json_float(self.yaw_corr),
            "speed_corr": _json_float(self.speed_corr),
            "pairs": self.pairs,
            "signals": list(self.signals),
        }


def apply_offset(frame_t_s: FloatArray, result: SyncResult) -> FloatArray:
    """Frame times on the GPS clock; unchanged when the estimate is not confident."""
    return np.asarray(frame_t_s, dtype=np.float64) + result.applied_offset_s


@dataclass(frozen=True)
class _Samples:
    """GPS values that are means over [a_s, b_s] (a_s == b_s: an instantaneous value)."""

    a_s: FloatArray
    b_s: FloatArray
    value: FloatArray
    weight: FloatArray  # inverse noise variance, up to a constant


@dataclass(frozen=True)
class _Cumulative:
    """Running integral of a video signal, so interval means cost two interpolations."""

    t_s: FloatArray
    integral: FloatArray

    @classmethod
    def of(cls, t_s: FloatArray, value: FloatArray) -> _Cumulative:
        steps = np.diff(t_s) * (value[1:] + value[:-1]) / 2
        return cls(t_s, np.concatenate([[0.0], np.cumsum(steps)]))

    def means(self, a_s: FloatArray, b_s: FloatArray, min_width_s: float) -> FloatArray:
        """Mean over [a, b] widened to min_width_s; NaN where it leaves the covered span."""
        half = np.maximum((min_width_s - (b_s - a_s)) / 2, 0.0)
        lo, hi = a_s - half, b_s + half
        out = (np.interp(hi, self.t_s, self.integral) - np.interp(lo, self.t_s, self.integral)) / (
            hi - lo
        )
        inside = (lo >= self.t_s[0]) & (hi <= self.t_s[-1])
        return np.where(inside, out, np.nan)


def estimate_offset(
    motion: MotionSeries, track: Track, config: SyncConfig = SyncConfig()
) -> SyncResult:
    """Clock offset between the video (motion, video clock) and the GPS track."""
    offsets = np.round(np.arange(-config.search_s, config.search_s + 1e-9, config.step_s), 9)
    if len(track) < config.min_pairs:
        return _no_estimate(offsets, f"only {len(track)} GPS fixes")
    yaw_gps, speed_gps = _gps_signals(track, config)
    signals: list[tuple[str, float, _Samples, _Cumulative, float]] = []
    if len(motion) >= 3:
        yaw_cum = _Cumulative.of(motion.t_s, motion.yaw_rate_rps)
        if _smoothed(yaw_cum).std() >= math.radians(config.min_yaw_std_dps):
            signals.append(("yaw", 1.0, yaw_gps, yaw_cum, 0.0))
        speed_cum = _Cumulative.of(motion.t_s, motion.speed_proxy_ps)
        speed = _smoothed(speed_cum)
        if config.speed_weight > 0 and speed.std() >= config.min_speed_cv * abs(speed.mean()) > 0:
            signals.append(
                ("speed", config.speed_weight, speed_gps, speed_cum, config.speed_window_s)
            )
    if not signals:
        return _no_estimate(
            offsets, "no motion signal: the video shows neither turns nor speed changes"
        )
    corr = np.array([_combined(signals, d, config)[0] for d in offsets])
    if not np.any(np.isfinite(corr)):
        return _no_estimate(offsets, "too little overlap between the video and the GPS track")
    best = _refine(signals, float(offsets[int(np.nanargmax(corr))]), config)
    return _judge(signals, best, _jackknife_std_s(signals, best, config), offsets, corr, config)


def _combined(
    signals: list[tuple[str, float, _Samples, _Cumulative, float]],
    offset_s: float,
    config: SyncConfig,
    keep: Callable[[_Samples], FloatArray] = lambda gps: np.ones(gps.a_s.shape),
) -> tuple[float, dict[str, float], int]:
    """Weighted mean of each signal's Pearson correlation at one offset; keep() masks GPS
    samples out (0) for the jackknife."""
    total = weight = 0.0
    per: dict[str, float] = {}
    pairs = 0
    for name, w, gps, cum, width_s in signals:
        # A GPS time t corresponds to the video time t - offset.
        video = cum.means(gps.a_s - offset_s, gps.b_s - offset_s, width_s)
        r, n = _pearson(gps.value, video, gps.weight * keep(gps), gps.a_s, config.min_pairs)
        per[name] = r
        if math.isfinite(r):
            total, weight, pairs = total + w * r, weight + w, max(pairs, n)
    return (total / weight if weight else math.nan), per, pairs


def _refine(
    signals: list[tuple[str, float, _Samples, _Cumulative, float]],
    coarse_s: float,
    config: SyncConfig,
) -> float:
    """A finer grid around the coarse peak, then a parabola through the best three points."""
    fine = coarse_s + np.arange(-config.step_s, config.step_s + 1e-9, config.refine_step_s)
    vals = np.array([_combined(signals, d, config)[0] for d in fine])
    if not np.any(np.isfinite(vals)):
        return coarse_s
    i = int(np.nanargmax(vals))
    if 0 < i < len(fine) - 1 and np.all(np.isfinite(vals[i - 1 : i + 2])):
        y0, y1, y2 = vals[i - 1 : i + 2]
        denom = y0 - 2 * y1 + y2
        if denom < 0:
            return float(fine[i] + 0.5 * (y0 - y2) / denom * config.refine_step_s)
    return float(fine[i])


def _jackknife_std_s(
    signals: list[tuple[str, float, _Samples, _Cumulative, float]],
    best_s: float,
    config: SyncConfig,
) -> float:
    """Delete-a-block jackknife standard error of the offset: the peak is found again with
    each of K contiguous time blocks of GPS samples left out. Blocks (not single fixes)
    because neighbouring heading differences share fixes and noise."""
    t_all = np.concatenate([s[2].a_s for s in signals])
    lo, hi = float(np.min(t_all)), float(np.max(t_all)) + 1e-9
    k = config.jackknife_blocks
    local = best_s + np.arange(-config.jackknife_window_s, config.jackknife_window_s + 1e-9, 0.01)
    peaks = []
    for block in range(k):
        a, b = lo + (hi - lo) * block / k, lo + (hi - lo) * (block + 1) / k

        def keep(gps: _Samples, a: float = a, b: float = b) -> FloatArray:
            return ((gps.a_s < a) | (gps.a_s >= b)).astype(np.float64)

        vals = np.array([_combined(signals, d, config, keep)[0] for d in local])
        if not np.any(np.isfinite(vals)):
            return math.inf
        peaks.append(float(local[int(np.nanargmax(vals))]))
    spread = np.asarray(peaks) - np.mean(peaks)
    # The left-out peaks sit on a 0.01 s grid: never claim better than its quantisation.
    return max(float(math.sqrt((k - 1) / k * float(np.sum(spread**2)))), 0.01 / math.sqrt(12))


def _judge(
    signals: list[tuple[str, float, _Samples, _Cumulative, float]],
    best_s: float,
    std_s: float,
    offsets: FloatArray,
    corr: FloatArray,
    config: SyncConfig,
) -> SyncResult:
    peak, per, pairs = _combined(signals, best_s, config)
    away = ~_main_lobe(corr, int(np.argmin(np.abs(offsets - best_s))))
    second = float(np.nanmax(corr[away])) if np.any(np.isfinite(corr[away])) else -1.0
    reason = ""
    if abs(best_s) > config.search_s - config.step_s:
        reason = "the correlation peak is at the edge of the search window"
    elif peak < config.min_peak_corr:
        reason = f"weak correlation {peak:.2f} < {config.min_peak_corr}"
    elif peak - second < config.min_peak_margin:
        reason = f"ambiguous: a second peak {second:.2f} is close to the best {peak:.2f}"
    elif not std_s <= config.max_offset_std_s:
        reason = f"uncertain: jackknife std {std_s:.2f} s > {config.max_offset_std_s} s"
    elif not math.isfinite(per.get("yaw", math.nan)) and peak < config.min_speed_only_corr:
        reason = f"speed alone (no turns) at correlation {peak:.2f} < {config.min_speed_only_corr}"
    return SyncResult(
        offset_s=best_s,
        offset_std_s=std_s,
        confident=not reason,
        reason=reason,
        peak_corr=peak,
        second_corr=second,
        yaw_corr=per.get("yaw", math.nan),
        speed_corr=per.get("speed", math.nan),
        pairs=pairs,
        signals=tuple(s[0] for s in signals),
        offsets_s=offsets,
        corr=corr,
    )


def _no_estimate(offsets: FloatArray, reason: str) -> SyncResult:
    nan = math.nan
    return SyncResult(
        0.0,
        math.inf,
        False,
        reason,
        nan,
        nan,
        nan,
        nan,
        0,
        (),
        offsets,
        np.full(offsets.shape, nan),
    )


def _pearson(
    x: FloatArray, y: FloatArray, w: FloatArray, a_s: FloatArray, min_pairs: int
) -> tuple[float, int]:
    """Weighted Pearson correlation over the pairs where both are finite; n counts distinct
    GPS fixes (the overlapping baselines reuse each fix many times)."""
    ok = np.isfinite(x) & np.isfinite(y) & (w > 0)
    n = int(np.unique(a_s[ok]).size)
    if n < min_pairs:
        return math.nan, n
    w = w[ok] / w[ok].sum()
    xs, ys = x[ok] - np.dot(w, x[ok]), y[ok] - np.dot(w, y[ok])
    denom = math.sqrt(float(np.dot(w, xs * xs) * np.dot(w, ys * ys)))
    return (float(np.dot(w, xs * ys)) / denom if denom > 0 else math.nan), n


def _smoothed(cum: _Cumulative, window_s: float = 1.0) -> FloatArray:
    """The video signal averaged over window_s around each of its samples (flow noise out)."""
    means = cum.means(cum.t_s, cum.t_s, window_s)
    ok = means[np.isfinite(means)]
    return ok if ok.size >= 3 else np.zeros(3)


def _main_lobe(corr: FloatArray, peak: int, ripple: float = 0.02) -> npt.NDArray[np.bool_]:
    """The offsets from the peak down both slopes while the correlation keeps falling (up to
    ripple, GPS noise on the slope): any value outside belongs to another peak."""
    lobe = np.zeros(corr.shape, dtype=bool)
    lobe[peak] = True
    for step in (-1, 1):
        i = peak
        low = corr[peak]
        while (
            0 <= i + step < corr.size
            and np.isfinite(corr[i + step])
            and corr[i + step] <= low + ripple
        ):
            i += step
            low = min(low, corr[i])
            lobe[i] = True
    return lobe


def _json_float(x: float) -> float | None:
    return x if math.isfinite(x) else None


# --------------------------------------------------------------------------- GPS side


def _gps_signals(track: Track, config: SyncConfig) -> tuple[_Samples, _Samples]:
    """(yaw rate rad/s CCW as interval means, speed m/s) from a track thinned to ~1 Hz."""
    keep = _thin(track.t_s, config.gps_min_dt_s)
    t = track.t_s[keep]
    x, y = _local_xy_m(track.lat_deg[keep], track.lon_deg[keep])
    bearing, speed = track.bearing_deg[keep], track.speed_mps[keep]
    chord_t = (t[1:] + t[:-1]) / 2
    chord_speed = np.hypot(np.diff(x), np.diff(y)) / np.diff(t)
    have_speed = t.size > 0 and float(np.mean(np.isfinite(speed))) >= 0.5
    if t.size > 0 and float(np.mean(np.isfinite(bearing))) >= 0.5:
        # A reported bearing is the heading at the fix time (Doppler, or a central difference).
        heading_t, heading = t, np.radians(90.0 - bearing)
        heading_speed = speed if have_speed else np.interp(t, chord_t, chord_speed)
    else:
        # Without bearing, the chord between two fixes gives the heading at their midpoint.
        heading_t, heading = chord_t, np.arctan2(np.diff(y), np.diff(x))
        heading_speed = chord_speed
    heading = np.where(heading_speed >= config.min_speed_mps, heading, np.nan)
    lags = max(1, round(config.yaw_baseline_s / float(np.median(np.diff(t))))) if t.size > 1 else 1
    yaw = _rates(heading_t, heading, heading_speed, config.max_gap_s, lags)
    if have_speed:
        speeds = _Samples(t, t, speed, np.ones(t.size))
    else:
        gap_ok = np.diff(t) <= config.max_gap_s
        speeds = _Samples(t[:-1], t[1:], np.where(gap_ok, chord_speed, np.nan), np.ones(t.size - 1))
    return yaw, speeds


def _rates(
    t_s: FloatArray, heading_rad: FloatArray, speed_mps: FloatArray, max_gap_s: float, lags: int
) -> _Samples:
    """Mean yaw rates between each heading sample and the next `lags` ones.

    The noise of a heading difference does not grow with the baseline while the turn does,
    so longer baselines (overlapping, all of them) raise the signal-to-noise ratio. Heading
    noise is position noise over distance travelled, so a rate's weight is (v * dt)^2.
    """
    a: list[FloatArray] = []
    b: list[FloatArray] = []
    rates: list[FloatArray] = []
    weights: list[FloatArray] = []
    for lag in range(1, lags + 1):
        if t_s.size <= lag:
            break
        dt = t_s[lag:] - t_s[:-lag]
        # Every step inside the baseline must be short: across a dropout the heading change
        # is taken the short way round, which a turn during the dropout makes wrong.
        ok = (_max_step(t_s, lag) <= max_gap_s) & (dt > 0)
        dt = np.where(ok, dt, 1.0)
        v = np.minimum(speed_mps[lag:], speed_mps[:-lag])
        a.append(t_s[:-lag])
        b.append(t_s[lag:])
        rates.append(np.where(ok, _wrapped_sum(heading_rad, lag) / dt, np.nan))
        weights.append(np.where(ok & np.isfinite(v), (np.nan_to_num(v) * dt) ** 2, 0.0))
    if not a:
        empty = np.empty(0)
        return _Samples(empty, empty, empty, empty)
    return _Samples(*(np.concatenate(part) for part in (a, b, rates, weights)))


def _max_step(t_s: FloatArray, lag: int) -> FloatArray:
    """Longest single step within each window of `lag` steps, shape (N - lag,)."""
    steps = np.diff(t_s)
    out = steps[: steps.size - lag + 1].copy()
    for k in range(1, lag):
        out = np.maximum(out, steps[k : steps.size - lag + 1 + k])
    return out


def _wrapped_sum(heading_rad: FloatArray, lag: int) -> FloatArray:
    """Heading change over `lag` steps as a sum of shortest-way-round steps (no unwrap across
    gaps: a NaN step makes the sum NaN)."""
    step = (np.diff(heading_rad) + math.pi) % (2 * math.pi) - math.pi
    csum = np.concatenate([[0.0], np.cumsum(np.nan_to_num(step))])
    bad = np.concatenate([[0], np.cumsum(~np.isfinite(step))])
    out: FloatArray = np.where(bad[lag:] - bad[:-lag] > 0, np.nan, csum[lag:] - csum[:-lag])
    return out


def _thin(t_s: FloatArray, min_dt_s: float) -> npt.NDArray[np.intp]:
    keep: list[int] = []
    last = -math.inf
    for i, t in enumerate(t_s):
        if t - last >= min_dt_s - 1e-6:
            keep.append(i)
            last = float(t)
    return np.asarray(keep, dtype=np.intp)


def _local_xy_m(lat_deg: FloatArray, lon_deg: FloatArray) -> tuple[FloatArray, FloatArray]:
    """East/north metres about the track's mean: a drive spans a few km, so equirectangular
    is far below GPS noise (and keeps ml/sync.py free of ml/geo.py, written in parallel)."""
    if lat_deg.size == 0:
        return lat_deg.copy(), lon_deg.copy()
    lat0 = math.radians(float(np.mean(lat_deg)))
    x = np.radians(lon_deg - np.mean(lon_deg)) * _EARTH_RADIUS_M * math.cos(lat0)
    y = np.radians(lat_deg - np.mean(lat_deg)) * _EARTH_RADIUS_M
    return x, y
