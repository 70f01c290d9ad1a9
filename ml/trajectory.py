"""THE per-second speed and steering of a future trajectory, and back (one definition).

DESIGN.md, domain notes: labels, baselines and metrics all use these two functions, so a
method that predicts (speed, steering) and one that predicts points are scored on the same
footing. The trajectory is the paper's 7 x 1 s of future ego-frame points p_1..p_7
(x forward, y left, origin p_0 = the car at time t).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

TRAJ_STEPS = 7  # future points p_1..p_7 (paper: 7 s of future trajectory)
TRAJ_STEP_S = 1.0


def traj_to_speed_steering(
    traj_m: npt.ArrayLike, step_s: float = TRAJ_STEP_S
) -> tuple[FloatArray, FloatArray]:
    """THE per-step speed and steering of an ego-frame trajectory.

    traj_m (..., K, 2): points p_1..p_K in the ego frame at time t (x forward, y left), one
    every step_s; p_0 is the origin. speed_k = |p_k - p_(k-1)| / step_s (m/s) and
    steering_k = atan2 of p_k - p_(k-1) in that same ego frame (rad, left positive).
    Returns speed_mps (..., K), steering_rad (..., K). A zero step has steering 0.
    """
    p = np.asarray(traj_m, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 2:
        raise ValueError("traj_m must be (..., K, 2)")
    prev = np.concatenate((np.zeros_like(p[..., :1, :]), p[..., :-1, :]), axis=-2)
    step = p - prev
    speed = np.hypot(step[..., 0], step[..., 1]) / step_s
    steering = np.arctan2(step[..., 1], step[..., 0])
    return speed, steering


def speed_steering_to_traj(
    speed_mps: npt.ArrayLike, steering_rad: npt.ArrayLike, step_s: float = TRAJ_STEP_S
) -> FloatArray:
    """Exact inverse of :func:`traj_to_speed_steering`: (..., K), (..., K) -> (..., K, 2).

    Steering is the step's direction in the ego frame at time t (not relative to the previous
    step), so each step is placed independently and the points are their running sum.
    """
    speed = np.asarray(speed_mps, dtype=np.float64)
    steering = np.asarray(steering_rad, dtype=np.float64)
    if speed.shape != steering.shape or speed.ndim < 1:
        raise ValueError("speed_mps and steering_rad must both be (..., K)")
    step = np.stack((np.cos(steering), np.sin(steering)), axis=-1) * (speed * step_s)[..., None]
    return np.cumsum(step, axis=-2)
