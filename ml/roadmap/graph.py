"""Map nodes (intersections) and segment identities, paper § Analytical Map Representation.

The paper's map-building input is "the geolocation of the nodes centers and their radius". A
node here is that disc in the local frame (x east, y north, metres). Discs that overlap are
merged into one node first: two SUMO junctions 0.7 m apart are one intersection to a driver,
and a "road" between overlapping discs would have no samples to fit.

Segment identities (paper: "Each directed edge of the graph represents a segment. Nodes include
multiple segments, each defined by a distinct combination of the two connected pair edges"):

- a road segment ``RoadId`` runs from leaving one disc to entering the next;
- a turn segment ``TurnId`` lies inside a disc, from the in-road's end to the out-road's start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Intersection:
    """A node: disc of radius_m around (x_m, y_m) in the local frame."""

    node_id: str
    x_m: float
    y_m: float
    radius_m: float

    def __post_init__(self) -> None:
        if not self.node_id:
            raise ValueError("Intersection.node_id must be non-empty")
        if not (math.isfinite(self.x_m) and math.isfinite(self.y_m)):
            raise ValueError(f"Intersection {self.node_id}: centre must be finite")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"Intersection {self.node_id}: radius_m must be > 0")


@dataclass(frozen=True, order=True)
class RoadId:
    """Directed road from_node -> to_node; ``variant`` tells parallel roads of one pair apart."""

    from_node: str
    to_node: str
    variant: int = 0

    def __str__(self) -> str:
        suffix = f"#{self.variant}" if self.variant else ""
        return f"{self.from_node}>{self.to_node}{suffix}"


@dataclass(frozen=True, order=True)
class TurnId:
    """Turn at a node: arriving on in_road, leaving on out_road (in_road.to_node == node)."""

    in_road: RoadId
    out_road: RoadId

    @property
    def node(self) -> str:
        return self.in_road.to_node

    def __str__(self) -> str:
        return f"{self.in_road}|{self.out_road}"


SegmentId = RoadId | TurnId


def merge_intersections(nodes: list[Intersection]) -> list[Intersection]:
    """Merge overlapping discs (transitively) into one enclosing disc, id = smallest member id.

    Deterministic: the result is sorted by node id whatever the input order.
    """
    ordered = sorted(nodes, key=lambda n: n.node_id)
    if len({n.node_id for n in ordered}) != len(ordered):
        raise ValueError("intersection node ids must be unique")
    parent = list(range(len(ordered)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, a in enumerate(ordered):
        for j in range(i + 1, len(ordered)):
            b = ordered[j]
            if math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < a.radius_m + b.radius_m:
                parent[find(j)] = find(i)
    groups: dict[int, list[Intersection]] = {}
    for i, n in enumerate(ordered):
        groups.setdefault(find(i), []).append(n)
    merged = [_enclose(g) for g in groups.values()]
    return sorted(merged, key=lambda n: n.node_id)


def _enclose(group: list[Intersection]) -> Intersection:
    if len(group) == 1:
        return group[0]
    cx = float(np.mean([n.x_m for n in group]))
    cy = float(np.mean([n.y_m for n in group]))
    # Not the minimal enclosing circle, but it contains every member disc, which is what
    # the segmentation needs (a sample inside any member is inside the node).
    r = max(math.hypot(n.x_m - cx, n.y_m - cy) + n.radius_m for n in group)
    return Intersection(group[0].node_id, cx, cy, r)


# Candidates beyond the k asked for in NodeIndex.nearest_rims: enough that the exactness check
# almost always settles it (radii differ, so the nearest rim need not be the nearest centre).
_EXTRA_CANDIDATES = 8
_RIM_BLOCK = 1 << 14  # points per query block (bounds the all-nodes fallback too)


@dataclass(frozen=True, eq=False)
class NodeIndex:
    """Vectorised point-in-node lookup over merged, non-overlapping discs."""

    nodes: tuple[Intersection, ...]
    _grids: dict[float, _RimGrid] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.nodes:
            raise ValueError("NodeIndex needs at least one node")
        object.__setattr__(self, "_grids", {})  # reach_m -> _RimGrid, built when first asked

    @classmethod
    def build(cls, nodes: list[Intersection]) -> NodeIndex:
        return cls(tuple(merge_intersections(nodes)))

    @cached_property
    def centres_m(self) -> FloatArray:
        return np.array([[n.x_m, n.y_m] for n in self.nodes], dtype=np.float64)

    @cached_property
    def radii_m(self) -> FloatArray:
        return np.array([n.radius_m for n in self.nodes], dtype=np.float64)

    @cached_property
    def _centre_tree(self) -> Any:
        return cKDTree(self.centres_m)

    def ids(self) -> list[str]:
        return [n.node_id for n in self.nodes]

    def by_id(self, node_id: str) -> Intersection:
        for n in self.nodes:
            if n.node_id == node_id:
                return n
        raise KeyError(node_id)

    def nearest_rims(self, xy_m: FloatArray, k: int) -> tuple[IntArray, FloatArray]:
        """(N, 2) points -> the min(k, nodes) nodes whose rims are nearest each point, nearest
        first (N, k), and each distance beyond that rim (N, k): |p - c| - r, < 0 inside.

        Exact, without the (points x nodes) distance table (millions of samples times hundreds
        of nodes on a city's traces): the few nodes nearest by centre are candidates, and any
        other lies at least the farthest candidate's centre distance minus the largest radius
        beyond its rim; the rare point where that does not settle it is compared with all.
        """
        p = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        k = min(k, len(self.nodes))
        idx, gap = np.zeros((p.shape[0], k), dtype=np.int64), np.zeros((p.shape[0], k))
        for lo in range(0, p.shape[0], _RIM_BLOCK):  # blocks bound the candidates' memory
            block = slice(lo, lo + _RIM_BLOCK)
            idx[block], gap[block] = self._rims(p[block], k)
        return idx, gap

    def _rims(self, p: FloatArray, k: int) -> tuple[IntArray, FloatArray]:
        n_nodes = len(self.nodes)
        m = min(n_nodes, k + _EXTRA_CANDIDATES)
        dist, idx = self._centre_tree.query(p, m)
        dist, idx = dist.reshape(-1, m), idx.reshape(-1, m).astype(np.int64)
        gap = dist - self.radii_m[idx]
        order = np.argsort(gap, axis=1, kind="stable")[:, :k]
        idx, gap = np.take_along_axis(idx, order, 1), np.take_along_axis(gap, order, 1)
        if m < n_nodes:
            unsure = np.flatnonzero(gap[:, -1] > dist[:, -1] - float(self.radii_m.max()))
            every = np.linalg.norm(p[unsure, None] - self.centres_m[None], axis=2) - self.radii_m
            best = np.argsort(every, axis=1, kind="stable")[:, :k]
            idx[unsure], gap[unsure] = best, np.take_along_axis(every, best, 1)
        return idx, gap

    def rims_within(self, xy_m: FloatArray, reach_m: float) -> tuple[IntArray, FloatArray]:
        """(N, 2) points -> every node whose rim lies closer than reach_m beyond it (inside
        counts: |p - c| - r < reach_m), nearest rim first, (N, C) indices padded with -1 and
        (N, C) distances beyond the rims padded with inf; C is the most any grid cell holds.

        What bucketing asks of every sample (which disc holds it, which rims it grazes), on a
        grid of candidate discs: a k-nearest tree query per sample was most of a city's
        build (Chicago: 44 of 162 s).
        """
        p = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        grid = self._grid(float(reach_m))
        width = grid.candidates.shape[1]
        idx, gap = np.full((p.shape[0], width), -1), np.full((p.shape[0], width), np.inf)
        for lo in range(0, p.shape[0], _RIM_BLOCK):
            block = slice(lo, lo + _RIM_BLOCK)
            idx[block], gap[block] = self._grid_rims(grid, p[block], float(reach_m))
        return idx, gap

    def _grid(self, reach_m: float) -> _RimGrid:
        grid = self._grids.get(reach_m)
        if grid is None:
            grid = self._grids[reach_m] = _RimGrid.build(self.centres_m, self.radii_m, reach_m)
        return grid

    def _grid_rims(
        self, grid: _RimGrid, p: FloatArray, reach_m: float
    ) -> tuple[IntArray, FloatArray]:
        cand = grid.candidates_at(p)
        safe = np.maximum(cand, 0)
        gap = np.linalg.norm(p[:, None] - self.centres_m[safe], axis=2) - self.radii_m[safe]
        gap[(cand < 0) | (gap >= reach_m)] = np.inf
        order = np.argsort(gap, axis=1, kind="stable")
        gap = np.take_along_axis(gap, order, 1)
        cand = np.where(np.isfinite(gap), np.take_along_axis(cand, order, 1), -1)
        return cand, gap

    def signed_depth_m(self, xy_m: FloatArray) -> tuple[IntArray, FloatArray]:
        """(N, 2) points -> nearest-boundary node index (N,) and distance beyond its rim (N,).

        The second value is |p - c| - r of the node whose rim is closest: < 0 inside.
        """
        idx, gap = self.nearest_rims(xy_m, 1)
        return idx[:, 0], gap[:, 0]

    def membership(self, xy_m: FloatArray) -> IntArray:
        """(N, 2) points -> index of the node containing each, -1 outside every node (of
        overlapping discs, the one whose rim is farthest out: signed_depth_m's)."""
        idx, _ = self.rims_within(xy_m, 0.0)
        return idx[:, 0].astype(np.int64)


@dataclass(frozen=True, eq=False)
class _RimGrid:
    """Square cells, each with the discs (grown by a reach) that touch it; -1 pads rows."""

    origin_m: FloatArray  # (2,) the lower-left corner of cell (0, 0)
    cell_m: float
    n_rows: int  # cells along y: key = col * n_rows + row
    keys: IntArray  # (M,) sorted keys of the cells some disc touches
    candidates: IntArray  # (M, C)

    @classmethod
    def build(cls, centres_m: FloatArray, radii_m: FloatArray, reach_m: float) -> _RimGrid:
        grown = radii_m + reach_m
        # Cells about a typical grown disc across: a few candidates per cell, a few cells
        # per disc (a rare big disc covers many cells and costs only its own build time).
        cell = max(2.0 * float(np.median(grown)), 1.0)
        origin = centres_m.min(axis=0) - grown.max() - cell
        lo = np.floor((centres_m - grown[:, None] - origin) / cell).astype(np.int64)
        hi = np.floor((centres_m + grown[:, None] - origin) / cell).astype(np.int64)
        n_rows = int(hi[:, 1].max()) + 2
        pairs = [
            (c * n_rows + r, i)
            for i in range(len(radii_m))
            for c in range(lo[i, 0], hi[i, 0] + 1)
            for r in range(lo[i, 1], hi[i, 1] + 1)
        ]
        key = np.array([k for k, _ in pairs], dtype=np.int64)
        node = np.array([i for _, i in pairs], dtype=np.int64)
        order = np.lexsort((node, key))
        key, node = key[order], node[order]
        keys, start, count = np.unique(key, return_index=True, return_counts=True)
        candidates = np.full((keys.size, int(count.max())), -1, dtype=np.int64)
        slot = np.arange(key.size) - np.repeat(start, count)
        candidates[np.repeat(np.arange(keys.size), count), slot] = node
        return cls(origin, cell, n_rows, keys, candidates)

    def candidates_at(self, p: FloatArray) -> IntArray:
        """(N, 2) points -> (N, C) candidate discs of each point's cell."""
        cell = np.floor((p - self.origin_m) / self.cell_m)
        ok = np.isfinite(cell).all(axis=1) & (cell >= 0).all(axis=1) & (cell[:, 1] < self.n_rows)
        key = np.where(ok, cell[:, 0] * self.n_rows + cell[:, 1], -1).astype(np.int64)
        pos = np.clip(np.searchsorted(self.keys, key), 0, self.keys.size - 1)
        found = ok & (self.keys[pos] == key)
        return np.where(found[:, None], self.candidates[pos], -1)
