"""Synthetic drives whose camera motion is known: the test world of video-GPS sync.

`synthetic_motion` draws a seeded drive on a fine time grid (t_s = 0 is the first video frame);
`synthetic_track` samples 1 Hz phone fixes from it with the one Gauss-Markov error model of
`ml.sim.phone_gps`; `ml.sim.synthetic_video.render_synthetic_video` films it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from ml.sim.phone_gps import gauss_markov_2d
from ml.track import Track

FloatArray = npt.NDArray[np.float64]

_EARTH_RADIUS_M: Final = 6_371_008.8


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
    err_m = gauss_markov_2d(t_gps.size, 1.0, sigma_m, tau_s, rng)
    x = np.interp(t_true, motion.t_s, motion.x_m) + err_m[:, 0]
    y = np.interp(t_true, motion.t_s, motion.y_m) + err_m[:, 1]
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
