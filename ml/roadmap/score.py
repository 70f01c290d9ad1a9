"""GEO and TOPO scores of a road map against a ground-truth road graph (issue 18 item 3).

The metrics are Biagioni & Eriksson's (TRR 2012, "Inferring road maps from GPS traces"), in the
form the mapconstruction benchmark and ../shared/tools/mapeval use (its README and docstring
are the published description this module follows; its code is not used):

- Graphs are undirected, in one metric CRS. Vertices closer than ``snap_m`` are one vertex, so
  a two-way road drawn as two reverse lines on one polyline counts once; two lines a few
  metres apart count twice.
- Samples: each chain (a maximal path through degree-2 vertices: a road between junctions or
  dead ends) of length L is cut into ceil(L / step_m) equal pieces and the interior cut points
  are samples; every junction and dead end is one sample. Samples are thus <= step_m apart.
- GEO: map samples are marbles, truth samples are holes; a maximum one-to-one matching of
  pairs closer than ``geo_match_m``; precision = matched / marbles, recall = matched / holes.
  The lenient nearest-neighbour variant (any partner within the distance) is kept beside it.
- TOPO: ``topo_seeds`` truth samples drawn at random (uniform by length); for each, holes are
  the truth samples within ``topo_radius_m`` of it along the truth graph, the map seed is the
  map sample nearest to it (none beyond ``topo_match_m``: every hole missed), marbles are the
  map samples within ``topo_radius_m`` of that along the map graph, and marbles and holes are
  matched one-to-one within ``topo_match_m``. Precision and recall pool the counts of all seeds.
- Ground truth cut to the driven roads (``driven_truth``): each trace point, with the traces
  densified every step_m, goes to its nearest truth edge within ``cover_dist_m`` if the edge
  runs within ``cover_angle_deg`` of the direction of travel; an edge is kept when those
  points' projections cover ``cover_frac`` of its step_m bins.

Distances along a graph are shortest paths on the graph of its samples (consecutive samples of
a chain linked by their arc length), which equals the distance along the polylines.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import shapely
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra, maximum_flow
from scipy.spatial import cKDTree

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

# Seeds whose graph distances are computed at once: a (batch, samples) float matrix each.
DIJKSTRA_BATCH = 64


class ScoreInputError(ValueError):
    """An input the scorer cannot use: which field, what is wrong and how to fix it."""

    def __init__(self, field: str, problem: str, fix: str) -> None:
        super().__init__(f"{field}: {problem}. {fix}")
        self.field = field
        self.problem = problem
        self.fix = fix


@dataclass(frozen=True)
class ScoreConfig:
    """The scorer's parameters; the defaults are the benchmark's (mapeval README)."""

    step_m: float = 5.0
    geo_match_m: float = 15.0
    topo_match_m: float = 15.0
    topo_radius_m: float = 300.0
    topo_seeds: int = 1000
    seed: int = 0
    snap_m: float = 0.5
    cover_dist_m: float = 20.0
    cover_angle_deg: float = 45.0  # 0: no direction test
    cover_frac: float = 0.5
    cover_max_gap_m: float = 500.0  # fixes farther apart are not joined into a trace

    def __post_init__(self) -> None:
        for name in (
            "step_m",
            "geo_match_m",
            "topo_match_m",
            "topo_radius_m",
            "cover_dist_m",
            "cover_max_gap_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ScoreConfig.{name} must be a positive number, got {value!r}")
        if self.topo_seeds < 1:
            raise ValueError(f"ScoreConfig.topo_seeds must be >= 1, got {self.topo_seeds}")
        if not 0.0 <= self.snap_m < self.step_m:
            raise ValueError(
                f"ScoreConfig.snap_m must be in [0, step_m={self.step_m}), got {self.snap_m}"
            )
        if not 0.0 <= self.cover_angle_deg <= 90.0:
            raise ValueError(
                f"ScoreConfig.cover_angle_deg must be in [0, 90], got {self.cover_angle_deg}"
            )
        if not 0.0 < self.cover_frac <= 1.0:
            raise ValueError(f"ScoreConfig.cover_frac must be in (0, 1], got {self.cover_frac}")


# --------------------------------------------------------------------------- graphs


@dataclass(frozen=True)
class RoadGraph:
    """Undirected graph of straight edges in a metric frame.

    xy_m: (N, 2) vertices; edges: (E, 2) vertex indices, u < v, each pair once, every vertex
    used by an edge.
    """

    xy_m: FloatArray
    edges: IntArray

    @classmethod
    def from_edges(cls, xy_m: FloatArray, edges: IntArray, snap_m: float) -> RoadGraph:
        """Vertices within snap_m merged (transitively), self-loops and repeated edges dropped."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        if not np.isfinite(xy).all():
            raise ScoreInputError(
                "vertices", "a coordinate is not a finite number", "Write finite coordinates."
            )
        n = len(xy)
        if n and snap_m > 0:
            pairs = cKDTree(xy).query_pairs(snap_m, output_type="ndarray")
            link = coo_matrix(
                (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)
            ).tocsr()
            n_comp, comp = connected_components(link, directed=False)
            # Number merged vertices in the order of their first member: the graph keeps the
            # input's vertex order, and with it the order of chains and samples.
            first = np.full(n_comp, n, dtype=np.int64)
            np.minimum.at(first, comp, np.arange(n))
            rank = np.empty(n_comp, dtype=np.int64)
            rank[np.argsort(first)] = np.arange(n_comp)
            label = rank[comp]
        else:
            label = np.arange(n, dtype=np.int64)
        # A merged vertex sits at its members' mean: they are within snap_m of each other.
        count = np.bincount(label, minlength=int(label.max(initial=-1)) + 1)
        merged = (
            np.stack(
                [np.bincount(label, weights=xy[:, c], minlength=len(count)) for c in range(2)],
                axis=1,
            )
            / np.maximum(count, 1)[:, None]
        )
        e = label[e] if len(e) else e
        e = np.sort(e[e[:, 0] != e[:, 1]], axis=1)
        e = np.unique(e, axis=0) if len(e) else e.reshape(0, 2)
        used = np.unique(e)
        remap = np.full(len(merged), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        return cls(merged[used], remap[e].reshape(-1, 2))

    @classmethod
    def from_lines(cls, lines: Sequence[FloatArray], snap_m: float) -> RoadGraph:
        """Polylines (K_i, 2) as a graph: vertices shared within snap_m join lines."""
        pts, edges = [], []
        base = 0
        for line in lines:
            xy = np.asarray(line, dtype=np.float64).reshape(-1, 2)
            if len(xy) < 2:
                continue
            pts.append(xy)
            k = np.arange(base, base + len(xy) - 1)
            edges.append(np.stack((k, k + 1), axis=1))
            base += len(xy)
        if not pts:
            return cls(np.zeros((0, 2)), np.zeros((0, 2), dtype=np.int64))
        return cls.from_edges(np.concatenate(pts), np.concatenate(edges), snap_m)

    @property
    def segments_xy_m(self) -> FloatArray:
        """(E, 2, 2) the edges as point pairs."""
        seg: FloatArray = np.stack((self.xy_m[self.edges[:, 0]], self.xy_m[self.edges[:, 1]]), 1)
        return seg

    @property
    def edge_length_m(self) -> FloatArray:
        d = self.xy_m[self.edges[:, 1]] - self.xy_m[self.edges[:, 0]]
        length: FloatArray = np.hypot(d[:, 0], d[:, 1])
        return length

    @property
    def length_m(self) -> float:
        return float(self.edge_length_m.sum())

    def subgraph(self, keep: BoolArray) -> RoadGraph:
        """The graph of the kept edges only (unused vertices dropped)."""
        return RoadGraph.from_edges(self.xy_m, self.edges[keep], 0.0)


def _chains(graph: RoadGraph) -> tuple[list[list[int]], BoolArray]:
    """Vertex paths between junctions / dead ends (degree != 2), and the junction flags.

    A loop of degree-2 vertices only has no junction: one of its vertices becomes one.
    """
    nbrs: list[list[tuple[int, int]]] = [[] for _ in range(len(graph.xy_m))]
    for k, (u, v) in enumerate(graph.edges.tolist()):
        nbrs[u].append((v, k))
        nbrs[v].append((u, k))
    junction = np.array([len(x) != 2 for x in nbrs], dtype=bool)
    used = np.zeros(len(graph.edges), dtype=bool)

    def follow(start: int, vertex: int, edge: int) -> list[int]:
        path = [start, vertex]
        used[edge] = True
        while not junction[vertex]:
            (a, ea), (b, eb) = nbrs[vertex]
            vertex, edge = (b, eb) if ea == edge else (a, ea)
            if used[edge]:
                break
            used[edge] = True
            path.append(vertex)
        return path

    chains = [
        follow(int(j), v, k) for j in np.flatnonzero(junction) for v, k in nbrs[j] if not used[k]
    ]
    for k in range(len(graph.edges)):
        if not used[k]:
            u, v = (int(x) for x in graph.edges[k])
            junction[u] = True
            chains.append(follow(u, v, k))
    return chains, junction


@dataclass(frozen=True)
class GraphSamples:
    """A graph's samples and the graph of them.

    xy_m: (S, 2) samples; the last n_junctions are the junctions / dead ends.
    chain: (S,) the chain of each sample, -1 for a junction.
    links: (S, S) sparse, symmetric: arc length between neighbouring samples along a chain.
    """

    xy_m: FloatArray
    n_junctions: int
    chain: IntArray
    links: csr_matrix
    length_m: float

    @functools.cached_property
    def tree(self) -> cKDTree:
        return cKDTree(self.xy_m)

    def within_m(self, starts: IntArray, radius_m: float) -> list[IntArray]:
        """Per start sample, the samples within radius_m of it along the graph."""
        out: list[IntArray] = []
        for i in range(0, len(starts), DIJKSTRA_BATCH):
            dist = dijkstra(
                self.links, directed=False, indices=starts[i : i + DIJKSTRA_BATCH], limit=radius_m
            )
            out.extend(np.flatnonzero(row <= radius_m) for row in np.atleast_2d(dist))
        return out


def sample_graph(graph: RoadGraph, step_m: float) -> GraphSamples:
    """Samples every <= step_m along each chain, one per junction (module docstring).

    Order: each chain's interior samples, chain by chain, then the junctions. The TOPO seeds
    are a random draw of sample indices, and this is the order the benchmark's scorer lists
    them in: with the same RNG seed both draw the same seeds (the spread of TOPO F1 between
    seeds is 0.02 on a map with gaps, twice the agreement asked of the two).
    """
    chains, junction = _chains(graph)
    lines = [graph.xy_m[path] for path in chains]
    cums = [np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(x, axis=0).T)))) for x in lines]
    # 1e-9: a chain of exactly k steps gets k pieces, not k + 1 from rounding.
    pieces = [max(1, math.ceil(float(c[-1]) / step_m - 1e-9)) for c in cums]
    n_interior = sum(n - 1 for n in pieces)
    junctions = np.flatnonzero(junction)
    sample_of = np.full(len(graph.xy_m), -1, dtype=np.int64)
    sample_of[junctions] = n_interior + np.arange(len(junctions))
    pts: list[FloatArray] = []
    chain_of: list[IntArray] = []
    a_ids: list[IntArray] = []
    b_ids: list[IntArray] = []
    weights: list[FloatArray] = []
    count = 0
    for c, (path, line, cum, n) in enumerate(zip(chains, lines, cums, pieces, strict=True)):
        length = float(cum[-1])
        s = length * np.arange(1, n) / n
        pts.append(np.stack([np.interp(s, cum, line[:, k]) for k in range(2)], axis=1))
        chain_of.append(np.full(n - 1, c, dtype=np.int64))
        ids = np.concatenate(
            ([sample_of[path[0]]], np.arange(count, count + n - 1), [sample_of[path[-1]]])
        )
        count += n - 1
        a_ids.append(ids[:-1])
        b_ids.append(ids[1:])
        weights.append(np.full(n, length / n))
    pts.append(graph.xy_m[junctions])
    chain_of.append(np.full(len(junctions), -1, dtype=np.int64))
    xy = np.concatenate(pts)
    links = _link_matrix(a_ids, b_ids, weights, len(xy))
    total_m = float(sum(float(c[-1]) for c in cums))
    return GraphSamples(xy, len(junctions), np.concatenate(chain_of), links, total_m)


def _link_matrix(
    a_ids: list[IntArray], b_ids: list[IntArray], weights: list[FloatArray], n: int
) -> csr_matrix:
    """Symmetric sparse lengths; of two links between one pair (two short chains), the shorter.

    (A sparse matrix would add repeated entries up, not take their minimum.)
    """
    if not a_ids:
        return csr_matrix((n, n))
    a, b, w = np.concatenate(a_ids), np.concatenate(b_ids), np.concatenate(weights)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((w, hi, lo))
    lo, hi, w = lo[order], hi[order], w[order]
    first = np.ones(len(lo), dtype=bool)
    first[1:] = (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])
    lo, hi, w = lo[first], hi[first], w[first]
    rows, cols = np.concatenate((lo, hi)), np.concatenate((hi, lo))
    return coo_matrix((np.concatenate((w, w)), (rows, cols)), shape=(n, n)).tocsr()


# --------------------------------------------------------------------------- matching


def match_one_to_one(a_xy_m: FloatArray, b_xy_m: FloatArray, max_dist_m: float) -> IntArray:
    """A maximum matching of points a to points b closer than max_dist_m.

    Returns (len(a),) the b index matched to each a, -1 where none. Every pair within the
    distance is an edge of the bipartite graph, so the matching is exact: a unit-capacity
    maximum flow, source -> a -> b -> sink (Dinic). Not scipy's maximum_bipartite_matching:
    its Hopcroft-Karp search takes exponential time on ladders (scipy issue 26147), which is
    what two maps of the same roads make (a map scored against a rebuild of itself ran for
    minutes instead of a second).
    """
    none = np.full(len(a_xy_m), -1, dtype=np.int64)
    if len(a_xy_m) == 0 or len(b_xy_m) == 0:
        return none
    pairs = cKDTree(a_xy_m).sparse_distance_matrix(
        cKDTree(b_xy_m), max_dist_m, output_type="ndarray"
    )
    if len(pairs) == 0:
        return none
    n_a, n_b = len(a_xy_m), len(b_xy_m)
    source, sink = 0, n_a + n_b + 1
    a_node, b_node = np.arange(1, n_a + 1), np.arange(n_a + 1, n_a + n_b + 1)
    rows = np.concatenate((np.zeros(n_a, np.int64), 1 + pairs["i"], b_node))
    cols = np.concatenate((a_node, n_a + 1 + pairs["j"], np.full(n_b, sink)))
    graph = csr_matrix(
        (np.ones(rows.size, dtype=np.int32), (rows, cols)), shape=(sink + 1, sink + 1)
    )
    flow = maximum_flow(graph, source, sink, method="dinic").flow.tocoo()
    used = (flow.data > 0) & (flow.row >= 1) & (flow.row <= n_a) & (flow.col > n_a)
    none[flow.row[used] - 1] = flow.col[used] - n_a - 1
    return none


@dataclass(frozen=True)
class PRF:
    """Precision, recall and their harmonic mean F1 (0 where undefined)."""

    precision: float
    recall: float
    f1: float

    @classmethod
    def of(cls, hit_p: float, n_p: float, hit_r: float, n_r: float) -> PRF:
        p = hit_p / n_p if n_p else 0.0
        r = hit_r / n_r if n_r else 0.0
        return cls.from_pr(p, r)

    @classmethod
    def from_pr(cls, p: float, r: float) -> PRF:
        return cls(p, r, 2 * p * r / (p + r) if p + r else 0.0)

    def to_dict(self) -> dict[str, float]:
        return {
            "precision": round(self.precision, 4),
            "recall": round(self.recall, 4),
            "f1": round(self.f1, 4),
        }


@dataclass(frozen=True)
class TopoResult:
    pooled: PRF
    macro: PRF  # mean of per-seed precision (seeds with marbles) and recall (all seeds)
    seeds: int
    seeds_without_start: int
    marbles: int
    holes: int
    matched: int


def topo_score(truth: GraphSamples, cand: GraphSamples, config: ScoreConfig) -> TopoResult:
    """TOPO precision / recall over random truth seeds (module docstring)."""
    n = len(truth.xy_m)
    n_seeds = min(config.topo_seeds, n)
    seeds = np.random.default_rng(config.seed).choice(n, size=n_seeds, replace=False)
    holes = truth.within_m(seeds, config.topo_radius_m)
    starts = np.full(n_seeds, -1, dtype=np.int64)
    if len(cand.xy_m):
        d, nearest = cand.tree.query(truth.xy_m[seeds])
        starts = np.where(d <= config.topo_match_m, nearest, -1).astype(np.int64)
    has_start = starts >= 0
    marbles: list[IntArray] = [np.zeros(0, dtype=np.int64)] * n_seeds
    for k, found in zip(
        np.flatnonzero(has_start),
        cand.within_m(starts[has_start], config.topo_radius_m),
        strict=True,
    ):
        marbles[int(k)] = found
    tot_m = tot_marbles = tot_holes = 0
    per_p: list[float] = []
    per_r: list[float] = []
    for h, m in zip(holes, marbles, strict=True):
        hit = int((match_one_to_one(cand.xy_m[m], truth.xy_m[h], config.topo_match_m) >= 0).sum())
        tot_m += hit
        tot_marbles += len(m)
        tot_holes += len(h)
        per_r.append(hit / len(h) if len(h) else 0.0)
        if len(m):
            per_p.append(hit / len(m))
    macro = PRF.from_pr(
        float(np.mean(per_p)) if per_p else 0.0, float(np.mean(per_r)) if per_r else 0.0
    )
    return TopoResult(
        pooled=PRF.of(tot_m, tot_marbles, tot_m, tot_holes),
        macro=macro,
        seeds=n_seeds,
        seeds_without_start=int((~has_start).sum()),
        marbles=tot_marbles,
        holes=tot_holes,
        matched=tot_m,
    )


# --------------------------------------------------------------------------- distances


def distance_to_graph_m(points_xy_m: FloatArray, graph: RoadGraph) -> FloatArray:
    """(P,) exact distance from each point to the nearest edge of graph (inf if it has none)."""
    out = np.full(len(points_xy_m), np.inf)
    if len(points_xy_m) == 0 or len(graph.edges) == 0:
        return out
    tree = shapely.STRtree(shapely.linestrings(graph.segments_xy_m))
    (idx, _), dist = tree.query_nearest(
        shapely.points(points_xy_m), return_distance=True, all_matches=False
    )
    out[idx] = dist
    return out


@dataclass(frozen=True)
class DistStats:
    mean_m: float | None
    median_m: float | None
    p95_m: float | None

    @classmethod
    def of(cls, d_m: FloatArray) -> DistStats:
        d = d_m[np.isfinite(d_m)]
        if len(d) == 0:
            return cls(None, None, None)
        return cls(float(d.mean()), float(np.median(d)), float(np.percentile(d, 95)))

    def to_dict(self) -> dict[str, float | None]:
        def r(v: float | None) -> float | None:
            return None if v is None else round(v, 2)

        return {"mean_m": r(self.mean_m), "median_m": r(self.median_m), "p95_m": r(self.p95_m)}


# --------------------------------------------------------------------------- ground truth cut


def densify_traces(
    traces_xy_m: Sequence[FloatArray], step_m: float, max_gap_m: float
) -> tuple[FloatArray, FloatArray]:
    """Trace points every <= step_m and their direction of travel (degrees mod 180).

    Consecutive fixes farther apart than max_gap_m are not joined; the direction is NaN where
    the step is shorter than 1 m (GPS noise sets it) or not joined.
    """
    pts: list[FloatArray] = []
    ang: list[FloatArray] = []
    for trace in traces_xy_m:
        xy = np.asarray(trace, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 0:
            continue
        d = np.diff(xy, axis=0)
        length = np.hypot(d[:, 0], d[:, 1])
        heading = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 180.0
        heading[(length < 1.0) | (length > max_gap_m)] = np.nan
        pts.append(xy)
        ang.append(np.append(heading, heading[-1] if len(heading) else np.nan))
        for i in np.flatnonzero((length > step_m) & (length <= max_gap_m)):
            k = math.ceil(length[i] / step_m)
            frac = np.arange(1, k)[:, None] / k
            pts.append(xy[i] + frac * d[i])
            ang.append(np.full(k - 1, heading[i]))
    if not pts:
        return np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(pts), np.concatenate(ang)


def driven_truth(
    truth: RoadGraph, traces_xy_m: Sequence[FloatArray], config: ScoreConfig
) -> RoadGraph:
    """The truth edges the traces drive (module docstring): a light map matching that keeps
    out the service roads, ramps and cross streets a trace only passes."""
    pts, heading = densify_traces(traces_xy_m, config.step_m, config.cover_max_gap_m)
    if len(truth.edges) == 0 or len(pts) == 0:
        return truth.subgraph(np.zeros(len(truth.edges), dtype=bool))
    a, b = truth.xy_m[truth.edges[:, 0]], truth.xy_m[truth.edges[:, 1]]
    v = b - a
    length = truth.edge_length_m
    edge_heading = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 180.0
    n_bins = np.maximum(1, np.ceil(length / config.step_m)).astype(np.int64)
    tree = shapely.STRtree(shapely.linestrings(truth.segments_xy_m))
    p_idx, e_idx = tree.query_nearest(
        shapely.points(pts), max_distance=config.cover_dist_m, all_matches=False
    )
    if config.cover_angle_deg > 0:
        off = np.abs((heading[p_idx] - edge_heading[e_idx] + 90.0) % 180.0 - 90.0)
        ok = np.isfinite(off) & (off <= config.cover_angle_deg)
        p_idx, e_idx = p_idx[ok], e_idx[ok]
    t = np.einsum("ij,ij->i", pts[p_idx] - a[e_idx], v[e_idx]) / np.maximum(
        length[e_idx] ** 2, 1e-12
    )
    bins = np.minimum((np.clip(t, 0.0, 1.0) * n_bins[e_idx]).astype(np.int64), n_bins[e_idx] - 1)
    hit = np.unique(np.stack((e_idx, bins), axis=1), axis=0)
    covered = np.bincount(hit[:, 0], minlength=len(length)) / n_bins
    return truth.subgraph(covered >= config.cover_frac)


# --------------------------------------------------------------------------- the score


@dataclass(frozen=True)
class MapScore:
    """Every figure of one scoring; to_dict is the JSON the CLI writes."""

    geo: PRF  # one-to-one (the primary figure)
    geo_nearest: PRF
    topo: TopoResult
    map_to_truth: DistStats
    truth_to_map: DistStats
    truth_km: float
    map_km: float
    truth_samples: int
    map_samples: int
    geo_matched: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "geo": {**self.geo.to_dict(), "nearest": self.geo_nearest.to_dict()},
            "topo": {
                **self.topo.pooled.to_dict(),
                "macro": self.topo.macro.to_dict(),
                "seeds": self.topo.seeds,
                "seeds_without_start": self.topo.seeds_without_start,
            },
            "dist": {
                "map_to_truth": self.map_to_truth.to_dict(),
                "truth_to_map": self.truth_to_map.to_dict(),
            },
            "truth": {"km": round(self.truth_km, 3), "samples": self.truth_samples},
            "map": {"km": round(self.map_km, 3), "samples": self.map_samples},
            "geo_matched": self.geo_matched,
        }


@dataclass(frozen=True)
class ScoreResult:
    """The score and what it was computed on, for plots and diagnosis.

    map_match: (map samples,) the truth sample each map sample is matched to in GEO, -1 if none.
    """

    score: MapScore
    truth: RoadGraph  # cut to the traces when traces were given
    cand: RoadGraph
    truth_samples: GraphSamples
    map_samples: GraphSamples
    map_match: IntArray


def score_map(
    truth: RoadGraph,
    cand: RoadGraph,
    config: ScoreConfig,
    traces_xy_m: Sequence[FloatArray] | None = None,
) -> ScoreResult:
    """GEO, TOPO and distances of cand against truth (cut to the traces when given)."""
    if traces_xy_m is not None:
        truth = driven_truth(truth, traces_xy_m, config)
    if len(truth.edges) == 0:
        raise ScoreInputError(
            "truth",
            "the ground truth has no road" + (" the traces drive" if traces_xy_m else ""),
            "Pass a truth graph with roads (and traces in the same CRS as the truth).",
        )
    gt = sample_graph(truth, config.step_m)
    mp = sample_graph(cand, config.step_m)
    match = match_one_to_one(mp.xy_m, gt.xy_m, config.geo_match_m)
    hit = int((match >= 0).sum())
    near_p = (
        np.isfinite(gt.tree.query(mp.xy_m, distance_upper_bound=config.geo_match_m)[0]).sum()
        if len(mp.xy_m)
        else 0
    )
    near_r = (
        np.isfinite(mp.tree.query(gt.xy_m, distance_upper_bound=config.geo_match_m)[0]).sum()
        if len(mp.xy_m)
        else 0
    )
    score = MapScore(
        geo=PRF.of(hit, len(mp.xy_m), hit, len(gt.xy_m)),
        geo_nearest=PRF.of(float(near_p), len(mp.xy_m), float(near_r), len(gt.xy_m)),
        topo=topo_score(gt, mp, config),
        map_to_truth=DistStats.of(distance_to_graph_m(mp.xy_m, truth)),
        truth_to_map=DistStats.of(distance_to_graph_m(gt.xy_m, cand)),
        truth_km=gt.length_m / 1000.0,
        map_km=mp.length_m / 1000.0,
        truth_samples=len(gt.xy_m),
        map_samples=len(mp.xy_m),
        geo_matched=hit,
    )
    return ScoreResult(score, truth, cand, gt, mp, match)
