"""Annotation on the drive world, against its exact ground truth (issue 5's "Show").

    python bench/annotate_world.py [--drives 4] [--minutes 5] [--seed 7] [--dir DIR]

Simulates phone drives (or reuses DIR), runs the same annotation step as the annotate.drive
job on what a phone uploads, and scores it with the truth the world kept apart: label
position error vs the raw GPS error, heading and speed error, the 7 s future trajectory's ADE,
and the estimated video-GPS clock offset vs the injected one. Prints a table; exits 0.
Targets: position RMS <= 0.6 x raw GPS RMS, median heading error <= 2 deg, ADE <= 1.5 m,
speed MAE <= 0.3 m/s, offset within 0.1 s on >= 90 % of drives.
"""

import argparse
import csv
import json
import tempfile
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from ml.data.frames import FrameStore
from ml.drive_annotation import LABELS, REPORT, DriveAnnotationConfig, annotate_drive
from ml.geo import LocalFrame, angle_diff_rad, world_to_ego
from ml.gps import parse_gps
from ml.sim.world import WorldConfig, simulate_world


@dataclass
class Score:
    name: str
    raw_rms_m: float
    pos_rms_m: float
    heading_med_deg: float
    speed_mae_mps: float
    ade_m: float
    offset_err_s: float
    confident: bool


def _columns(path: Path) -> dict[str, np.ndarray]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    numeric = [k for k in rows[0] if k not in ("frame_md5", "edge_id")]
    return {k: np.array([float(r[k]) for r in rows]) for k in numeric}


def _score(uploads: Path, truth_dir: Path, work: Path) -> Score:
    meta = json.loads((uploads / "metadata.json").read_text())
    truth = json.loads((truth_dir / "truth.json").read_text())
    poses = _columns(truth_dir / "poses.csv")
    gps_truth = _columns(truth_dir / "gps_truth.csv")
    track = parse_gps((uploads / meta["gps_file"]).read_bytes())
    start_s = datetime.fromisoformat(meta["started_at"]).timestamp()
    config = DriveAnnotationConfig().with_camera(meta["camera"]["hfov_deg"])
    out = annotate_drive(config, uploads / meta["video_file"], track, start_s, work / uploads.name)
    report = json.loads((out / REPORT).read_text())
    labels = dict(np.load(out / LABELS))
    video_t_s = FrameStore(out / "frames").t_s - start_s

    frame = LocalFrame(float(poses["lat_deg"][0]), float(poses["lon_deg"][0]))
    tx, ty = frame.to_local(poses["lat_deg"], poses["lon_deg"])
    lx, ly = frame.to_local(labels["lat_deg"], labels["lon_deg"])
    true_x = np.interp(video_t_s, poses["t_s"], tx)
    true_y = np.interp(video_t_s, poses["t_s"], ty)
    true_h = np.interp(video_t_s, poses["t_s"], np.unwrap(poses["heading_rad"]))
    true_v = np.interp(video_t_s, poses["t_s"], poses["speed_mps"])
    ok = labels["state_valid"]
    pos_err = np.hypot(lx - true_x, ly - true_y)[ok]
    head_err = np.abs(np.degrees(angle_diff_rad(labels["heading_rad"][ok], true_h[ok])))
    moving = true_v[ok] > 2.0  # heading is undefined at a standstill

    fut = labels["future_valid"]
    steps = np.arange(1, 8)
    ade = []
    for i in np.flatnonzero(fut):
        t = video_t_s[i] + steps
        if t[-1] > poses["t_s"][-1]:
            continue
        fx, fy = world_to_ego(
            np.interp(t, poses["t_s"], tx),
            np.interp(t, poses["t_s"], ty),
            true_x[i],
            true_y[i],
            true_h[i],
        )
        ade.append(
            np.mean(
                np.hypot(labels["future_xy_m"][i, :, 0] - fx, labels["future_xy_m"][i, :, 1] - fy)
            )
        )
    raw = np.hypot(
        gps_truth["x_m"] - gps_truth["true_x_m"], gps_truth["y_m"] - gps_truth["true_y_m"]
    )
    sync = report["sync"]
    return Score(
        name=uploads.name,
        raw_rms_m=float(np.sqrt(np.mean(raw**2))),
        pos_rms_m=float(np.sqrt(np.mean(pos_err**2))),
        heading_med_deg=float(np.median(head_err[moving])) if moving.any() else float("nan"),
        speed_mae_mps=float(np.mean(np.abs(labels["speed_mps"][ok] - true_v[ok]))),
        ade_m=float(np.mean(ade)) if ade else float("nan"),
        offset_err_s=abs(float(sync["offset_s"]) - float(truth["true_clock_offset_s"])),
        confident=bool(sync["confident"]),
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drives", type=int, default=4)
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--dir", type=Path, help="reuse (or keep) the simulated world here")
    args = parser.parse_args()
    root = args.dir or Path(tempfile.mkdtemp(prefix="navloc-annotate-world-"))
    if not (root / "uploads").is_dir():
        print(f"simulating {args.drives} x {args.minutes} min drives into {root} ...")
        simulate_world(WorldConfig(drives=args.drives, minutes=args.minutes, seed=args.seed), root)
    scores = [
        _score(folder, root / "truth" / folder.name, root / "annotated")
        for folder in sorted((root / "uploads").iterdir())
    ]
    header = ("drive", "raw GPS m", "label m", "ratio", "head deg", "speed", "ADE m", "|d off| s")
    print(" ".join(f"{h:>10}" for h in header), "confident")
    for s in scores:
        row = (
            s.raw_rms_m,
            s.pos_rms_m,
            s.pos_rms_m / s.raw_rms_m,
            s.heading_med_deg,
            s.speed_mae_mps,
            s.ade_m,
            s.offset_err_s,
        )
        print(f"{s.name:>10}", " ".join(f"{v:10.3f}" for v in row), s.confident)
    ratio = np.mean([s.pos_rms_m / s.raw_rms_m for s in scores])
    heading = np.nanmedian([s.heading_med_deg for s in scores])
    speed = np.mean([s.speed_mae_mps for s in scores])
    ade = np.nanmean([s.ade_m for s in scores])
    within = np.mean([s.offset_err_s <= 0.1 for s in scores])
    print(f"position RMS / raw GPS RMS {ratio:.2f} (target <= 0.6)")
    print(f"median heading error {heading:.2f} deg (target <= 2)")
    print(f"speed MAE {speed:.2f} m/s (target <= 0.3)")
    print(f"future ADE {ade:.2f} m (target <= 1.5)")
    print(f"clock offset within 0.1 s on {within:.0%} of drives (target >= 90 %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
