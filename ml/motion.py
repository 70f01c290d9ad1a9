"""Camera motion from the decoded frames: yaw-rate and forward-speed proxies (issue 5, item 4).

`MotionEstimator` runs inside the single decode pass of `ml.frames`: corners tracked with
pyramidal Lucas-Kanade between small grayscale frames 0.2 s apart give a yaw-rate proxy (the
median of their depth-free rotational shift; the dense median of the upper image is kept as
`yaw_method="dense"`), and dense optical flow (DIS, or Farnebäck) over the same pair a
forward-speed proxy (the ground's vertical flow scaled by f / y^2, which is speed / camera
height). `ml.sync` matches the resulting `MotionSeries` against the GPS.

OpenCV is imported inside the functions that use it, so `MotionSeries` (saved next to a
drive's frames) loads with numpy alone.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]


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
