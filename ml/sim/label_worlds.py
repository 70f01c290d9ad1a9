"""Ground-truth worlds for GPS labels, and the score of labels against them.

Two worlds, each a phone-like track plus the dense truth it came from:

synthetic
    A generated drive (curves, 90-degree turns, speed 4-15 m/s, one stop) with phone-like
    GPS at 1 Hz: the one first-order Gauss-Markov position error of `ml.sim.phone_gps`
    (sigma 4 m, tau 30 s per axis), Doppler speed (sigma 0.3 m/s) and bearing (sigma 3 deg),
    accuracy 5 m reported. `doppler=False` drops speed and bearing (positions only).
comma2k19
    A real 60 s drive (the shared data's ``comma2k19_example1_seg40``): u-blox (10 Hz) and
    Qualcomm phone (0.5 Hz) GNSS against the fused per-frame pose (20 Hz) and CAN speed.
    Fix times are the fixes' own UTC stamps mapped to the boot clock through the frames'
    GPS times (the log's receive times lag them by 0.15-0.2 s).

`score` gives: raw fix error RMS, label position RMS (and its ratio to raw), heading error,
speed MAE (vs truth; comma: vs CAN speed), ADE and FDE of the 7 x 1 s future vs the true
future, and MAE of the 7 per-second speeds (`ml.trajectory`). bench/annotate_gps.py prints
them; tests/ml/test_annotate.py asserts on the same figures.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from ml.annotate import AnnotateConfig, annotate_track
from ml.geo import LocalFrame, angle_diff_rad, heading_rad_to_bearing_deg, world_to_ego
from ml.sim.phone_gps import gauss_markov_2d
from ml.track import Track
from ml.trajectory import TRAJ_STEPS, traj_to_speed_steering

FloatArray = npt.NDArray[np.float64]

COMMA_DRIVE: Final = "comma2k19_example1_seg40"
ORIGIN = (44.4268, 26.1025)  # any mid-latitude place; Bucharest
T0_UNIX_S = 1_750_000_000.0


@dataclass(frozen=True)
class Truth:
    """Dense ground truth in `frame`: t_s (M,), x_m, y_m, heading_rad, speed_mps."""

    frame: LocalFrame
    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray
    speed_mps: FloatArray

    def at(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        heading = np.interp(t_s, self.t_s, np.unwrap(self.heading_rad))
        return (
            np.interp(t_s, self.t_s, self.x_m),
            np.interp(t_s, self.t_s, self.y_m),
            heading,
            np.interp(t_s, self.t_s, self.speed_mps),
        )


@dataclass(frozen=True)
class World:
    name: str
    track: Track
    frame_t_s: FloatArray
    truth: Truth
    truth_speed_t_s: FloatArray  # speed reference (truth, or CAN)
    truth_speed_mps: FloatArray


# --------------------------------------------------------------------------- synthetic


def _truth_path(
    duration_s: float, rng: np.random.Generator, hz: float = 50.0
) -> tuple[FloatArray, ...]:
    """Speed and curvature profiles integrated to a path (x, y, heading, speed)."""
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / hz)
    speed = 10.0 + 4.0 * np.sin(2 * np.pi * t / 80.0 + rng.uniform(0, 6.3))
    stop_at = duration_s * 0.55
    # One stop: slow to zero over ~8 s, stand ~6 s, pull away.
    stop = np.clip(np.abs(t - stop_at) / 10.0 - 0.3, 0.0, 1.0)
    speed = np.maximum(speed * stop, 0.0)
    curv = 0.004 * np.sin(2 * np.pi * t / 45.0)  # gentle bends, radius >= 250 m
    for t_turn in np.arange(30.0, duration_s - 15.0, 55.0):
        # A 90-degree turn over ~5 s (radius ~ 30 m at 10 m/s), left or right.
        bump = np.exp(-0.5 * ((t - t_turn) / 1.6) ** 2)
        sign = rng.choice([-1.0, 1.0])
        curv = curv + sign * bump * (math.pi / 2) / (np.sum(bump) / hz * 10.0)
    yaw_rate = speed * curv
    heading = np.cumsum(yaw_rate) / hz + rng.uniform(-np.pi, np.pi)
    x = np.cumsum(speed * np.cos(heading)) / hz
    y = np.cumsum(speed * np.sin(heading)) / hz
    return t, x - x.mean(), y - y.mean(), heading, speed


def synthetic_world(
    seed: int,
    duration_s: float = 600.0,
    sigma_m: float = 4.0,
    tau_s: float = 30.0,
    doppler: bool = True,
    frame_hz: float = 10.0,
) -> World:
    """A generated drive with phone GPS at 1 Hz (see the module docstring); t = 0 at T0_UNIX_S."""
    rng = np.random.default_rng(seed)
    frame = LocalFrame(*ORIGIN)
    t, x, y, heading, speed = _truth_path(duration_s, rng)
    t_fix = np.arange(0.0, duration_s + 1e-9, 1.0)
    err = gauss_markov_2d(t_fix.size, 1.0, sigma_m, tau_s, rng)
    fx = np.interp(t_fix, t, x) + err[:, 0]
    fy = np.interp(t_fix, t, y) + err[:, 1]
    lat, lon = frame.to_wgs84(fx, fy)
    true_speed = np.interp(t_fix, t, speed)
    rep_speed = np.maximum(true_speed + rng.normal(0, 0.3, t_fix.size), 0.0)
    bearing = heading_rad_to_bearing_deg(np.interp(t_fix, t, heading)) + rng.normal(
        0, 3.0, t_fix.size
    )
    bearing = np.where(true_speed > 0.5, bearing % 360.0, np.nan)
    nan = np.full(t_fix.size, np.nan)
    track = Track(
        t_s=T0_UNIX_S + t_fix,
        lat_deg=lat,
        lon_deg=lon,
        alt_m=nan,
        speed_mps=rep_speed if doppler else nan,
        bearing_deg=bearing if doppler else nan,
        accuracy_m=np.full(t_fix.size, 1.25 * sigma_m),
        source_format="csv",
    )
    truth = Truth(frame, T0_UNIX_S + t, x, y, heading, speed)
    frames = T0_UNIX_S + np.arange(0.0, duration_s, 1.0 / frame_hz)
    name = f"synthetic s={sigma_m:g} tau={tau_s:g}" + ("" if doppler else " no-doppler")
    return World(name, track, frames, truth, truth.t_s, speed)


# --------------------------------------------------------------------------- comma2k19


def comma_world(drive_dir: Path, receiver: str) -> World:
    """receiver 'ublox' (10 Hz) or 'qcom' (phone, 0.5 Hz) vs the fused pose; boot clock.

    drive_dir: the comma2k19 segment folder (``COMMA_DRIVE`` under the shared data).
    """
    if receiver not in ("ublox", "qcom"):
        raise ValueError(receiver)
    frames = np.loadtxt(drive_dir / "frames_wgs84.csv", delimiter=",", skiprows=1)
    boot_t, tow = frames[:, 1], frames[:, 3]
    boot_to_tow = float(np.median(tow - boot_t))
    value = np.load(drive_dir / f"processed_log/GNSS/live_gnss_{receiver}/value")
    # GPS time = UTC + 18 leap seconds (2018); week 2012 as in frame_gps_times.
    week = int(frames[0, 2])
    fix_tow = value[:, 3] / 1000.0 - 315_964_800.0 - week * 604_800.0 + 18.0
    t_fix = fix_tow - boot_to_tow
    nan = np.full(t_fix.size, np.nan)
    track = Track(
        t_s=t_fix,
        lat_deg=value[:, 0],
        lon_deg=value[:, 1],
        alt_m=value[:, 4],
        speed_mps=value[:, 2],
        bearing_deg=value[:, 5],
        accuracy_m=nan,  # the log has none: NoiseConfig.default_accuracy_m applies
        source_format="csv",
    )
    frame = LocalFrame.for_points(frames[:, 4], frames[:, 5])
    px, py = frame.to_local(frames[:, 4], frames[:, 5])
    # Heading of the fused pose from its own motion (frames_wgs84 gives it from ENU velocity).
    heading = np.radians(90.0 - frames[:, 8])
    truth = Truth(frame, boot_t, px, py, heading, frames[:, 7])
    can_t = np.load(drive_dir / "processed_log/CAN/speed/t")
    can_v = np.load(drive_dir / "processed_log/CAN/speed/value").ravel()
    return World(f"comma2k19 {receiver}", track, boot_t.copy(), truth, can_t, can_v)


def comma_pose_track(drive_dir: Path) -> Track:
    """The fused per-frame pose (20 Hz) as a track, to label with the same pipeline."""
    frames = np.loadtxt(drive_dir / "frames_wgs84.csv", delimiter=",", skiprows=1)
    n = frames.shape[0]
    return Track(
        t_s=frames[:, 1],
        lat_deg=frames[:, 4],
        lon_deg=frames[:, 5],
        alt_m=frames[:, 6],
        speed_mps=frames[:, 7],
        bearing_deg=frames[:, 8],
        accuracy_m=np.full(n, 0.2),  # fused INS/GNSS/vision: decimetres
        source_format="csv",
    )


def label_ade_m(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> tuple[float, int]:
    """Mean distance between two label sets' 7 future points, over frames valid in both."""
    both = a["future_valid"] & b["future_valid"]
    dist = np.linalg.norm(a["future_xy_m"][both] - b["future_xy_m"][both], axis=-1)
    return float(np.mean(dist)), int(both.sum())


# --------------------------------------------------------------------------- scoring


def truth_future(truth: Truth, t_s: FloatArray) -> FloatArray:
    """(N, 7, 2) true ego-frame future at t+1..t+7 s."""
    x0, y0, h0, _ = truth.at(t_s)
    steps = np.arange(1, TRAJ_STEPS + 1, dtype=np.float64)
    fx, fy, _, _ = truth.at((t_s[:, None] + steps[None, :]).ravel())
    fwd, left = world_to_ego(
        fx.reshape(-1, TRAJ_STEPS),
        fy.reshape(-1, TRAJ_STEPS),
        x0[:, None],
        y0[:, None],
        h0[:, None],
    )
    return np.stack((fwd, left), axis=-1)


def score(world: World, config: AnnotateConfig) -> dict[str, float]:
    """Label errors against the world's truth (see the module docstring)."""
    started = time.perf_counter()
    labels, report = annotate_track(world.track, world.frame_t_s, config, frame=world.truth.frame)
    wall_s = time.perf_counter() - started
    truth = world.truth
    fx, fy = truth.frame.to_local(world.track.lat_deg, world.track.lon_deg)
    tx, ty, _, _ = truth.at(world.track.t_s)
    inside = (world.track.t_s >= truth.t_s[0]) & (world.track.t_s <= truth.t_s[-1])
    raw = np.hypot(fx - tx, fy - ty)[inside]
    ok = labels["state_valid"] & (labels["t_s"] >= truth.t_s[0]) & (labels["t_s"] <= truth.t_s[-1])
    t = labels["t_s"][ok]
    x, y, h, _ = truth.at(t)
    pos_err = np.hypot(labels["x_m"][ok] - x, labels["y_m"][ok] - y)
    moving = np.interp(t, truth.t_s, truth.speed_mps) > 1.0
    head_err = np.degrees(np.abs(angle_diff_rad(labels["heading_rad"][ok], h)))[moving]
    ref_speed = np.interp(t, world.truth_speed_t_s, world.truth_speed_mps)
    fut = labels["future_valid"] & (labels["t_s"] + TRAJ_STEPS <= truth.t_s[-1])
    true_fut = truth_future(truth, labels["t_s"][fut])
    dist = np.linalg.norm(labels["future_xy_m"][fut] - true_fut, axis=-1)
    true_speed_k, _ = traj_to_speed_steering(true_fut)
    return {
        "raw_rms_m": float(np.sqrt(np.mean(raw**2))),
        "pos_rms_m": float(np.sqrt(np.mean(pos_err**2))),
        "ratio": float(np.sqrt(np.mean(pos_err**2)) / np.sqrt(np.mean(raw**2))),
        "heading_med_deg": float(np.median(head_err)),
        "heading_p95_deg": float(np.percentile(head_err, 95)),
        "speed_mae_mps": float(np.mean(np.abs(labels["speed_mps"][ok] - ref_speed))),
        "ade_m": float(np.mean(dist)),
        "fde_m": float(np.mean(dist[:, -1])),
        "speed7_mae_mps": float(np.mean(np.abs(labels["future_speed_mps"][fut] - true_speed_k))),
        "frames_future": float(fut.sum()),
        "rejected": float(sum(s["n_rejected_by_smoother"] for s in report["segments"])),
        "wall_s": wall_s,
    }
