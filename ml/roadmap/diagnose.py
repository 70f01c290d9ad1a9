"""What is wrong with a map, by kind and length (issue 18 item 1), from a GEO scoring.

Every sample of both graphs gets one class (ml.roadmap.score's samples, 5 m apart):

truth samples (what costs recall)
- ``matched``: GEO matched it;
- ``one_for_two``: unmatched though a map line runs alongside within the match distance (and
  ``parallel_deg`` of its direction): that line is taken by another truth line, i.e. the
  truth has two lines (a divided road's carriageways, as OSM draws them) where the map has one;
- ``misplaced``: unmatched, a map line alongside within ``near_m``: the road is drawn, off by
  more than the match distance;
- ``stops_short``: the other unmatched samples, in a piece at most ``short_m`` long that
  touches a truth junction's ``junction_m`` disc: the map's roads stop before the junction
  (or cut across it);
- ``missed``: the other unmatched pieces: roads the map does not draw.

map samples (what costs precision)
- ``matched``;
- ``twice``: unmatched though a truth road runs alongside within the match distance: that
  truth is already taken by another map line, i.e. the road is drawn twice (parallel lines);
- ``misplaced``: unmatched, a truth road alongside within ``near_m``: drawn off to the side;
- ``spurious``: the rest: no truth road runs alongside within ``near_m`` (lines across the
  truth's direction, lines beyond its ends, lines far from it).

Neighbouring samples of one class are one piece; pieces are counted by length. Junctions are
checked apart: truth junctions (degree >= 3) within ``junction_m`` of each other are one (a
divided road's crossing is several OSM junctions); a probe ``probe_m`` out along each branch
leaving it; a branch is covered when the map passes its probe within the match distance, and
the junction is ``broken`` when two covered branches are not joined through the map within
``join_slack`` x their distance through the truth (+ the cluster's span), ``unmapped`` when
no branch is covered, ``branch_missing`` when some are not, and ``ok`` else. Junctions with
fewer than two branches of ``probe_m / 2`` or more are not judged.
Map dead ends with no truth dead end within ``junction_m`` are roads stopping short too.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from ml.roadmap.score import GraphSamples, RoadGraph, ScoreResult, distance_to_graph_m

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

TRUTH_CLASSES = ("matched", "one_for_two", "misplaced", "stops_short", "missed")
MAP_CLASSES = ("matched", "twice", "misplaced", "spurious")
JUNCTION_CLASSES = ("ok", "branch_missing", "broken", "unmapped")


@dataclass(frozen=True)
class DiagnoseConfig:
    near_m: float = 40.0  # farther than this from the other graph: absent, not misplaced
    junction_m: float = 30.0
    short_m: float = 80.0
    probe_m: float = 40.0
    join_slack: float = 1.5
    parallel_deg: float = 30.0
    bins_m: tuple[float, ...] = (25.0, 100.0, 300.0)

    def __post_init__(self) -> None:
        for name in ("near_m", "junction_m", "short_m", "probe_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DiagnoseConfig.{name} must be > 0")
        if self.join_slack < 1.0:
            raise ValueError("DiagnoseConfig.join_slack must be >= 1")
        if list(self.bins_m) != sorted(self.bins_m) or not all(b > 0 for b in self.bins_m):
            raise ValueError("DiagnoseConfig.bins_m must be positive and increasing")


@dataclass(frozen=True)
class Pieces:
    """The pieces of one class: count, total length and count per length bin."""

    side: str  # "truth" | "map"
    kind: str
    length_m: FloatArray  # (P,) per piece
    samples: int
    share: float  # of that side's samples: the recall (truth) or precision (map) it costs

    def by_bin(self, bins_m: tuple[float, ...]) -> list[int]:
        edges = np.concatenate(([0.0], bins_m, [np.inf]))
        counts, _ = np.histogram(self.length_m, bins=edges)
        return [int(c) for c in counts]


@dataclass(frozen=True)
class Diagnosis:
    config: DiagnoseConfig
    pieces: list[Pieces]
    junctions: dict[str, int]
    short_dead_ends: int  # map dead ends where the truth goes on
    truth_class: IntArray = field(repr=False)  # (truth samples,) index into TRUTH_CLASSES
    map_class: IntArray = field(repr=False)  # (map samples,) index into MAP_CLASSES
    junction_xy_m: dict[str, FloatArray] = field(repr=False)

    def get(self, side: str, kind: str) -> Pieces:
        return next(p for p in self.pieces if p.side == side and p.kind == kind)


def _pieces(side: str, kind: str, samples: GraphSamples, mask: BoolArray, step_m: float) -> Pieces:
    """Connected runs of the masked samples along the graph, with their lengths."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return Pieces(side, kind, np.zeros(0), 0, 0.0)
    sub = samples.links[idx][:, idx]
    n, label = connected_components(sub, directed=False)
    # each sample stands for the road around it (its mean link length, <= step_m)
    length: FloatArray = np.bincount(
        label, weights=_spacing_m(samples, step_m)[idx], minlength=n
    ).astype(np.float64)
    return Pieces(side, kind, length, len(idx), len(idx) / max(len(samples.xy_m), 1))


def _spacing_m(samples: GraphSamples, step_m: float) -> FloatArray:
    """Road length each sample stands for: its mean link length (step_m for an isolated one)."""
    links = samples.links
    deg = np.diff(links.indptr)
    total = np.asarray(links.sum(axis=1)).ravel()
    out: FloatArray = np.where(deg > 0, total / np.maximum(deg, 1), step_m)
    return out


def _nearest_edge(points_xy_m: FloatArray, graph: RoadGraph) -> tuple[FloatArray, IntArray]:
    """(P,) distance to the nearest edge of graph and that edge (-1, inf if none)."""
    dist = np.full(len(points_xy_m), np.inf)
    edge = np.full(len(points_xy_m), -1, dtype=np.int64)
    if len(points_xy_m) and len(graph.edges):
        tree = shapely.STRtree(shapely.linestrings(graph.segments_xy_m))
        (idx, e), d = tree.query_nearest(
            shapely.points(points_xy_m), return_distance=True, all_matches=False
        )
        dist[idx], edge[idx] = d, e
    return dist, edge


def _edge_heading_deg(graph: RoadGraph) -> FloatArray:
    """Undirected direction of each edge, degrees in [0, 180)."""
    v = graph.xy_m[graph.edges[:, 1]] - graph.xy_m[graph.edges[:, 0]]
    heading: FloatArray = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 180.0
    return heading


def _at_chain_end(points_xy_m: FloatArray, edge: IntArray, graph: RoadGraph) -> BoolArray:
    """Whether each point's nearest point on graph is a vertex of degree != 2 (an end).

    A line drawn off to the side has the points beside it; a gap (a line stopping short of a
    junction, a road the map does not draw) has them beyond the end of the nearest line.
    """
    out = np.zeros(len(points_xy_m), dtype=bool)
    ok = edge >= 0
    if not ok.any():
        return out
    deg = np.bincount(graph.edges.ravel(), minlength=len(graph.xy_m))
    u, v = graph.edges[edge[ok], 0], graph.edges[edge[ok], 1]
    a, b = graph.xy_m[u], graph.xy_m[v]
    t = np.einsum("ij,ij->i", points_xy_m[ok] - a, b - a) / np.maximum(
        np.einsum("ij,ij->i", b - a, b - a), 1e-12
    )
    out[ok] = ((t <= 0.0) & (deg[u] != 2)) | ((t >= 1.0) & (deg[v] != 2))
    return out


def _alongside(
    own: tuple[FloatArray, IntArray],
    other: tuple[FloatArray, IntArray],
    own_heading: FloatArray,
    other_heading: FloatArray,
    max_deg: float,
) -> BoolArray:
    """Whether each sample's nearest edge in the other graph runs within max_deg of its own."""
    ok = (own[1] >= 0) & (other[1] >= 0)
    off = np.full(len(ok), 180.0)
    a, b = own_heading[own[1][ok]], other_heading[other[1][ok]]
    off[ok] = np.abs((a - b + 90.0) % 180.0 - 90.0)
    alongside: BoolArray = off <= max_deg
    return alongside


def _classes(
    result: ScoreResult, config: DiagnoseConfig, match_m: float, step_m: float
) -> tuple[IntArray, IntArray]:
    """(truth classes, map classes) of every sample (module docstring)."""
    gt, mp = result.truth_samples, result.map_samples
    t_head, m_head = _edge_heading_deg(result.truth), _edge_heading_deg(result.cand)
    t_self, m_self = _nearest_edge(gt.xy_m, result.truth), _nearest_edge(mp.xy_m, result.cand)
    t_other, m_other = _nearest_edge(gt.xy_m, result.cand), _nearest_edge(mp.xy_m, result.truth)
    t_along = _alongside(t_self, t_other, t_head, m_head, config.parallel_deg)
    t_along &= ~_at_chain_end(gt.xy_m, t_other[1], result.cand)
    m_along = _alongside(m_self, m_other, m_head, t_head, config.parallel_deg)

    hit = np.zeros(len(gt.xy_m), dtype=bool)
    hit[result.map_match[result.map_match >= 0]] = True
    t_cls = np.full(len(gt.xy_m), TRUTH_CLASSES.index("missed"), dtype=np.int64)
    t_cls[~hit & t_along & (t_other[0] <= config.near_m)] = TRUTH_CLASSES.index("misplaced")
    t_cls[~hit & t_along & (t_other[0] <= match_m)] = TRUTH_CLASSES.index("one_for_two")
    t_cls[hit] = TRUTH_CLASSES.index("matched")
    junction_xy = gt.xy_m[_truth_junctions(gt)]
    idx = np.flatnonzero(t_cls == TRUTH_CLASSES.index("missed"))
    if len(idx) and len(junction_xy):
        n, label = connected_components(gt.links[idx][:, idx], directed=False)
        length = np.bincount(label, weights=_spacing_m(gt, step_m)[idx], minlength=n)
        d_j, _ = cKDTree(junction_xy).query(gt.xy_m[idx])
        touches = np.bincount(label, weights=(d_j <= config.junction_m), minlength=n) > 0
        short = touches & (length <= config.short_m)
        t_cls[idx[short[label]]] = TRUTH_CLASSES.index("stops_short")

    m_cls = np.full(len(mp.xy_m), MAP_CLASSES.index("spurious"), dtype=np.int64)
    m_along &= ~_at_chain_end(mp.xy_m, m_other[1], result.truth)
    m_cls[m_along & (m_other[0] <= config.near_m)] = MAP_CLASSES.index("misplaced")
    m_cls[m_along & (m_other[0] <= match_m)] = MAP_CLASSES.index("twice")
    m_cls[result.map_match >= 0] = MAP_CLASSES.index("matched")
    return t_cls, m_cls


def _truth_junctions(gt: GraphSamples) -> IntArray:
    """Samples of truth junctions of degree >= 3 (junction samples have no chain)."""
    deg = np.diff(gt.links.indptr)
    return np.flatnonzero((gt.chain < 0) & (deg >= 3)).astype(np.int64)


def _junction_clusters(gt: GraphSamples, junction_m: float) -> list[IntArray]:
    """Truth junctions (degree >= 3) within junction_m of each other, as one: a divided road's
    crossing is 2-8 OSM junctions a few metres apart, and one junction to a driver."""
    js = _truth_junctions(gt)
    if len(js) == 0:
        return []
    pairs = cKDTree(gt.xy_m[js]).query_pairs(junction_m, output_type="ndarray")
    link = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(js), len(js)))
    n, label = connected_components(link, directed=False)
    return [js[label == c] for c in range(n)]


def _branch_probes(gt: GraphSamples, members: IntArray, probe_m: float) -> list[tuple[int, float]]:
    """(sample, distance from the cluster) out along each branch leaving a junction cluster:
    per chain, the sample nearest probe_m from the nearest member."""
    dist = dijkstra(gt.links, directed=False, indices=members, limit=probe_m + 5.0)
    dist = np.atleast_2d(dist).min(axis=0)
    near = np.flatnonzero(np.isfinite(dist) & (gt.chain >= 0))
    probes: dict[int, tuple[int, float]] = {}
    for s in near.tolist():
        c = int(gt.chain[s])
        best = probes.get(c)
        if best is None or abs(dist[s] - probe_m) < abs(best[1] - probe_m):
            probes[c] = (s, float(dist[s]))
    # Chains inside the cluster stay near it; a chain reached through another branch is not
    # one of the cluster's branches.
    return [p for p in probes.values() if p[1] >= 0.5 * probe_m and _leaves(gt, members, p[0])]


def _leaves(gt: GraphSamples, members: IntArray, s: int) -> bool:
    """Whether sample s's chain touches one of the junctions (one of its samples links to it)."""
    rows = [gt.links.indices[gt.links.indptr[j] : gt.links.indptr[j + 1]] for j in members]
    return bool(np.any(gt.chain[np.concatenate(rows)] == gt.chain[s]))


def _junction_classes(
    result: ScoreResult, config: DiagnoseConfig, match_m: float
) -> tuple[dict[str, int], dict[str, FloatArray]]:
    """Class of each truth junction cluster (module docstring), and where they are."""
    gt, mp = result.truth_samples, result.map_samples
    tree = mp.tree if len(mp.xy_m) else None
    counts = dict.fromkeys(JUNCTION_CLASSES, 0)
    where: dict[str, list[FloatArray]] = {k: [] for k in JUNCTION_CLASSES}
    for members in _junction_clusters(gt, config.junction_m):
        probes = _branch_probes(gt, members, config.probe_m)
        if len(probes) < 2:
            continue  # a junction of short stubs only: nothing to join
        covered: list[tuple[int, float]] = []
        if tree is not None:
            for s, d_s in probes:
                d, m = tree.query(gt.xy_m[s])
                if d <= match_m:
                    covered.append((int(m), d_s))
        if not covered:
            kind = "unmapped"
        elif len(covered) == 1:
            kind = "branch_missing"
        else:
            kind = "ok" if len(covered) == len(probes) else "branch_missing"
            starts = np.array([m for m, _ in covered])
            # across a cluster: its own size (<= junction_m per link) on top of the branches
            span_m = config.junction_m * len(members)
            budget = config.join_slack * 2 * (config.probe_m + 5.0) + span_m
            dist = dijkstra(mp.links, directed=False, indices=starts, limit=budget)
            through = np.array([d for _, d in covered])
            allowed = config.join_slack * (through[:, None] + through[None, :]) + span_m
            if np.any(np.atleast_2d(dist)[:, starts] > allowed):
                kind = "broken"
        counts[kind] += 1
        where[kind].append(gt.xy_m[members].mean(axis=0))
    xy = {k: np.array(v).reshape(-1, 2) for k, v in where.items()}
    return counts, xy


def _short_dead_ends(result: ScoreResult, config: DiagnoseConfig, map_class: IntArray) -> int:
    """Map dead ends near the truth (within near_m) with no truth dead end within junction_m,
    leaving out the ends of lines drawn twice (counted there)."""
    cand, truth = result.cand, result.truth
    if len(cand.edges) == 0:
        return 0
    deg = np.bincount(cand.edges.ravel(), minlength=len(cand.xy_m))
    ends = cand.xy_m[deg == 1]
    t_deg = np.bincount(truth.edges.ravel(), minlength=len(truth.xy_m))
    t_ends = truth.xy_m[t_deg == 1]
    near = distance_to_graph_m(ends, truth) <= config.near_m
    mp = result.map_samples
    twice = np.bincount(
        mp.chain[mp.chain >= 0],
        weights=map_class[mp.chain >= 0] == MAP_CLASSES.index("twice"),
        minlength=int(mp.chain.max(initial=-1)) + 1,
    ) / np.maximum(np.bincount(mp.chain[mp.chain >= 0]), 1)
    _, end_sample = mp.tree.query(ends)
    for k, s in enumerate(end_sample.tolist()):
        nbrs = mp.links.indices[mp.links.indptr[s] : mp.links.indptr[s + 1]]
        chains = mp.chain[nbrs]
        chains = chains[chains >= 0]
        if len(chains) and twice[chains].max(initial=0.0) > 0.5:
            near[k] = False
    if len(t_ends):
        d_end, _ = cKDTree(t_ends).query(ends)
        near &= d_end > config.junction_m
    return int(near.sum())


def diagnose(
    result: ScoreResult, step_m: float, match_m: float, config: DiagnoseConfig | None = None
) -> Diagnosis:
    """Classify every sample and junction of a scoring (module docstring).

    step_m, match_m: the ScoreConfig the result was made with (step_m, geo_match_m).
    """
    config = config or DiagnoseConfig()
    gt, mp = result.truth_samples, result.map_samples
    t_cls, m_cls = _classes(result, config, match_m, step_m)
    pieces = [_pieces("truth", k, gt, t_cls == i, step_m) for i, k in enumerate(TRUTH_CLASSES)] + [
        _pieces("map", k, mp, m_cls == i, step_m) for i, k in enumerate(MAP_CLASSES)
    ]
    j_counts, j_xy = _junction_classes(result, config, match_m)
    return Diagnosis(
        config, pieces, j_counts, _short_dead_ends(result, config, m_cls), t_cls, m_cls, j_xy
    )


# --------------------------------------------------------------------------- the table

ROWS = (
    ("roads missed", "truth", "missed"),
    ("roads drawn twice (parallel lines)", "map", "twice"),
    ("one line for two truth lines (divided road)", "truth", "one_for_two"),
    ("roads stopping short of a junction", "truth", "stops_short"),
    ("spurious roads", "map", "spurious"),
    ("misplaced geometry (truth side)", "truth", "misplaced"),
    ("misplaced geometry (map side)", "map", "misplaced"),
)


def failure_table(diag: Diagnosis) -> str:
    """The diagnosis as a Markdown table: pieces, km and pieces per length bin per failure."""
    bins = diag.config.bins_m
    labels = [f"<{bins[0]:g} m"]
    labels += [f"{a:g}-{b:g} m" for a, b in itertools.pairwise(bins)]
    labels += [f">={bins[-1]:g} m"]
    head = ["failure", "side", "pieces", "km", *labels, "share of side's samples"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for title, side, kind in ROWS:
        p = diag.get(side, kind)
        cost = "recall" if side == "truth" else "precision"
        row = [title, side, str(len(p.length_m)), f"{p.length_m.sum() / 1000:.2f}"]
        row += [str(c) for c in p.by_bin(bins)]
        row += [f"{p.share:.3f} ({cost})"]
        lines.append("| " + " | ".join(row) + " |")
    j = diag.junctions
    total = sum(j.values())
    lines.append("")
    lines.append(
        f"truth junctions (degree >= 3, within {diag.config.junction_m:g} m as one): {total}; "
        f"ok {j['ok']}, broken (covered branches not joined) {j['broken']}, "
        f"a branch missing {j['branch_missing']}, unmapped {j['unmapped']}; "
        f"map dead ends where the truth goes on: {diag.short_dead_ends}"
    )
    return "\n".join(lines)
