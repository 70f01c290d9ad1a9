"""Localization figures: error CDFs of several methods, and a drive seen from above.

matplotlib's object API on the Agg canvas, never pyplot (no global backend state; safe in
worker threads), written to a temporary name and renamed, PNG metadata without the software
version (as ml.roadmap.plots).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from ml.roadmap.map import RoadMap
from ml.roadmap.plots import save_png

FloatArray = npt.NDArray[np.float64]


def error_cdf(errors: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Sorted finite errors (K,) and the share of ALL frames (N,) at or below each.

    NaN marks a frame without an answer: it never counts as within any error, so a method
    that answers 90 % of the frames tops out at 0.9 (its response), and the curves of methods
    with different responses compare fairly.
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    n = e.size
    x = np.sort(e[np.isfinite(e)])
    y = np.arange(1, x.size + 1, dtype=np.float64) / max(n, 1)
    return x, y


def _cdf_axes(ax: Axes, errors: Mapping[str, npt.ArrayLike], xlabel: str, log_x: bool) -> None:
    for name, e in errors.items():
        x, y = error_cdf(e)
        if x.size == 0:
            continue
        if log_x:
            x = np.maximum(x, 1e-2)  # a zero error would fall off a log axis
        ax.step(np.concatenate(([x[0]], x)), np.concatenate(([0.0], y)), where="post", label=name)
    if log_x:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("share of frames (no answer never counts)")
    ax.set_ylim(0.0, 1.0)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")


def plot_error_cdfs(
    pos_errors_m: Mapping[str, npt.ArrayLike],
    orient_errors_deg: Mapping[str, npt.ArrayLike] | None,
    out_path: Path,
    title: str = "",
) -> Path:
    """Error CDFs of several methods on one figure: position (m) and, when given,
    orientation (deg); per method (N,) errors with NaN where it gave no answer."""
    panels = 2 if orient_errors_deg else 1
    fig = Figure(figsize=(6.0 * panels, 4.5))
    axes = fig.subplots(1, panels, squeeze=False)[0]
    _cdf_axes(axes[0], pos_errors_m, "position error (m)", log_x=True)
    if orient_errors_deg:
        _cdf_axes(axes[1], orient_errors_deg, "orientation error (deg)", log_x=True)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, out_path)


def _segments_lines(road_map: RoadMap) -> list[FloatArray]:
    return [road_map.samples(s)[1] for s in sorted(road_map.segments, key=str)]


def plot_topdown(
    road_map: RoadMap,
    true_xy_m: npt.ArrayLike,
    pred_xy_m: Mapping[str, npt.ArrayLike],
    out_path: Path,
    title: str = "",
    margin_m: float = 40.0,
) -> Path:
    """True (N, 2) against predicted positions ({method: (N, 2)}, NaN = no answer) along a
    drive, over the map's segments, framed on the drive."""
    truth = np.asarray(true_xy_m, dtype=np.float64).reshape(-1, 2)
    fig = Figure(figsize=(8.0, 8.0))
    ax = fig.subplots()
    ax.add_collection(
        LineCollection(_segments_lines(road_map), colors="0.75", linewidths=1.0, zorder=1)
    )
    ax.plot(truth[:, 0], truth[:, 1], color="black", linewidth=1.5, label="true", zorder=3)
    for k, (name, p) in enumerate(pred_xy_m.items()):
        xy = np.asarray(p, dtype=np.float64).reshape(-1, 2)
        ok = np.all(np.isfinite(xy), axis=1)
        ax.scatter(
            xy[ok, 0], xy[ok, 1], s=4, color=f"C{k}", label=f"{name} ({ok.mean():.0%})", zorder=2
        )
    finite = truth[np.all(np.isfinite(truth), axis=1)]
    if finite.size:
        lo, hi = finite.min(axis=0) - margin_m, finite.max(axis=0) + margin_m
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(loc="best", fontsize="small", markerscale=3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return save_png(fig, out_path)
