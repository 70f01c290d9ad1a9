"""The scorer's picture: truth under the map, and where GEO found no partner (issue 18).

Grey: the ground truth (cut to the driven roads when traces were given); red: the map. Blue
dots are truth samples no map sample matched (missed road), orange dots map samples no truth
sample matched (spurious, misplaced or drawn twice). Matplotlib's object API and the Agg canvas,
as ml.roadmap.plots, and the same atomic write.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from ml.roadmap.plots import save_png
from ml.roadmap.score import ScoreResult

FloatArray = npt.NDArray[np.float64]


# Junction classes of ml.roadmap.diagnose drawn over the map: (marker, colour).
MARK_STYLE = {
    "broken": ("X", "magenta"),
    "branch_missing": ("s", "tab:cyan"),
    "unmapped": ("o", "black"),
}


def score_figure(
    result: ScoreResult,
    traces_xy_m: Sequence[FloatArray] = (),
    title: str = "",
    marks: Mapping[str, FloatArray] | None = None,
) -> Figure:
    """The figure of the module docstring; marks: (K, 2) points per label (junction classes
    of ml.roadmap.diagnose, in MARK_STYLE or drawn as plus signs)."""
    fig = Figure(figsize=(12, 12))
    ax = fig.add_subplot()
    for trace in traces_xy_m[:300]:  # enough to see where they run; all would be a grey blot
        ax.plot(trace[:, 0], trace[:, 1], color="0.85", linewidth=0.3)
    ax.add_collection(
        LineCollection(list(result.truth.segments_xy_m), colors="0.45", linewidths=2.2)
    )
    ax.add_collection(LineCollection(list(result.cand.segments_xy_m), colors="red", linewidths=0.7))
    truth_hit = np.zeros(len(result.truth_samples.xy_m), dtype=bool)
    truth_hit[result.map_match[result.map_match >= 0]] = True
    missed = result.truth_samples.xy_m[~truth_hit]
    extra = result.map_samples.xy_m[result.map_match < 0]
    ax.scatter(missed[:, 0], missed[:, 1], s=5, color="tab:blue", label="truth unmatched")
    ax.scatter(extra[:, 0], extra[:, 1], s=5, color="tab:orange", label="map unmatched")
    for label, xy in (marks or {}).items():
        if len(xy):
            marker, colour = MARK_STYLE.get(label, ("+", "green"))
            ax.scatter(xy[:, 0], xy[:, 1], s=60, marker=marker, color=colour, label=label)
    s = result.score
    ax.set_title(
        f"{title}  GEO P/R/F1 {s.geo.precision:.3f}/{s.geo.recall:.3f}/{s.geo.f1:.3f}  "
        f"TOPO {s.topo.pooled.precision:.3f}/{s.topo.pooled.recall:.3f}/{s.topo.pooled.f1:.3f}"
    )
    ax.legend(loc="upper right")
    ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return fig


def plot_score(
    result: ScoreResult,
    out_path: Path,
    traces_xy_m: Sequence[FloatArray] = (),
    title: str = "",
    marks: Mapping[str, FloatArray] | None = None,
) -> Path:
    """Write the score figure as a PNG; returns its path."""
    return save_png(score_figure(result, traces_xy_m, title, marks), out_path)
