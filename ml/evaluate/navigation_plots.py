"""Navigation figures (issue 16 item 4): MAE against horizon (the paper's steering-error
figure), direction accuracy against horizon (its direction figure), and top-down views of
predicted against true trajectories on the map.

Same canvas rules as ml.evaluate.plots (object API on Agg, atomic PNG writes). Rows are the
metrics dicts of ml.evaluate.navigate_run (`all.speed_mae_mps`, `direction_acc`, ...).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from ml.roadmap.map import RoadMap
from ml.roadmap.plots import save_png  # one PNG writer for every figure
from ml.trajectory import TRAJ_STEP_S, TRAJ_STEPS

FloatArray = npt.NDArray[np.float64]

SECONDS = TRAJ_STEP_S * np.arange(1, TRAJ_STEPS + 1)


def _values(v: list[float | None] | None) -> FloatArray:
    return np.array([np.nan if x is None else x for x in (v or [None] * TRAJ_STEPS)], float)


def plot_mae_vs_horizon(
    rows: Mapping[str, Mapping[str, Any]], out_path: Path, subset: str = "all", title: str = ""
) -> Path:
    """Speed MAE (m/s) and steering MAE (deg) per second, one line per method."""
    fig = Figure(figsize=(11.0, 4.2))
    ax_speed, ax_steer = fig.subplots(1, 2)
    for k, (name, row) in enumerate(rows.items()):
        part = row[subset]
        style = {"color": f"C{k}", "marker": "o", "markersize": 3, "label": name}
        ax_speed.plot(SECONDS, _values(part["speed_mae_mps"]), **style)
        ax_steer.plot(SECONDS, _values(part["steer_mae_deg"]), **style)
    ax_speed.set_ylabel("speed MAE (m/s)")
    ax_steer.set_ylabel("steering MAE (deg)")
    for ax in (ax_speed, ax_steer):
        ax.set_xlabel("horizon (s)")
        ax.set_xticks(SECONDS)
        ax.grid(True, alpha=0.3)
        ax.set_ylim(bottom=0.0)
    ax_steer.legend(loc="upper left", fontsize="small")
    fig.suptitle(title or f"MAE against horizon ({subset} test frames)")
    fig.tight_layout()
    return save_png(fig, out_path)


def plot_direction_accuracy(
    rows: Mapping[str, Mapping[str, Any]], out_path: Path, title: str = ""
) -> Path:
    """Direction accuracy at intersections per second, one line per method."""
    fig = Figure(figsize=(6.5, 4.5))
    ax = fig.subplots()
    for k, (name, row) in enumerate(rows.items()):
        acc = _values(row.get("direction_acc"))
        ax.plot(SECONDS, 100.0 * acc, color=f"C{k}", marker="o", markersize=3, label=name)
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("points on the correct route (%)")
    ax.set_xticks(SECONDS)
    ax.set_ylim(0.0, 100.0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize="small")
    ax.set_title(title or "direction accuracy at intersections")
    fig.tight_layout()
    return save_png(fig, out_path)


def plot_trajectories(
    road_map: RoadMap,
    pose: npt.ArrayLike,
    true_local_m: npt.ArrayLike,
    pred_local_m: Mapping[str, npt.ArrayLike],
    out_path: Path,
    title: str = "",
    half_m: float = 70.0,
) -> Path:
    """One frame from above: the map, the car (x_m, y_m, heading_rad), its true 7 s and each
    method's predicted points ({name: (7, 2)}), all in the local frame."""
    p = np.asarray(pose, dtype=np.float64).reshape(3)
    true = np.asarray(true_local_m, dtype=np.float64).reshape(-1, 2)
    fig = Figure(figsize=(6.5, 6.5))
    ax = fig.subplots()
    lines = [road_map.samples(s)[1] for s in sorted(road_map.segments, key=str)]
    ax.add_collection(LineCollection(lines, colors="0.75", linewidths=1.0, zorder=1))
    path = np.vstack((p[None, :2], true))
    ax.plot(path[:, 0], path[:, 1], color="black", marker="o", markersize=4, label="true", zorder=3)
    for k, (name, pts) in enumerate(pred_local_m.items()):
        xy = np.vstack((p[None, :2], np.asarray(pts, dtype=np.float64).reshape(-1, 2)))
        ax.plot(xy[:, 0], xy[:, 1], color=f"C{k}", marker=".", linewidth=1.0, label=name, zorder=2)
    ax.arrow(p[0], p[1], 6.0 * np.cos(p[2]), 6.0 * np.sin(p[2]), width=0.8, color="red", zorder=4)
    centre = path.mean(axis=0)
    ax.set_xlim(centre[0] - half_m, centre[0] + half_m)
    ax.set_ylim(centre[1] - half_m, centre[1] + half_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return save_png(fig, out_path)


def pick_examples(
    true_m: npt.ArrayLike, at_node: npt.ArrayLike, speed_mps: npt.ArrayLike
) -> dict[str, int]:
    """Example indices worth a top-down view: "turn" (before a turn: at an intersection,
    still straight at 1 s, the largest sideways displacement at 7 s) and "straight" (moving
    > 5 m/s, the smallest); absent when no example qualifies."""
    t = np.asarray(true_m, dtype=np.float64)
    node = np.asarray(at_node, dtype=bool)
    speed = np.asarray(speed_mps, dtype=np.float64)
    lateral = np.abs(t[:, -1, 1]) if t.size else np.zeros(0)
    out: dict[str, int] = {}
    if node.any():
        idx = np.flatnonzero(node)
        before = idx[np.abs(t[idx, 0, 1]) < 1.0]
        idx = before if before.size else idx
        out["turn"] = int(idx[np.argmax(lateral[idx])])
    moving = np.flatnonzero(speed > 5.0)
    if moving.size:
        out["straight"] = int(moving[np.argmin(lateral[moving])])
    return out
