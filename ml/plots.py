"""Figures people would rather look at than read: one PNG per annotated drive."""

import io

import matplotlib

matplotlib.use("Agg")  # headless: servers and CI have no display

import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes

from ml.annotate import SmoothedDrive
from ml.sync import SyncResult


def annotation_figure(
    drive: SmoothedDrive,
    labels: dict[str, np.ndarray],
    sync: SyncResult,
    truth_xy_m: npt.NDArray[np.float64] | None = None,
) -> bytes:
    """Raw vs smoothed track (and truth when known), speed and heading over time, and the
    video-GPS offset correlation. Returns PNG bytes."""
    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    _track_panel(axes[0, 0], drive, labels, truth_xy_m)
    t0 = float(labels["t_s"][0]) if len(labels["t_s"]) else 0.0
    _series_panel(axes[0, 1], labels["t_s"] - t0, labels["speed_mps"], "speed (m/s)")
    _series_panel(
        axes[1, 0],
        labels["t_s"] - t0,
        np.degrees(labels["heading_rad"]),
        "heading (deg, ccw from east)",
    )
    _sync_panel(axes[1, 1], sync)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def _track_panel(
    ax: Axes,
    drive: SmoothedDrive,
    labels: dict[str, np.ndarray],
    truth_xy_m: npt.NDArray[np.float64] | None,
) -> None:
    kept = drive.clean.segment_id >= 0
    fx, fy = drive.fixes.x_m, drive.fixes.y_m
    ax.scatter(fx[kept], fy[kept], s=6, c="tab:gray", label="GPS fixes")
    if np.any(~kept):
        ax.scatter(fx[~kept], fy[~kept], s=14, c="tab:red", marker="x", label="dropped fixes")
    if truth_xy_m is not None:
        ax.plot(truth_xy_m[:, 0], truth_xy_m[:, 1], c="tab:green", lw=1.5, label="truth")
    ax.plot(labels["x_m"], labels["y_m"], c="tab:blue", lw=1.2, label="smoothed (frames)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title("track")
    ax.legend(loc="best", fontsize=8)


def _series_panel(
    ax: Axes, t_s: npt.NDArray[np.float64], values: npt.NDArray[np.float64], label: str
) -> None:
    ax.plot(t_s, values, lw=1.0)
    ax.set_xlabel("time since first frame (s)")
    ax.set_ylabel(label)
    ax.grid(alpha=0.3)


def _sync_panel(ax: Axes, sync: SyncResult) -> None:
    ax.plot(sync.offsets_s, sync.corr, lw=1.0)
    ax.axvline(sync.offset_s, c="tab:red" if not sync.confident else "tab:green", ls="--")
    verdict = "applied" if sync.confident else f"not applied: {sync.reason}"
    ax.set_title(f"video-GPS offset {sync.offset_s:+.2f} s ({verdict})", fontsize=9)
    ax.set_xlabel("offset (s), t_gps = t_frame + offset")
    ax.set_ylabel("correlation")
    ax.grid(alpha=0.3)
