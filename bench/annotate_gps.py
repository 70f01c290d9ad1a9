"""GPS annotation benchmark: RTS smoother vs the paper's local polynomial fits.

    python bench/annotate_gps.py [--seeds 5] [--duration-s 600]

Two worlds (``ml.sim.label_worlds``: a synthetic drive with Gauss-Markov phone GPS, also run
without Doppler, the worst case; and the real comma2k19 drive in
../shared/data/comma2k19_example1_seg40), each labelled with both smoothers
(``AnnotateConfig.smoother``) and scored against ground truth.

Figures per row: raw fix error RMS, label position RMS (and its ratio to raw), median
heading error, speed MAE (vs truth; comma: vs CAN speed), ADE and FDE of the 7 x 1 s future
vs the true future, MAE of the 7 per-second speeds. Issue-5 targets (synthetic): ratio <= 0.6,
heading <= 2 deg, ADE <= 1.5 m, speed MAE <= 0.3 m/s.

tests/ml/test_annotate.py asserts on the same worlds and scores (imported from ml.sim, not
from here: tests never import bench/).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from ml.annotate import SMOOTHERS, AnnotateConfig, annotate_track  # noqa: E402
from ml.clean import NoiseConfig  # noqa: E402
from ml.sim.label_worlds import (  # noqa: E402
    COMMA_DRIVE,
    comma_pose_track,
    comma_world,
    label_ade_m,
    score,
    synthetic_world,
)

COMMA = REPO_ROOT.parent / "shared" / "data" / COMMA_DRIVE


def no_doppler(config: AnnotateConfig) -> AnnotateConfig:
    return replace(config, noise=replace(config.noise, use_doppler=False))


_COLUMNS = (
    ("raw_rms_m", "raw m", 6),
    ("pos_rms_m", "pos m", 6),
    ("ratio", "ratio", 6),
    ("heading_med_deg", "hdg° med", 8),
    ("heading_p95_deg", "hdg° p95", 8),
    ("speed_mae_mps", "spd MAE", 7),
    ("ade_m", "ADE m", 6),
    ("fde_m", "FDE m", 6),
    ("speed7_mae_mps", "spd7 MAE", 8),
    ("wall_s", "wall s", 6),
)


def _row(name: str, smoother: str, figures: dict[str, float]) -> str:
    cells = [f"{figures[key]:{width}.2f}" for key, _, width in _COLUMNS]
    return f"{name:34s} {smoother:5s} " + " ".join(cells)


def _header() -> str:
    return f"{'world':34s} {'smth':5s} " + " ".join(f"{label:>{w}s}" for _, label, w in _COLUMNS)


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    return {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--duration-s", type=float, default=600.0)
    args = parser.parse_args()
    print(_header())
    for smoother in SMOOTHERS:
        config = AnnotateConfig(smoother=smoother)
        # tau 30 s is the world; tau 5 s shows what decorrelating error allows.
        for doppler, tau_s in ((True, 30.0), (False, 30.0), (True, 5.0)):
            conf = config if doppler else no_doppler(config)
            rows = [
                score(synthetic_world(seed, args.duration_s, tau_s=tau_s, doppler=doppler), conf)
                for seed in range(args.seeds)
            ]
            kind = "doppler" if doppler else "no-doppler"
            print(_row(f"synthetic x{args.seeds} tau={tau_s:g} {kind}", smoother, _mean(rows)))
    if COMMA.is_dir():
        for receiver in ("ublox", "qcom"):
            for smoother in SMOOTHERS:
                print(
                    _row(
                        f"comma2k19 {receiver}",
                        smoother,
                        score(comma_world(COMMA, receiver), AnnotateConfig(smoother=smoother)),
                    )
                )
        pose_labels, _ = annotate_track(
            comma_pose_track(COMMA), comma_world(COMMA, "ublox").frame_t_s
        )
        for receiver in ("ublox", "qcom"):
            world = comma_world(COMMA, receiver)
            for smoother in SMOOTHERS:
                labels, _ = annotate_track(
                    world.track, world.frame_t_s, AnnotateConfig(smoother=smoother)
                )
                ade, n = label_ade_m(labels, pose_labels)
                print(
                    f"comma2k19 {receiver} {smoother}: labels vs fused-pose labels "
                    f"ADE {ade:.2f} m ({n} frames)"
                )
    else:
        print(f"(comma2k19 skipped: {COMMA} absent)")
    print(f"defaults: {NoiseConfig()}")


if __name__ == "__main__":
    main()
