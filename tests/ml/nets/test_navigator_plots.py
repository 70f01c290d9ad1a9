"""Navigation figures: the examples picked for top-down views, and the PNGs written."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ml.evaluate.navigation_plots import (
    pick_examples,
    plot_direction_accuracy,
    plot_mae_vs_horizon,
    plot_trajectories,
)
from ml.trajectory import TRAJ_STEPS
from tests.ml.junction import road_map

PNG = b"\x89PNG\r\n\x1a\n"


def _straight(speed_mps: float, lateral_m: float = 0.0) -> np.ndarray:
    t = np.arange(1, TRAJ_STEPS + 1, dtype=np.float64)
    return np.stack((speed_mps * t, lateral_m * (t / TRAJ_STEPS) ** 2), axis=1)


def test_pick_examples_finds_a_turn_ahead_and_a_straight() -> None:
    true = np.stack(
        [
            _straight(8.0, 2.0),  # 0: gentle drift, moving
            _straight(6.0, 30.0),  # 1: at a node, turns hard later: "before a turn"
            _straight(8.0, 0.0),  # 2: dead straight, moving: "straight"
            _straight(1.0, 0.0),  # 3: straight but crawling
        ]
    )
    true[1, 0, 1] = 0.2  # still straight at 1 s
    at_node = np.array([False, True, False, False])
    speed = np.array([8.0, 6.0, 8.0, 1.0])
    assert pick_examples(true, at_node, speed) == {"turn": 1, "straight": 2}
    assert pick_examples(true, np.zeros(4, dtype=bool), speed) == {"straight": 2}


def test_plots_write_pngs(tmp_path: Path) -> None:
    row = {
        "all": {"speed_mae_mps": [1.0] * TRAJ_STEPS, "steer_mae_deg": [None] + [2.0] * 6},
        "intersection": {"speed_mae_mps": [2.0] * TRAJ_STEPS, "steer_mae_deg": [3.0] * 7},
        "direction_acc": [None, None, 1.0, 0.9, 0.8, 0.8, 0.7],
    }
    rows = {"ours": row, "pilotnet7": row}
    paths = [
        plot_mae_vs_horizon(rows, tmp_path / "mae.png"),
        plot_mae_vs_horizon(rows, tmp_path / "mae_x.png", "intersection"),
        plot_direction_accuracy(rows, tmp_path / "dir.png"),
        plot_trajectories(
            road_map(),
            (-40.0, 0.0, 0.0),
            _straight(6.0) + np.array([-40.0, 0.0]),
            {"ours": _straight(5.0) + np.array([-40.0, 0.0])},
            tmp_path / "top.png",
            "a straight",
        ),
    ]
    for p in paths:
        assert p.read_bytes()[:8] == PNG
