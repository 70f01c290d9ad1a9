"""The density skeleton: the floor every map builder must beat (issue 18, "Show").

The few-dozen-line baseline of the map-construction literature: rasterize where the traces
go, keep cells enough distinct traces cross, thin the mask to one-pixel lines, read the lines
as a graph. It knows nothing of directions, nodes or turns; a builder that scores below it on
a data set is doing worse than counting.

Steps (``skeleton_lines_m``): each trace densified to <= cell_m / 2 between fixes (fixes
farther apart than ``max_join_m`` are not joined); the cells each trace touches, widened by
one cell either side, counted once per trace; cells of >= ``min_traces`` traces kept, closed
(one-cell holes filled) and stripped of specks; Zhang-Suen thinning (numpy: opencv-headless has
no ximgproc and scikit-image is not a dependency); the pixel graph cut into chains between
junction and end pixels; spurs shorter than ``spur_m`` pruned; each chain simplified.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
U8Array = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class SkeletonConfig:
    cell_m: float = 2.0
    min_traces: int = 2  # a cell one trace crosses is that trace's noise, not a road
    max_join_m: float = 200.0  # fixes farther apart are a gap, not a straight road
    spur_m: float = 25.0  # dead-end chains shorter than this off a junction are thinning hair
    min_component_m: float = 50.0
    simplify_m: float = 1.0
    # The closing's kernel, in cells: 3 is the floor's 3 x 3 square (one-cell holes), wider a
    # disc that fills wider gaps between kept cells before thinning.
    close_cells: int = 3

    def __post_init__(self) -> None:
        for name in ("cell_m", "max_join_m", "spur_m", "min_component_m"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"SkeletonConfig.{name} must be positive")
        if self.min_traces < 1 or self.simplify_m < 0 or self.close_cells < 3:
            raise ValueError(f"invalid SkeletonConfig {self}")


# --------------------------------------------------------------------------- raster


def _densify(xy: FloatArray, step_m: float, max_join_m: float) -> list[FloatArray]:
    """Points <= step_m apart along the fixes, split where two fixes are a gap apart."""
    d = np.diff(xy, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    pieces: list[FloatArray] = []
    for part in np.split(np.arange(len(xy)), np.flatnonzero(length > max_join_m) + 1):
        if len(part) < 2:
            continue
        p = xy[part]
        seg = np.hypot(*np.diff(p, axis=0).T)
        s = np.concatenate(([0.0], np.cumsum(seg)))
        q = np.linspace(0.0, s[-1], max(2, math.ceil(s[-1] / step_m) + 1))
        pieces.append(np.stack([np.interp(q, s, p[:, c]) for c in range(2)], axis=1))
    return pieces


@dataclass(frozen=True)
class Raster:
    """Cell (i, j) covers x in origin_x + [j, j+1) cell_m, y in origin_y + [i, i+1) cell_m."""

    origin_m: tuple[float, float]
    cell_m: float
    shape: tuple[int, int]

    def to_m(self, ij: IntArray) -> FloatArray:
        """(K, 2) (row, col) -> (K, 2) cell centres (x, y) in metres."""
        x = self.origin_m[0] + (ij[:, 1] + 0.5) * self.cell_m
        y = self.origin_m[1] + (ij[:, 0] + 0.5) * self.cell_m
        return np.stack((x, y), axis=1)


def trace_density(
    traces_xy_m: Sequence[FloatArray], config: SkeletonConfig
) -> tuple[npt.NDArray[np.int32], Raster]:
    """Per cell, the number of distinct traces within one cell of it."""
    per_trace = [
        np.concatenate(parts)
        for xy in traces_xy_m
        if len(xy) >= 2
        and (
            parts := _densify(
                np.asarray(xy, dtype=np.float64), config.cell_m / 2, config.max_join_m
            )
        )
    ]
    if not per_trace:
        raise ValueError("no trace has two fixes to draw a road with")
    allxy = np.concatenate(per_trace)
    # Cells on the one grid of multiples of cell_m: the densities of two sets of traces add
    # up cell by cell (add_density), which an incremental map build relies on.
    lo = (np.floor(allxy.min(axis=0) / config.cell_m) - 3) * config.cell_m
    hi = allxy.max(axis=0) + 3 * config.cell_m
    shape = (int((hi[1] - lo[1]) // config.cell_m) + 1, int((hi[0] - lo[0]) // config.cell_m) + 1)
    raster = Raster((float(lo[0]), float(lo[1])), config.cell_m, shape)
    # Flat offsets of a cell's 3 x 3 neighbourhood (the raster has a 3-cell margin).
    offsets = np.array([di * shape[1] + dj for di in (-1, 0, 1) for dj in (-1, 0, 1)])
    counted: list[IntArray] = []
    for p in per_trace:
        ij = np.floor((p[:, ::-1] - lo[::-1]) / config.cell_m).astype(np.int64)
        # A trace's own cells first (a car waiting at a light fills one cell many times),
        # then their neighbourhoods, each cell once per trace.
        own = np.unique(ij[:, 0] * shape[1] + ij[:, 1])
        counted.append(np.unique((own[:, None] + offsets[None, :]).ravel()))
    density = np.bincount(np.concatenate(counted), minlength=shape[0] * shape[1])
    return density.astype(np.int32).reshape(shape), raster


def add_density(
    a: tuple[npt.NDArray[np.int32], Raster], b: tuple[npt.NDArray[np.int32], Raster]
) -> tuple[npt.NDArray[np.int32], Raster]:
    """The density of two sets of traces from each one's (trace_density, the same cell):
    the count of distinct traces per cell adds up, as the sets share no trace."""
    (da, ra), (db, rb) = a, b
    if ra.cell_m != rb.cell_m:
        raise ValueError(f"cells differ: {ra.cell_m} and {rb.cell_m} m")
    cell = ra.cell_m
    lo = np.minimum(ra.origin_m, rb.origin_m)
    hi = np.maximum(
        np.array(ra.origin_m) + np.array(ra.shape[::-1]) * cell,
        np.array(rb.origin_m) + np.array(rb.shape[::-1]) * cell,
    )
    shape = (round((hi[1] - lo[1]) / cell), round((hi[0] - lo[0]) / cell))
    out = np.zeros(shape, dtype=np.int32)
    for d, r in ((da, ra), (db, rb)):
        j0, i0 = (round((r.origin_m[k] - lo[k]) / cell) for k in range(2))
        out[i0 : i0 + d.shape[0], j0 : j0 + d.shape[1]] += d
    return out, Raster((float(lo[0]), float(lo[1])), cell, shape)


# --------------------------------------------------------------------------- thinning


def zhang_suen(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """Zhang & Suen (CACM 1984) thinning of a binary image to 8-connected one-pixel lines."""
    img = np.pad(mask.astype(np.uint8), 1)
    while True:
        changed = False
        for first in (True, False):
            p2, p3, p4 = img[:-2, 1:-1], img[:-2, 2:], img[1:-1, 2:]
            p5, p6, p7 = img[2:, 2:], img[2:, 1:-1], img[2:, :-2]
            p8, p9 = img[1:-1, :-2], img[:-2, :-2]
            ring = (p2, p3, p4, p5, p6, p7, p8, p9, p2)
            b = sum(p.astype(np.int32) for p in ring[:8])
            a = sum(((ring[i] == 0) & (ring[i + 1] == 1)).astype(np.int32) for i in range(8))
            if first:
                c = (p2 * p4 * p6 == 0) & (p4 * p6 * p8 == 0)
            else:
                c = (p2 * p4 * p8 == 0) & (p2 * p6 * p8 == 0)
            drop = (img[1:-1, 1:-1] == 1) & (b >= 2) & (b <= 6) & (a == 1) & c
            if drop.any():
                img[1:-1, 1:-1][drop] = 0
                changed = True
        if not changed:
            return img[1:-1, 1:-1].astype(bool)


# --------------------------------------------------------------------------- graph


def pixel_graph(skel: npt.NDArray[np.bool_]) -> tuple[IntArray, IntArray]:
    """Skeleton pixels (K, 2) (row, col) and their links (E, 2), 8-connected; a diagonal link
    is left out where a two-step path through a 4-neighbour joins the same pixels, so a corner
    is not a triangle (a false junction)."""
    ij = np.argwhere(skel).astype(np.int64)
    index = np.full(skel.shape, -1, dtype=np.int64)
    index[ij[:, 0], ij[:, 1]] = np.arange(len(ij))
    padded = np.pad(index, 1, constant_values=-1)
    links: list[IntArray] = []
    r, c = ij[:, 0] + 1, ij[:, 1] + 1
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        other = padded[r + di, c + dj]
        ok = other >= 0
        if di and dj:
            # The 4-neighbours shared by the two diagonal pixels.
            ok &= (padded[r + di, c] < 0) & (padded[r, c + dj] < 0)
        links.append(np.stack((np.arange(len(ij))[ok], other[ok]), axis=1))
    return ij, np.concatenate(links)


def _chains(n: int, links: IntArray) -> list[list[int]]:
    """Paths of pixels between pixels of degree != 2 (and closed loops, once each)."""
    nbrs: list[list[int]] = [[] for _ in range(n)]
    for a, b in links.tolist():
        nbrs[a].append(b)
        nbrs[b].append(a)
    key = [len(v) != 2 for v in nbrs]
    seen: set[tuple[int, int]] = set()
    chains: list[list[int]] = []

    def walk(start: int, nxt: int) -> list[int]:
        path = [start, nxt]
        seen.add((start, nxt))
        seen.add((nxt, start))
        while not key[path[-1]] and path[-1] != start:
            a, b = nbrs[path[-1]]
            step = b if a == path[-2] else a
            seen.add((path[-1], step))
            seen.add((step, path[-1]))
            path.append(step)
        return path

    for v in range(n):
        if key[v]:
            for w in nbrs[v]:
                if (v, w) not in seen:
                    chains.append(walk(v, w))
    for v in range(n):  # loops with no junction
        if not key[v] and nbrs[v] and (v, nbrs[v][0]) not in seen:
            chains.append(walk(v, nbrs[v][0]))
    return chains


def _prune(chains: list[FloatArray], spur_m: float) -> list[FloatArray]:
    """Dead-end chains shorter than spur_m whose other end is a junction, dropped until none
    is left (thinning leaves such hairs on every wide blob)."""
    while True:
        ends: dict[tuple[float, float], int] = {}
        for c in chains:
            for p in (c[0], c[-1]):
                k = (float(p[0]), float(p[1]))
                ends[k] = ends.get(k, 0) + 1
        keep = []
        for c in chains:
            da = ends[(float(c[0][0]), float(c[0][1]))]
            db = ends[(float(c[-1][0]), float(c[-1][1]))]
            length = float(np.sum(np.hypot(*np.diff(c, axis=0).T)))
            spur = (da == 1 and db >= 3) or (db == 1 and da >= 3)
            if not (spur and length < spur_m):
                keep.append(c)
        if len(keep) == len(chains):
            return keep
        chains = keep


def skeleton_lines_m(
    traces_xy_m: Sequence[FloatArray], config: SkeletonConfig | None = None
) -> list[FloatArray]:
    """The density skeleton map of the traces: (K_i, 2) polylines in the traces' metres."""
    config = config or SkeletonConfig()
    return density_lines_m(*trace_density(traces_xy_m, config), config)


def density_lines_m(
    density: npt.NDArray[np.int32], raster: Raster, config: SkeletonConfig
) -> list[FloatArray]:
    """skeleton_lines_m from the traces' density (trace_density, add_density)."""
    # Holes between a road's traces would thin into rings: close them first.
    width = config.close_cells
    kernel = (
        np.ones((3, 3), np.uint8)
        if width == 3
        else cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (width, width))
    )
    mask = np.asarray(
        cv2.morphologyEx((density >= config.min_traces).astype(np.uint8), cv2.MORPH_CLOSE, kernel),
        dtype=np.uint8,
    )
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    min_cells = config.min_component_m / config.cell_m * 3  # a road a few cells wide
    small = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] < min_cells)
    mask[np.isin(labels, small[small > 0])] = 0
    skel = zhang_suen(mask.astype(bool))
    ij, links = pixel_graph(skel)
    xy = raster.to_m(ij)
    chains = [xy[path] for path in _chains(len(ij), links) if len(path) >= 2]
    chains = _prune(chains, config.spur_m)
    lines = []
    for c in chains:
        line = shapely.simplify(shapely.linestrings(c), config.simplify_m)
        lines.append(np.asarray(shapely.get_coordinates(line), dtype=np.float64))
    return _drop_small_components(lines, config.min_component_m)


def _drop_small_components(lines: list[FloatArray], min_m: float) -> list[FloatArray]:
    """Connected groups of lines (sharing end points) shorter than min_m in all: specks."""
    parent = list(range(len(lines)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    owner: dict[tuple[float, float], int] = {}
    for i, line in enumerate(lines):
        for p in (line[0], line[-1]):
            k = (float(p[0]), float(p[1]))
            if k in owner:
                parent[find(i)] = find(owner[k])
            else:
                owner[k] = i
    total: dict[int, float] = {}
    for i, line in enumerate(lines):
        total[find(i)] = total.get(find(i), 0.0) + float(np.sum(np.hypot(*np.diff(line, axis=0).T)))
    return [line for i, line in enumerate(lines) if total[find(i)] >= min_m]


def _end_places(lines: Sequence[FloatArray], join_m: float) -> tuple[FloatArray, IntArray]:
    """Every line's two ends (2 i, 2 i + 1: line i's first and last point) and the place each
    belongs to: ends closer than join_m, single linkage."""
    ends = np.array([p for line in lines for p in (line[0], line[-1])], dtype=np.float64)
    pairs = cKDTree(ends).query_pairs(join_m, output_type="ndarray")
    n = len(ends)
    adjacency = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(adjacency, directed=False)
    return ends, label.astype(np.int64)


def line_ends(lines: Sequence[FloatArray], join_m: float) -> tuple[FloatArray, IntArray]:
    """Where the skeleton's lines meet or stop: (K, 2) places and the number of line ends at
    each. Ends closer than join_m (single linkage) are one place: thinning leaves a junction
    as a few pixels, so its chains end a cell or two apart. A loop's two ends both count."""
    if not lines:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    ends, label = _end_places(lines, join_m)
    k = int(label.max()) + 1
    count = np.bincount(label, minlength=k)
    centre = np.stack([np.bincount(label, ends[:, c], minlength=k) for c in range(2)], axis=1)
    return centre / count[:, None], count.astype(np.int64)


def joined_lines(lines: Sequence[FloatArray], join_m: float) -> list[FloatArray]:
    """The lines chained end to end where exactly two ends meet (a place one line goes on
    through, such as a junction whose spur was pruned), so each is a road from a junction or
    dead end to the next (or a loop)."""
    if not lines:
        return []
    _, label = _end_places(lines, join_m)
    partner = np.full(label.size, -1, dtype=np.int64)
    for place in np.flatnonzero(np.bincount(label) == 2):
        a, b = np.flatnonzero(label == place)
        partner[a], partner[b] = b, a
    done = np.zeros(len(lines), dtype=bool)
    out: list[FloatArray] = []
    # Open chains start at an end that joins nothing; what is left after them are loops.
    starts = [e for e in range(label.size) if partner[e] < 0] + list(range(label.size))
    for start in starts:
        if done[start // 2]:
            continue
        parts, end = [], start
        while not done[end // 2]:
            i, side = divmod(end, 2)
            done[i] = True
            parts.append(lines[i] if side == 0 else lines[i][::-1])
            nxt = partner[2 * i + 1 - side]  # the end this line leaves by, and what it meets
            if nxt < 0:
                break
            end = int(nxt)
        out.append(np.concatenate([parts[0], *(q[1:] for q in parts[1:])]))
    return out
