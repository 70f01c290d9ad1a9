"""Automatic video-GPS clock-offset estimation (issue 5, item 4).

Phones stamp the video and the GPS fixes with different clocks, and the drive's start time is
known only to a second or worse. No anchor system estimates the offset; they ask the user.
Here the camera's own motion is measured from the frames and matched against the GPS:

- `MotionEstimator` runs inside the single decode pass of `ml.frames`: corners tracked with
  pyramidal Lucas-Kanade between small grayscale frames 0.2 s apart give a yaw-rate proxy
  (the median of their depth-free rotational shift; the dense median of the upper image is
  kept as `yaw_method="dense"`), and dense optical flow (DIS, or Farnebäck) over the same pair
  a forward-speed proxy (the ground's vertical flow scaled by f / y^2, which is speed /
  camera height).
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

The bottom section renders synthetic drives whose camera motion is known (tests, bench), like
`ml.video.write_test_video`.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from ml.track import Track

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]

_EARTH_RADIUS_M: Final = 6_371_008.8


# --------------------------------------------------------------------------- camera motion


@dataclass(frozen=True)
class MotionConfig:
    """How camera motion is measured from the decoded frames."""

    flow_width_px: int = 160
    flow_height_px: int = 90
    motion_fps: float = 10.0  # flow estimates per second (each between two consecutive frames)
    # DIS 'fast' costs 0.36 ms a 160x90 pair against Farnebäck's 2.4 ms, for the same yaw
    # proxy (r = 0.998 with the truth on the synthetic drive) and a slightly noisier speed
    # proxy (r = 0.91 vs 0.93): the flow was the largest cost of the single pass at 720p.
    flow_method: Literal["dis_fast", "dis_medium", "farneback"] = "dis_fast"
    hfov_deg: float = 65.0  # typical phone video; only scales the yaw proxy, sync is scale-free
    # Yaw from tracked corners (sparse Lucas-Kanade) rather than the dense far-region flow.
    # Measured on the drive world (issue 5; 3 x 4 min): the dense median trails the true yaw
    # rate by 0.15-0.2 s, corner tracks over 0.1 s by ~0.06 s. The dense flow of a town's
    # flat facades mixes in their parallax: whenever the camera moves sideways (the car
    # crabs in a turn) that parallax reads as yaw and, crabbing being in step with the yaw
    # *acceleration*, as a time shift. Corners (windows, roof lines, far edges) are tracked
    # precisely and include the distant ones, so the median leans to pure rotation.
    yaw_method: Literal["corners", "dense"] = "corners"
    # Corner tracks span this (6 frames at 30 fps): a larger shift than one frame's, against
    # the same tracking error. Drive world, yaw-rate lag behind the truth: 1 frame 0.09 s,
    # 0.1 s 0.06 s; offset errors with 0.2 s the smallest of the three.
    yaw_pair_s: float = 0.2
    yaw_rows: tuple[float, float] = (0.02, 0.67)  # where corners are looked for
    max_corners: int = 200
    # Rows (fractions of the height) of the far region (yaw) and of the ground (speed);
    # a phone on a windscreen mount sees the horizon near the middle.
    horizon_row: float = 0.5
    far_rows: tuple[float, float] = (0.05, 0.45)
    # The nearest ground (bottom rows) moves too fast for small-frame flow, and a car bonnet
    # often hides it.
    ground_rows: tuple[float, float] = (0.56, 0.8)

    def __post_init__(self) -> None:
        if self.flow_width_px < 32 or self.flow_height_px < 18:
            raise ValueError(f"flow size must be at least 32x18, got {self.flow_size_px}")
        if self.flow_method not in ("dis_fast", "dis_medium", "farneback"):
            raise ValueError(f"unknown flow_method {self.flow_method!r}")
        if not 0 < self.motion_fps <= 120:
            raise ValueError(f"motion_fps must be in (0, 120], got {self.motion_fps}")
        if not 10 <= self.hfov_deg <= 170:
            raise ValueError(f"hfov_deg must be in [10, 170], got {self.hfov_deg}")
        if self.yaw_method not in ("corners", "dense"):
            raise ValueError(f"unknown yaw_method {self.yaw_method!r}")
        if not 0 < self.yaw_pair_s <= 0.5 or self.max_corners < 10:
            raise ValueError("yaw_pair_s must be in (0, 0.5] s and max_corners >= 10")
        for name in ("far_rows", "ground_rows", "yaw_rows"):
            lo, hi = getattr(self, name)
            if not 0 <= lo < hi <= 1:
                raise ValueError(f"{name} must be 0 <= lo < hi <= 1, got {(lo, hi)}")
        if not self.far_rows[1] <= self.horizon_row < self.ground_rows[0]:
            raise ValueError("need far_rows above horizon_row and ground_rows below it")

    @property
    def flow_size_px(self) -> tuple[int, int]:
        return self.flow_width_px, self.flow_height_px

    @property
    def focal_px(self) -> float:
        return self.flow_width_px / 2 / math.tan(math.radians(self.hfov_deg) / 2)


@dataclass(frozen=True)
class MotionSeries:
    """Camera motion proxies on the video clock; all arrays shape (M,)."""

    t_s: FloatArray  # midpoint of the frame pair (yaw_pair_s apart), drive start + pts * time_base
    yaw_rate_rps: FloatArray  # counter-clockwise seen from above (turning left is positive)
    speed_proxy_ps: FloatArray  # ground flow: forward speed / camera height on flat ground

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def save(self, path: Path) -> None:
        with path.open("wb") as fh:
            np.savez(
                fh, t_s=self.t_s, yaw_rate_rps=self.yaw_rate_rps, speed_proxy_ps=self.speed_proxy_ps
            )

    @classmethod
    def load(cls, path: Path) -> MotionSeries:
        with np.load(path) as data:
            return cls(data["t_s"], data["yaw_rate_rps"], data["speed_proxy_ps"])


class MotionEstimator:
    """Streaming: push every decoded grayscale frame in order; keeps only the last ~yaw_pair_s."""

    def __init__(self, config: MotionConfig) -> None:
        self.config = config
        self._ring: deque[tuple[float, U8Array]] = deque()
        self._next_t_s = -math.inf
        self._t: list[float] = []
        self._yaw: list[float] = []
        self._exp: list[float] = []
        self._grid = _FlowGrid.make(config)
        self._flow = _flow_function(config.flow_method)
        self._corners = _CornerYaw(config) if config.yaw_method == "corners" else None

    def push(self, gray: U8Array, t_s: float) -> None:
        """gray: HxW uint8 (any size; resized to the flow size); t_s on the video clock."""
        import cv2

        small = gray
        if gray.shape != (self.config.flow_height_px, self.config.flow_width_px):
            resized = cv2.resize(gray, self.config.flow_size_px, interpolation=cv2.INTER_AREA)
            small = np.asarray(resized, dtype=np.uint8)
        small = np.ascontiguousarray(small)
        if self._ring and not t_s > self._ring[-1][0]:
            return  # not after the last frame: no time difference to measure a rate over
        self._ring.append((t_s, small))
        # Frames up to half a frame (at 120 fps) short of yaw_pair_s still count as that old.
        tolerance_s = 0.5 / 120
        while (
            len(self._ring) > 2 and self._ring[1][0] <= t_s - self.config.yaw_pair_s + tolerance_s
        ):
            self._ring.popleft()
        if len(self._ring) < 2 or t_s < self._next_t_s:
            return
        old_t_s, old = self._ring[0]
        if self._corners is not None and old_t_s > t_s - self.config.yaw_pair_s + tolerance_s:
            return  # the ring does not span yaw_pair_s yet (start of the video)
        self._next_t_s = max(self._next_t_s + 1 / self.config.motion_fps, t_s - tolerance_s)
        # Both proxies over the same pair, so they share one time: its midpoint. Dense flow
        # over 0.1 s still has small (a few px) displacements at the flow size.
        dt_s = t_s - old_t_s
        yaw_px, exp = self._grid.measure(self._flow(old, small))
        if self._corners is not None:
            yaw_rad = self._corners.measure(old, small)
            yaw = yaw_rad / dt_s if math.isfinite(yaw_rad) else yaw_px / self.config.focal_px / dt_s
        else:
            yaw = yaw_px / self.config.focal_px / dt_s
        self._t.append((t_s + old_t_s) / 2)
        self._yaw.append(yaw)
        self._exp.append(exp / dt_s)

    def series(self) -> MotionSeries:
        return MotionSeries(
            np.asarray(self._t, dtype=np.float64),
            np.asarray(self._yaw, dtype=np.float64),
            np.asarray(self._exp, dtype=np.float64),
        )


class _CornerYaw:
    """Yaw angle between two frames from corners tracked with pyramidal Lucas-Kanade.

    A yaw w moves a pixel x px right of the centre by w (f + x^2 / f) px, whatever its depth,
    so each track gives w and the median over tracks drops moving cars and near parallax.
    """

    _MIN_TRACKS: Final = 10

    def __init__(self, config: MotionConfig) -> None:
        h, w = config.flow_height_px, config.flow_width_px
        self._mask = np.zeros((h, w), dtype=np.uint8)
        margin = max(2, w // 40)
        self._mask[int(config.yaw_rows[0] * h) : int(config.yaw_rows[1] * h), margin:-margin] = 255
        self._f = config.focal_px
        self._cx = w / 2
        self._max = config.max_corners

    def measure(self, old: U8Array, new: U8Array) -> float:
        """Yaw (rad, left positive) from old to new; NaN when too few corners track."""
        import cv2

        pts = cv2.goodFeaturesToTrack(old, self._max, 0.01, 3, mask=self._mask)
        if pts is None or len(pts) < self._MIN_TRACKS:
            return math.nan
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(old, new, pts, None, winSize=(9, 9), maxLevel=2)
        ok = status.ravel() == 1
        if int(ok.sum()) < self._MIN_TRACKS:
            return math.nan
        start = pts.reshape(-1, 2)[ok].astype(np.float64)
        shift = nxt.reshape(-1, 2)[ok].astype(np.float64) - start
        x = start[:, 0] - self._cx
        return float(np.median(shift[:, 0] / (self._f + x * x / self._f)))


FlowFunction = Callable[[U8Array, U8Array], npt.NDArray[np.float32]]


def _flow_function(method: str) -> FlowFunction:
    """Dense flow prev -> next as HxWx2 float32 (u right, v down) in px."""
    import cv2

    if method == "farneback":

        def farneback(prev: U8Array, nxt: U8Array) -> npt.NDArray[np.float32]:
            flow = cv2.calcOpticalFlowFarneback(prev, nxt, None, 0.5, 3, 13, 3, 5, 1.1, 0)
            return np.asarray(flow, dtype=np.float32)

        return farneback
    preset = {"dis_fast": cv2.DISOPTICAL_FLOW_PRESET_FAST}.get(
        method, cv2.DISOPTICAL_FLOW_PRESET_MEDIUM
    )
    dis = cv2.DISOpticalFlow.create(preset)

    def dis_flow(prev: U8Array, nxt: U8Array) -> npt.NDArray[np.float32]:
        out = np.zeros((*prev.shape, 2), dtype=np.float32)  # not an initial guess: overwritten
        flow = dis.calc(np.ascontiguousarray(prev), np.ascontiguousarray(nxt), out)
        return np.asarray(flow, dtype=np.float32)

    return dis_flow


@dataclass(frozen=True)
class _FlowGrid:
    far: tuple[slice, slice]
    ground: tuple[slice, slice]
    ground_scale: FloatArray  # f / y^2 per ground row (y: px below the horizon), shape (h, 1)

    @classmethod
    def make(cls, config: MotionConfig) -> _FlowGrid:
        h, w = config.flow_height_px, config.flow_width_px
        margin = w // 16  # image borders have no flow support on one side
        cols = slice(margin, w - margin)
        far = (slice(int(config.far_rows[0] * h), int(config.far_rows[1] * h)), cols)
        g0, g1 = int(config.ground_rows[0] * h), int(config.ground_rows[1] * h)
        y = np.arange(g0, g1, dtype=np.float64) + 0.5 - config.horizon_row * h
        return cls(far, (slice(g0, g1), cols), (config.focal_px / y**2)[:, None])

    def measure(self, flow: npt.NDArray[np.float32]) -> tuple[float, float]:
        """(median far horizontal flow px, median ground v * f / y^2) of an HxWx2 flow.

        On flat ground seen from height h, forward motion V moves a point y px below the
        horizon down by v = V y^2 / (h f) px per unit time, so v f / y^2 = V / h for every
        ground pixel: the median is a robust speed proxy. A yaw adds v = w x y / f, odd in x.
        """
        yaw_px = float(np.median(flow[self.far][..., 0]))
        speed = float(np.median(flow[self.ground][..., 1] * self.ground_scale))
        return yaw_px, speed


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


# --------------------------------------------------------------------------- synthetic drives


@dataclass(frozen=True)
class SyntheticMotion:
    """Known camera motion on a fine time grid; t_s = 0 is the first video frame."""

    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray  # counter-clockwise from east
    speed_mps: FloatArray
    yaw_rate_rps: FloatArray
    video_s: float  # the video covers [0, video_s]

    def at(self, t_s: float) -> tuple[float, float, float]:
        return (
            float(np.interp(t_s, self.t_s, self.x_m)),
            float(np.interp(t_s, self.t_s, self.y_m)),
            float(np.interp(t_s, self.t_s, self.heading_rad)),
        )


MotionKind = Literal["curvy", "straight", "still"]


def synthetic_motion(
    seed: int, video_s: float = 40.0, kind: MotionKind = "curvy", margin_s: float = 8.0
) -> SyntheticMotion:
    """A seeded drive: random left/right turns (5-20 deg/s) and a varying speed (4-14 m/s);
    'straight' keeps a constant 10 m/s and no turns, 'still' stands still."""
    rng = np.random.default_rng(seed)
    dt = 1e-3
    t = np.arange(-margin_s, video_s + margin_s + dt / 2, dt)
    yaw = np.zeros_like(t)
    speed = np.full_like(t, 10.0 if kind == "straight" else 0.0)
    if kind == "curvy":
        for centre in np.arange(t[0] + rng.uniform(1, 4), t[-1], rng.uniform(4.5, 7.0)):
            amp = math.radians(rng.uniform(5, 20)) * rng.choice([-1.0, 1.0])
            yaw += amp * np.exp(
                -0.5 * ((t - centre - rng.uniform(-1, 1)) / rng.uniform(0.7, 1.6)) ** 2
            )
        phase, period = rng.uniform(0, 2 * math.pi), rng.uniform(12, 20)
        speed = 9.0 + 4.0 * np.sin(2 * math.pi * t / period + phase) + rng.uniform(-1, 1)
    heading = rng.uniform(-math.pi, math.pi) + np.concatenate(
        [[0.0], np.cumsum((yaw[1:] + yaw[:-1]) / 2 * dt)]
    )
    vx, vy = speed * np.cos(heading), speed * np.sin(heading)
    x = np.concatenate([[0.0], np.cumsum((vx[1:] + vx[:-1]) / 2 * dt)])
    y = np.concatenate([[0.0], np.cumsum((vy[1:] + vy[:-1]) / 2 * dt)])
    return SyntheticMotion(t, x, y, heading, speed, yaw, video_s)


def synthetic_track(
    motion: SyntheticMotion,
    video_start_s: float,
    offset_s: float,
    seed: int,
    sigma_m: float = 4.0,
    tau_s: float = 30.0,
    base_lat_deg: float = 44.43,
    base_lon_deg: float = 26.10,
) -> Track:
    """1 Hz fixes at whole GPS-clock seconds, t_gps = video_start_s + t + offset_s, with
    Gauss-Markov position noise and bearing/speed from central differences of the noisy fixes."""
    rng = np.random.default_rng(seed + 10_007)
    lo = video_start_s + offset_s + float(motion.t_s[0])
    hi = video_start_s + offset_s + float(motion.t_s[-1])
    t_gps = np.arange(math.ceil(lo), math.floor(hi) + 1, 1.0)
    t_true = t_gps - video_start_s - offset_s
    x = np.interp(t_true, motion.t_s, motion.x_m) + _gauss_markov(t_gps.size, sigma_m, tau_s, rng)
    y = np.interp(t_true, motion.t_s, motion.y_m) + _gauss_markov(t_gps.size, sigma_m, tau_s, rng)
    dx, dy = np.gradient(x, t_gps), np.gradient(y, t_gps)
    speed = np.hypot(dx, dy)
    bearing = np.where(speed > 0.5, np.degrees(np.arctan2(dx, dy)) % 360.0, np.nan)
    lat0 = math.radians(base_lat_deg)
    return Track(
        t_s=t_gps,
        lat_deg=base_lat_deg + np.degrees(y / _EARTH_RADIUS_M),
        lon_deg=base_lon_deg + np.degrees(x / (_EARTH_RADIUS_M * math.cos(lat0))),
        alt_m=np.full(t_gps.size, np.nan),
        speed_mps=speed,
        bearing_deg=bearing,
        accuracy_m=np.full(t_gps.size, sigma_m * 1.25),
        source_format="csv",
    )


def _gauss_markov(n: int, sigma_m: float, tau_s: float, rng: np.random.Generator) -> FloatArray:
    phi = math.exp(-1.0 / tau_s)
    out = np.empty(n)
    out[0] = rng.normal(0.0, sigma_m)
    steps = rng.normal(0.0, sigma_m * math.sqrt(1 - phi * phi), size=n)
    for k in range(1, n):
        out[k] = phi * out[k - 1] + steps[k]
    return out


class WorldRenderer:
    """Pinhole camera 1.4 m above a textured ground plane, with a textured panorama at
    infinity above the horizon; band-limited textures and distance fog avoid aliasing."""

    def __init__(self, width_px: int, height_px: int, hfov_deg: float, seed: int) -> None:
        rng = np.random.default_rng(seed + 20_011)
        self._ground = _smooth_noise(rng, (512, 512), sigma_cells=4.0)  # 0.25 m cells
        self._sky = _smooth_noise(rng, (256, 2048), sigma_cells=5.0)
        f = width_px / 2 / math.tan(math.radians(hfov_deg) / 2)
        xc = np.arange(width_px) + 0.5 - width_px / 2
        yc = np.arange(height_px) + 0.5 - height_px / 2
        below = yc > 0.5
        fwd = 1.4 * f / yc[below]  # ground distance of each lower row
        self._rows_below = below
        self._fwd_m = fwd[:, None] * np.ones((1, width_px))
        self._left_m = -xc[None, :] * fwd[:, None] / f
        self._fog = np.exp(-self._fwd_m / 25.0)
        self._sky_az = np.arctan2(-xc, f)[None, :] * np.ones((int((~below).sum()), 1))
        el = np.arctan2(-yc[~below][:, None], np.hypot(f, xc)[None, :])
        self._sky_row = np.clip(el / math.radians(45) * 255, 0, 255)
        self._shape = (height_px, width_px)

    def render(self, x_m: float, y_m: float, heading_rad: float) -> U8Array:
        """HxWx3 uint8 RGB seen from (x_m, y_m) looking along heading_rad."""
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        gx = x_m + self._fwd_m * c - self._left_m * s
        gy = y_m + self._fwd_m * s + self._left_m * c
        ground = _bilinear(self._ground, gy / 0.25, gx / 0.25)
        ground = ground * self._fog + 0.5 * (1 - self._fog)
        az = (heading_rad + self._sky_az) % (2 * math.pi) / (2 * math.pi) * 2048
        sky = _bilinear(self._sky, self._sky_row, az)
        gray = np.empty(self._shape)
        gray[self._rows_below] = ground
        gray[~self._rows_below] = sky
        tint = np.where(self._rows_below[:, None, None], [[[0.9, 0.85, 0.7]]], [[[0.7, 0.85, 1.0]]])
        return np.clip(gray[..., None] * tint * 255, 0, 255).astype(np.uint8)


def _smooth_noise(
    rng: np.random.Generator, shape: tuple[int, int], sigma_cells: float
) -> FloatArray:
    """Periodic Gaussian-filtered white noise scaled to [0, 1]."""
    noise = rng.normal(size=shape)
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.fftfreq(shape[1])[None, :]
    kernel = np.exp(-2 * (math.pi * sigma_cells) ** 2 * (kx**2 + ky**2))
    field_ = np.real(np.fft.ifft2(np.fft.fft2(noise) * kernel))
    field_ = (field_ - field_.mean()) / (4 * field_.std()) + 0.5
    out: FloatArray = np.clip(field_, 0.0, 1.0)
    return out


def _bilinear(tex: FloatArray, row: FloatArray, col: FloatArray) -> FloatArray:
    """Periodic bilinear lookup."""
    h, w = tex.shape
    r0, c0 = np.floor(row), np.floor(col)
    fr, fc = row - r0, col - c0
    r0i, c0i = r0.astype(np.int64) % h, c0.astype(np.int64) % w
    r1i, c1i = (r0i + 1) % h, (c0i + 1) % w
    top = tex[r0i, c0i] * (1 - fc) + tex[r0i, c1i] * fc
    bottom = tex[r1i, c0i] * (1 - fc) + tex[r1i, c1i] * fc
    out: FloatArray = top * (1 - fr) + bottom * fr
    return out


def render_synthetic_video(
    path: str | os.PathLike[str],
    motion: SyntheticMotion,
    *,
    width_px: int = 160,
    height_px: int = 90,
    fps: int = 30,
    hfov_deg: float = 65.0,
    seed: int = 0,
    render_scale: int = 1,
    noise_levels: int = 0,
    preset: str = "veryfast",
) -> Path:
    """Real H.264 MP4 of the motion's video span (pts = frame index at 1/fps).

    render_scale > 1 renders at 1/render_scale of the size and upscales, and noise_levels adds
    +-noise_levels of sensor-like noise: for big files that must cost what a camera's video
    costs to decode (an upscaled render alone compresses to a fraction of a phone's bitrate).
    """
    import av
    import cv2

    out = Path(path)
    renderer = WorldRenderer(width_px // render_scale, height_px // render_scale, hfov_deg, seed)
    n = round(motion.video_s * fps) + 1
    rng = np.random.default_rng(seed + 30_011)
    shape = (height_px, width_px, 3)
    noise = [
        rng.integers(-noise_levels, noise_levels + 1, size=shape, dtype=np.int16) for _ in range(7)
    ]
    with av.open(str(out), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps), options={"preset": preset})
        stream.width, stream.height, stream.pix_fmt = width_px, height_px, "yuv420p"
        stream.codec_context.gop_size = fps  # one keyframe per second, like phones
        for i in range(n):
            rgb = renderer.render(*motion.at(i / fps))
            if render_scale > 1:
                big = cv2.resize(rgb, (width_px, height_px), interpolation=cv2.INTER_LINEAR)
                rgb = np.asarray(big, dtype=np.uint8)
            if noise_levels:
                rgb = np.clip(rgb + noise[i % len(noise)], 0, 255).astype(np.uint8)
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return out
