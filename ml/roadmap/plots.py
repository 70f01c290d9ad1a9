"""PNG views of a map for people (issue 6): the map over its traces, a join close-up, a route
with the navigation net's crops along it.

Figures are made with matplotlib's object API and the Agg canvas, never pyplot: no global
backend state, safe in worker threads and without a display. Files are written to a temporary
name and renamed (DESIGN.md convention 2); PNG metadata carries no software version, so one
figure gives the same bytes on every machine with the same matplotlib.
"""

from __future__ import annotations

import io
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from ml.roadmap.graph import SegmentId, TurnId
from ml.roadmap.map import RoadMap, successors
from ml.roadmap.raster import AreaRaster, area_raster, ego_crop, route_layer
from ml.roadmap.routing import Route

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]

DPI = 110
TRACE_STYLE = {"color": "0.55", "linewidth": 0.5, "alpha": 0.35}


def save_png(fig: Figure, out_path: Path) -> Path:
    """Write the figure as a PNG atomically (temp name, then rename), readable by others."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_path.name}.", dir=out_path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=DPI, metadata={"Software": None})
        os.replace(tmp, out_path)
        out_path.chmod(0o644)  # mkstemp makes it 0600; an artifact is for others to read
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out_path


def _png_bytes(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _draw_traces(ax: Axes, traces: Sequence[FloatArray]) -> None:
    # One LineCollection, not a plot() per trace: hundreds of km of traces draw in a second.
    lines = [np.asarray(t, dtype=np.float64).reshape(-1, 2) for t in traces]
    if lines:
        ax.add_collection(LineCollection(lines, **TRACE_STYLE, zorder=1))


def _colour(i: int) -> tuple[float, float, float, float]:
    # tab10 stepped by 3: segments consecutive in id order (often a road and its turns)
    # get clearly different colours.
    rgba: tuple[float, float, float, float] = colormaps["tab10"]((3 * i) % 10)
    return rgba


def _draw_segments(ax: Axes, road_map: RoadMap, arrows: bool = True) -> None:
    for i, seg_id in enumerate(sorted(road_map.segments, key=str)):
        _, xy = road_map.samples(seg_id)
        turn = isinstance(seg_id, TurnId)
        colour = _colour(i)
        ax.plot(xy[:, 0], xy[:, 1], color=colour, linewidth=1.0 if turn else 1.6, zorder=3)
        if arrows and not turn and xy.shape[0] >= 3:
            # Directed segments: an arrowhead mid-road tells the two directions apart.
            k = xy.shape[0] // 2
            ax.annotate(
                "",
                xy=(float(xy[k + 1, 0]), float(xy[k + 1, 1])),
                xytext=(float(xy[k - 1, 0]), float(xy[k - 1, 1])),
                arrowprops={"arrowstyle": "-|>", "color": colour, "lw": 1.0},
                zorder=4,
            )


def _short(node_id: str) -> str:
    # SUMO cluster ids run to 60 characters; a label that long hides the map under it.
    return node_id if len(node_id) <= 14 else node_id[:12] + ".."


def _draw_nodes(ax: Axes, road_map: RoadMap, labels: bool = True) -> None:
    for n in road_map.nodes.nodes:
        ax.add_patch(
            Circle((n.x_m, n.y_m), n.radius_m, fill=False, edgecolor="k", linewidth=0.8, zorder=5)
        )
        if labels:
            ax.text(
                n.x_m,
                n.y_m,
                _short(n.node_id),
                fontsize=6,
                ha="center",
                va="center",
                zorder=6,
                clip_on=True,
            )


def _finish(ax: Axes, title: str) -> None:
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(title, fontsize=9)


def map_over_traces_figure(
    road_map: RoadMap, traces: Sequence[FloatArray], title: str | None = None
) -> Figure:
    """Raw traces (local frame (N, 2) each) faint, segments coloured, node discs as circles."""
    fig = Figure(figsize=(8, 8), layout="constrained")
    ax = fig.add_subplot()
    _draw_traces(ax, traces)
    _draw_segments(ax, road_map)
    _draw_nodes(ax, road_map)
    _finish(
        ax,
        title
        or f"{len(road_map.roads())} roads, {len(road_map.turns())} turns, "
        f"{len(road_map.nodes.nodes)} nodes over {len(traces)} traces",
    )
    return fig


def plot_map_over_traces(
    road_map: RoadMap,
    traces: Sequence[FloatArray],
    out_path: Path,
    title: str | None = None,
) -> Path:
    return save_png(map_over_traces_figure(road_map, traces, title), out_path)


def map_over_traces_png(
    road_map: RoadMap, traces: Sequence[FloatArray], title: str | None = None
) -> bytes:
    """The same figure as PNG bytes, for storing as an artifact."""
    return _png_bytes(map_over_traces_figure(road_map, traces, title))


def busiest_node(road_map: RoadMap) -> str:
    """The node with the most turn segments (ties: smallest id): the best join to look at."""
    counts = {n.node_id: 0 for n in road_map.nodes.nodes}
    for t in road_map.turns():
        counts[t.node] = counts.get(t.node, 0) + 1
    return min(counts, key=lambda k: (-counts[k], k))


def _node_segments(road_map: RoadMap, node_id: str) -> list[SegmentId]:
    """Turns at the node and the roads that end or start at it."""
    out: list[SegmentId] = [t for t in road_map.turns() if t.node == node_id]
    out += [r for r in road_map.roads() if node_id in (r.from_node, r.to_node)]
    return out


def plot_join_closeup(
    road_map: RoadMap,
    out_path: Path,
    node_id: str | None = None,
    traces: Sequence[FloatArray] = (),
    half_width_m: float | None = None,
) -> Path:
    """Zoom on one node: its turns and roads with their 1 m samples and their end points.

    Starts are squares, ends circles: where segments join, an end and the next start sit on
    one spot (pinned joins, ml.roadmap.align.pin_joins); the title gives the largest gap.
    """
    node_id = node_id or busiest_node(road_map)
    node = road_map.nodes.by_id(node_id)
    half = half_width_m or node.radius_m + 15.0
    fig = Figure(figsize=(7, 7), layout="constrained")
    ax = fig.add_subplot()
    _draw_traces(ax, traces)
    segs = _node_segments(road_map, node_id)
    gap_max = 0.0
    for i, seg_id in enumerate(sorted(segs, key=str)):
        seg = road_map.segments[seg_id]
        _, xy = road_map.samples(seg_id)
        colour = _colour(i)
        ax.plot(xy[:, 0], xy[:, 1], ".-", color=colour, linewidth=1.0, markersize=2.5, zorder=3)
        start, end = seg.xy_m(0.0), seg.xy_m(seg.length_m)
        ax.plot(*start, "s", color=colour, markersize=6, fillstyle="none", zorder=4)
        ax.plot(*end, "o", color=colour, markersize=4, zorder=4)
        for q in successors(seg_id, road_map.segments):
            gap = float(np.linalg.norm(end - road_map.segments[q].xy_m(0.0)))
            gap_max = max(gap_max, gap)
    _draw_nodes(ax, road_map)
    ax.set_xlim(node.x_m - half, node.x_m + half)
    ax.set_ylim(node.y_m - half, node.y_m + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(
        f"node {node_id}: {len(segs)} segments; largest join gap {gap_max * 100:.1f} cm",
        fontsize=9,
    )
    return save_png(fig, out_path)


def crop_poses(route: Route, n: int) -> FloatArray:
    """n poses (x_m, y_m, heading_rad) at equal spacing along the route's geometry."""
    g = np.asarray(route.geometry_m, dtype=np.float64)
    s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(g, axis=0).T))))
    at = np.linspace(0.0, s[-1], n + 2)[1:-1]  # not the ends: the pose and the arrival
    x, y = np.interp(at, s, g[:, 0]), np.interp(at, s, g[:, 1])
    k = np.clip(np.searchsorted(s, at), 1, len(s) - 1)
    d = g[k] - g[k - 1]
    return np.stack((x, y, np.arctan2(d[:, 1], d[:, 0])), axis=1)


def overlay_rgb(all_roads: U8Array, route: U8Array) -> U8Array:
    """Two crop layers as one RGB image: all roads grey, the route red."""
    a = all_roads.astype(np.float64) * 0.55
    r = route.astype(np.float64)
    rgb = np.stack((np.maximum(a, r), a * (1 - r / 255.0), a * (1 - r / 255.0)), axis=-1)
    return np.asarray(np.round(rgb), dtype=np.uint8)


def plot_route_crops(
    road_map: RoadMap,
    route: Route,
    out_path: Path,
    n_crops: int = 4,
    size_px: int = 128,
    layers: tuple[AreaRaster, AreaRaster] | None = None,
) -> Path:
    """The route on the map, and below it n_crops ego crops (both layers) along the route.

    layers: (all roads, route) from ml.roadmap.raster; rendered here when not given.
    """
    if layers is None:
        area = area_raster(road_map)
        layers = (area, route_layer(area, road_map, route.segments))
    poses = crop_poses(route, n_crops)
    fig = Figure(figsize=(2.2 * n_crops + 0.6, 2.2 * n_crops + 2.4), layout="constrained")
    grid = fig.add_gridspec(2, n_crops, height_ratios=(n_crops, 1))
    ax = fig.add_subplot(grid[0, :])
    _draw_segments(ax, road_map, arrows=False)
    g = route.geometry_m
    ax.plot(g[:, 0], g[:, 1], color="red", linewidth=3.0, alpha=0.6, zorder=6)
    _draw_nodes(ax, road_map)
    for i, (x, y, h) in enumerate(poses):
        ax.annotate(
            str(i + 1),
            xy=(x + 25 * math.cos(h), y + 25 * math.sin(h)),
            xytext=(x, y),
            arrowprops={"arrowstyle": "-|>", "color": "k", "lw": 1.2},
            fontsize=8,
            zorder=7,
        )
    shown = [f"{i.maneuver} at {_short(i.node_id)}" for i in route.instructions[:4]]
    more = len(route.instructions) - len(shown)
    turns = ", ".join(shown) + (f", +{more} more" if more > 0 else "") if shown else "no turn"
    _finish(ax, f"route {route.length_m:.0f} m: {turns}")
    for i, (x, y, h) in enumerate(poses):
        crop = overlay_rgb(
            ego_crop(layers[0], (x, y), h, size_px), ego_crop(layers[1], (x, y), h, size_px)
        )
        cax = fig.add_subplot(grid[1, i])
        cax.imshow(crop, interpolation="nearest")
        cax.plot([(size_px - 1) / 2], [(size_px - 1) / 2], "^", color="cyan", markersize=5)
        cax.set_title(f"{i + 1}: {size_px} m, heading up", fontsize=7)
        cax.set_xticks([])
        cax.set_yticks([])
    return save_png(fig, out_path)
