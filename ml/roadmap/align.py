"""Pass alignment, pinned joins and the whole map build (paper § Analytical Map
Representation, with two steps beyond it).

``align_passes`` (issue 6): averaging K passes leaves sigma / sqrt(K) of their slow GPS error
in a fit; each pass's error is estimated along its whole track, where other passes share its
segments, and taken off before the fit (see the section comment below).

``pin_joins``: the paper's refit makes neighbours agree only approximately (each fit sees the
same data near the join, but fits it with its own polynomial), which leaves gaps of decimetres.
Issue 6 asks for <= 0.05 m and <= 1 deg, so each join ("port": a road end with all the turns
that leave it, or a road start with all the turns that enter it) gets one point and one
direction, the mean of the refitted ends meeting there, and every segment is refitted once
more with those as equality constraints. Gaps are then zero by construction.

``build_map`` runs the paper's steps (ml.roadmap.fit) with both; ``join_stats`` measures the
joins.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from ml.poly import Poly
from ml.roadmap.evidence import branch_points, drop_strays
from ml.roadmap.fit import (
    Buckets,
    MapBuildConfig,
    VariantSeeds,
    bucket_tracks,
    drop_duplicates,
    drop_rare,
    fit_initial,
    fit_scale,
    neighbour_data,
    refit_with_neighbours,
)
from ml.roadmap.graph import Intersection, NodeIndex, RoadId, SegmentId, TurnId
from ml.roadmap.map import RoadMap, Segment, successors

FloatArray = npt.NDArray[np.float64]


# --------------------------------------------------------------------------- pass alignment
#
# Averaging K passes leaves sigma / sqrt(K) of their slow GPS error in the fit, and the short
# roads of a town see few passes. A pass's error is nearly the same on the segments it drives
# within half a minute, and each of those segments is shared with other passes, so the error
# is observable: one sparse least-squares problem over every track's error (2-D, linear
# between knots in time, a Gauss-Markov prior) and every segment's own lateral correction,
# observed through each sample's lateral residual from the current fit. A pass seen alone has
# nothing to be compared with: the prior leaves it as it was, and the fit stays the average.


@dataclass(frozen=True, eq=False)
class _Knots:
    """Knot grid of every track's error: track i owns knots start[i] ... start[i + 1] - 1,
    its knot k at sample index k * samples_per_knot."""

    start: npt.NDArray[np.int64]
    samples_per_knot: float

    @property
    def n(self) -> int:
        return int(self.start[-1])

    def locate(self, track: int, index: FloatArray) -> tuple[npt.NDArray[np.int64], FloatArray]:
        """Global knot before each sample index of a track, and the weight of the next one."""
        u = index / self.samples_per_knot
        last = int(self.start[track + 1] - self.start[track]) - 1
        k0 = np.clip(np.floor(u).astype(np.int64), 0, max(last - 1, 0))
        w = np.clip(u - k0, 0.0, 1.0) if last > 0 else np.zeros_like(u)
        return self.start[track] + k0, w


def _knot_grid(tracks_xy_m: Sequence[FloatArray], config: MapBuildConfig) -> _Knots:
    per_knot = config.align_knot_s / config.track_dt_s
    counts = [math.ceil(max(len(t) - 1, 0) / per_knot) + 1 for t in tracks_xy_m]
    return _Knots(np.concatenate(([0], np.cumsum(counts))).astype(np.int64), per_knot)


# Reweighting rounds of the alignment's robust solve, and its Huber threshold (in stds).
_ROBUST_ROUNDS = 3
_HUBER_K = 1.5


class _Rows:
    """Triplets and right-hand sides of a sparse least-squares system, row by row blocks."""

    def __init__(self) -> None:
        self.rows: list[npt.NDArray[np.int64]] = []
        self.cols: list[npt.NDArray[np.int64]] = []
        self.vals: list[FloatArray] = []
        self.rhs: list[FloatArray] = []
        self.n_rows = 0

    def add(
        self, cols: Sequence[npt.ArrayLike], vals: Sequence[npt.ArrayLike], rhs: FloatArray
    ) -> None:
        """Rows n_rows ... n_rows + len(rhs) - 1: sum_j vals[j] x[cols[j]] = rhs."""
        m = rhs.size
        r = np.arange(self.n_rows, self.n_rows + m)
        for c, v in zip(cols, vals, strict=True):
            self.rows.append(r)
            self.cols.append(np.broadcast_to(np.asarray(c, dtype=np.int64), (m,)))
            self.vals.append(np.broadcast_to(np.asarray(v, dtype=np.float64), (m,)))
        self.rhs.append(rhs)
        self.n_rows += m

    def matrix(self, n_unknowns: int) -> tuple[Any, FloatArray]:
        """(A as a scipy CSR matrix, b)."""
        from scipy.sparse import csr_matrix

        a = csr_matrix(
            (np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
            shape=(self.n_rows, n_unknowns),
        )
        return a, np.concatenate(self.rhs)


def _solve_spd(normal: Any, rhs: FloatArray) -> FloatArray:
    """x of normal @ x = rhs, normal symmetric positive definite (every unknown has a prior
    row). SuperLU told so (symmetric ordering, no pivoting off the diagonal): partial pivoting
    would undo the fill-reducing order; at 350 km of traces (48k unknowns) 0.4 s instead of
    5 s per solve, the same solution to 1e-10 m."""
    from scipy.sparse.linalg import splu

    factor = splu(
        normal, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )
    return np.asarray(factor.solve(rhs), dtype=np.float64)


def _robust_solve(prior: _Rows, obs: _Rows, n_unknowns: int, rounds: int) -> FloatArray:
    """min |A_p x - b_p|^2 + sum rho(A_o x - b_o), rho Huber (rows in units of their std), by
    reweighted least squares: a pass that took another path through a node than the others
    is not a GPS error, and its large residuals must not drag its error estimate along."""
    from scipy.sparse import diags

    a_p, b_p = prior.matrix(n_unknowns)
    a_o, b_o = obs.matrix(n_unknowns)
    normal_p, rhs_p = a_p.T @ a_p, a_p.T @ b_p
    w = np.ones(b_o.size)
    x = np.zeros(n_unknowns)
    for _ in range(rounds + 1):
        a_w = a_o.T @ diags(w)
        x = _solve_spd((normal_p + a_w @ a_o).tocsc(), rhs_p + a_w @ b_o)
        res = np.abs(a_o @ x - b_o)
        w = np.minimum(1.0, _HUBER_K / np.maximum(res, 1e-12))
    return x


def _prior_rows(rows: _Rows, knots: _Knots, err: FloatArray, config: MapBuildConfig) -> None:
    """Gauss-Markov prior on every track's error (err (n, 2) the estimate so far, the unknowns
    are its increments): e_0 ~ N(0, sigma^2), e_k - phi e_(k-1) ~ N(0, sigma^2 (1 - phi^2))."""
    phi = math.exp(-config.align_knot_s / config.pass_tau_s)
    sigma = config.pass_sigma_m
    step_sigma = sigma * math.sqrt(1.0 - phi * phi)
    first = knots.start[:-1]
    is_first = np.zeros(knots.n, dtype=bool)
    is_first[first] = True
    later = np.flatnonzero(~is_first)
    for axis in range(2):
        base = axis * knots.n
        rows.add([base + first], [1.0 / sigma], -err[first, axis] / sigma)
        rows.add(
            [base + later, base + later - 1],
            [1.0 / step_sigma, -phi / step_sigma],
            -(err[later, axis] - phi * err[later - 1, axis]) / step_sigma,
        )


def _observation_rows(
    prior: _Rows,
    rows: _Rows,
    knots: _Knots,
    buckets: Buckets,
    segments: dict[SegmentId, Segment],
    config: MapBuildConfig,
    free_segments: bool = True,
) -> int:
    """Lateral residuals of the passes from their segment's fit, and the segments' own
    corrections (knots after the tracks' 2 * knots.n; none when not free_segments: the
    segments are a map's consensus, held as they are); -> the number of unknowns."""
    from scipy.spatial import cKDTree

    stride = max(round(0.5 / config.track_dt_s), 1)  # a residual every ~0.5 s is plenty
    noise = config.align_noise_m
    n_unknowns = 2 * knots.n
    for seg_id in sorted(segments, key=str):
        seg = segments[seg_id]
        d_grid = np.linspace(0.0, seg.length_m, max(int(seg.length_m / 0.5), 2) + 1)
        curve = seg.xy_m(d_grid)
        tangent = seg.tangent(d_grid)
        normal = np.stack((-tangent[:, 1], tangent[:, 0]), axis=1)
        tree = cKDTree(curve)
        n_bins = max(math.ceil(seg.length_m / config.align_bin_m), 1)
        bins = n_unknowns + np.arange(n_bins + 1)
        if free_segments:
            n_unknowns += n_bins + 1
            # The segment's correction: smooth along it, otherwise free.
            prior.add(
                [bins[1:], bins[:-1]],
                [1.0 / config.align_bin_step_m, -1.0 / config.align_bin_step_m],
                np.zeros(n_bins),
            )
            prior.add([bins], [1.0 / (10.0 * config.pass_sigma_m)], np.zeros(n_bins + 1))
        for p in buckets.by_segment.get(seg_id, []):
            k = np.arange(1, p.xy_m.shape[0] - 1, stride)
            if k.size == 0 or p.first_index < 0:
                continue
            xy = p.xy_m[k]
            _, j = tree.query(xy)
            n = normal[j]
            r = np.sum((xy - curve[j]) * n, axis=1)
            k0, w = knots.locate(p.track, (p.first_index + k - 1).astype(np.float64))
            u = np.clip(d_grid[j] / max(seg.length_m, 1e-9) * n_bins, 0.0, n_bins)
            j0 = np.minimum(np.floor(u).astype(np.int64), n_bins - 1)
            v = u - j0
            cols = [k0, k0 + 1, knots.n + k0, knots.n + k0 + 1]
            vals = [
                n[:, 0] * (1 - w) / noise,
                n[:, 0] * w / noise,
                n[:, 1] * (1 - w) / noise,
                n[:, 1] * w / noise,
            ]
            if free_segments:
                cols += [bins[j0], bins[j0 + 1]]
                vals += [-(1 - v) / noise, -v / noise]
            rows.add(cols, vals, r / noise)
    return n_unknowns


def _track_error_m(knots: _Knots, err: FloatArray, track: int, n_samples: int) -> FloatArray:
    """The error estimate at every sample of one track, (n_samples, 2)."""
    k0, w = knots.locate(track, np.arange(n_samples, dtype=np.float64))
    k1 = np.minimum(k0 + 1, knots.start[track + 1] - 1)
    return np.asarray(err[k0] * (1 - w)[:, None] + err[k1] * w[:, None], dtype=np.float64)


def align_passes(
    tracks_xy_m: Sequence[FloatArray],
    nodes: NodeIndex,
    config: MapBuildConfig,
    buckets: Buckets | None = None,
) -> tuple[list[FloatArray], Buckets]:
    """Tracks with each one's estimated slow error taken off, and their buckets.

    config.align_iterations rounds of: fit the segments, estimate every track's error from
    the lateral residuals (module comment above), take it off, bucket again (the corrected
    passes cross the node rims elsewhere).
    """
    tracks = [np.asarray(t, dtype=np.float64).reshape(-1, 2) for t in tracks_xy_m]
    if buckets is None:
        buckets = bucket_tracks(tracks, nodes, config)
    knots = _knot_grid(tracks, config)
    err = np.zeros((knots.n, 2))
    corrected = tracks
    for _ in range(config.align_iterations):
        segments = fit_initial(buckets, config)
        prior, obs = _Rows(), _Rows()
        _prior_rows(prior, knots, err, config)
        n_unknowns = _observation_rows(prior, obs, knots, buckets, segments, config)
        if obs.n_rows == 0:  # no segment between two nodes: nothing to align against
            break
        x = _robust_solve(prior, obs, n_unknowns, _ROBUST_ROUNDS)
        err = err + np.stack((x[: knots.n], x[knots.n : 2 * knots.n]), axis=1)
        corrected = [t - _track_error_m(knots, err, i, t.shape[0]) for i, t in enumerate(tracks)]
        buckets = bucket_tracks(corrected, nodes, config)
    return corrected, buckets


def align_to_map(
    tracks_xy_m: Sequence[FloatArray],
    nodes: NodeIndex,
    reference: dict[SegmentId, Segment],
    config: MapBuildConfig,
    seeds: VariantSeeds | None = None,
) -> tuple[list[FloatArray], Buckets]:
    """New passes with their slow error estimated against an existing map's segments, which
    stay as they are (the many passes that fitted them pinned them), and their buckets.

    What an incremental build does with a new drive's passes instead of aligning every pass
    again: one pass's unknowns, observed through its lateral residuals from the map. A pass
    on no reference segment is left as it was, as align_passes leaves a pass seen alone.
    """
    tracks = [np.asarray(t, dtype=np.float64).reshape(-1, 2) for t in tracks_xy_m]
    buckets = bucket_tracks(tracks, nodes, config, seeds)
    if not config.align_iterations or not tracks:
        return tracks, buckets
    knots = _knot_grid(tracks, config)
    err = np.zeros((knots.n, 2))
    prior, obs = _Rows(), _Rows()
    _prior_rows(prior, knots, err, config)
    driven = {s: g for s, g in reference.items() if s in buckets.by_segment}
    n_unknowns = _observation_rows(prior, obs, knots, buckets, driven, config, False)
    if obs.n_rows == 0:
        return tracks, buckets
    x = _robust_solve(prior, obs, n_unknowns, _ROBUST_ROUNDS)
    err = np.stack((x[: knots.n], x[knots.n : 2 * knots.n]), axis=1)
    corrected = [t - _track_error_m(knots, err, i, t.shape[0]) for i, t in enumerate(tracks)]
    return corrected, bucket_tracks(corrected, nodes, config, seeds)


# --------------------------------------------------------------------------- pinned joins

Port = tuple[str, RoadId]  # ("in", road): the road's end; ("out", road): the road's start


def _ports(seg_id: SegmentId) -> tuple[Port, Port]:
    """(start port, end port) of a segment."""
    if isinstance(seg_id, TurnId):
        return ("in", seg_id.in_road), ("out", seg_id.out_road)
    return ("out", seg_id), ("in", seg_id)


# Pinning a point and a direction at both ends takes 4 coefficients per axis; the pinned fit
# gets that many more (past max_degree too), so it keeps the freedom its degree gave the
# unpinned one. Without them a short road (degree 4) kept one free coefficient: a 38 m bend
# was cut by 4.7 m (issue 6).
PIN_CONSTRAINTS = 4


def pin_joins(
    segments: dict[SegmentId, Segment], config: MapBuildConfig
) -> dict[SegmentId, Segment]:
    """Refit with every segment end pinned to its port's shared point and direction."""
    ends: dict[Port, list[tuple[FloatArray, FloatArray]]] = {}
    for seg_id, seg in sorted(segments.items(), key=lambda kv: str(kv[0])):
        start, end = _ports(seg_id)
        for port, d_end in ((start, 0.0), (end, seg.length_m)):
            ends.setdefault(port, []).append((seg.xy_m(d_end), seg.tangent(d_end)))
    port_pose: dict[Port, tuple[FloatArray, FloatArray]] = {}
    for port, members in ends.items():
        point = np.mean([m[0] for m in members], axis=0)
        direction = np.sum([m[1] for m in members], axis=0)
        port_pose[port] = (point, direction / max(float(np.linalg.norm(direction)), 1e-12))
    out: dict[SegmentId, Segment] = {}
    for seg_id, seg in segments.items():
        d, xy = neighbour_data(seg, segments, config)
        start, end = _ports(seg_id)
        t0, scale = fit_scale(seg.length_m, config.delta_m)
        coef = _constrained_fit(
            d,
            xy,
            max(seg.degree, 3) + PIN_CONSTRAINTS,
            t0,
            scale,
            [(0.0, *port_pose[start]), (seg.length_m, *port_pose[end])],
        )
        out[seg_id] = replace(seg, poly=Poly(coef=coef, t0_s=t0, scale_s=scale))
    return out


def _constrained_fit(
    d: FloatArray,
    xy: FloatArray,
    degree: int,
    t0: float,
    scale: float,
    pins: list[tuple[float, FloatArray, FloatArray]],
) -> FloatArray:
    """Least squares of x(u), y(u) with, at each pin (d, point, direction): xy(d) = point and
    xy'(d) = direction (a unit vector).

    Null-space method: c = c_p + N z with C c_p = e, then min |A N z - (b - A c_p)| by lstsq,
    which keeps the conditioning of A (a KKT system would square it). -> coef (degree+1, 2).
    """
    p = degree + 1
    u = (d - t0) / scale
    a = np.vander(u, p, increasing=True)
    big_a = np.block([[a, np.zeros_like(a)], [np.zeros_like(a), a]])
    b = np.concatenate((xy[:, 0], xy[:, 1]))
    rows, rhs = [], []
    powers = np.arange(p)
    for d_pin, point, direction in pins:
        up = (d_pin - t0) / scale
        val = up**powers
        # d/dd of u**k = k u**(k-1) / scale: the pin is on the slope in d (arc length), not
        # in u, whose unit is `scale` metres (a slope of 1 in u is 1/scale m/m: speed ~0).
        der = np.where(powers > 0, powers * up ** np.maximum(powers - 1, 0), 0.0) / scale
        zero = np.zeros(p)
        rows += [np.concatenate((val, zero)), np.concatenate((zero, val))]
        rhs += [float(point[0]), float(point[1])]
        # xy'(d) = the unit port direction: d is arc length, so the speed is 1; pinning only
        # the direction (cross product 0) would let a fit run the join backwards.
        rows += [np.concatenate((der, zero)), np.concatenate((zero, der))]
        rhs += [float(direction[0]), float(direction[1])]
    c_mat, e = np.array(rows), np.array(rhs)
    c_p = np.linalg.lstsq(c_mat, e, rcond=None)[0]
    _, sv, vt = np.linalg.svd(c_mat)
    rank = int(np.sum(sv > 1e-12 * sv[0]))
    null = vt[rank:].T
    z = np.linalg.lstsq(big_a @ null, b - big_a @ c_p, rcond=None)[0]
    c = c_p + null @ z
    return np.stack((c[:p], c[p:]), axis=1)


# --------------------------------------------------------------------------- the build


def build_map(
    tracks_xy_m: Sequence[FloatArray], nodes: NodeIndex, config: MapBuildConfig
) -> RoadMap:
    """Tracks (local frame, dense) + nodes -> the analytical map (paper steps 1-3 + pinning)."""
    return build_map_aligned(tracks_xy_m, nodes, config)[0]


@dataclass(frozen=True, eq=False)
class MapFit:
    """A build's map and what an incremental update of it starts from (ml.roadmap.update)."""

    road_map: RoadMap
    aligned: list[FloatArray]  # the tracks with their estimated slow GPS error taken off
    fits: dict[SegmentId, Segment]  # step 2's fits of every driven segment, before any drop
    sequences: list[list[SegmentId]]  # each aligned track's segments, in driving order


def build_map_aligned(
    tracks_xy_m: Sequence[FloatArray], nodes: NodeIndex, config: MapBuildConfig
) -> tuple[RoadMap, list[FloatArray]]:
    """build_map, and the tracks with their estimated slow GPS error taken off (the input
    tracks when config.align_iterations is 0): ml.roadmap.refine corrects labels with them.

    With config.branch, nodes are added where rare roads leave or rejoin confirmed ones
    (ml.roadmap.evidence.branch_points) and the tracks are bucketed and aligned again: the
    returned map's nodes are then the given ones plus those.
    """
    fit = build_map_fit(tracks_xy_m, nodes, config)
    return fit.road_map, fit.aligned


def build_map_fit(
    tracks_xy_m: Sequence[FloatArray], nodes: NodeIndex, config: MapBuildConfig
) -> MapFit:
    """build_map_aligned with the fits and sequences an incremental update needs."""
    buckets, aligned = _aligned_buckets(tracks_xy_m, nodes, config)
    fits = fit_initial(buckets, config)
    if config.branch is not None:
        points = branch_points(fits, nodes.centres_m, nodes.radii_m, config.evidence, config.branch)
        if points.shape[0]:
            nodes = with_branch_nodes(nodes, points, config.branch.radius_m)
            buckets, aligned = _aligned_buckets(tracks_xy_m, nodes, config)
            fits = fit_initial(buckets, config)
    return MapFit(finish_map(fits, nodes, config), aligned, fits, buckets.sequences)


def finish_map(fits: dict[SegmentId, Segment], nodes: NodeIndex, config: MapBuildConfig) -> RoadMap:
    """Steps after the fits: rare, duplicate and stray roads left out, the paper's refit
    with neighbours, the joins pinned."""
    initial = drop_strays(
        drop_duplicates(drop_rare(fits, config.min_traversals), config), config.evidence
    )
    segments = refit_with_neighbours(initial, config)
    if config.pin_joins:
        segments = pin_joins(segments, config)
    return RoadMap(nodes, segments, config.sample_step_m)


def _aligned_buckets(
    tracks_xy_m: Sequence[FloatArray], nodes: NodeIndex, config: MapBuildConfig
) -> tuple[Buckets, list[FloatArray]]:
    buckets = bucket_tracks(tracks_xy_m, nodes, config)
    aligned = [np.asarray(t, dtype=np.float64).reshape(-1, 2) for t in tracks_xy_m]
    if config.align_iterations:
        aligned, buckets = align_passes(tracks_xy_m, nodes, config, buckets)
    return buckets, aligned


def with_branch_nodes(nodes: NodeIndex, points_m: FloatArray, radius_m: float) -> NodeIndex:
    """The nodes plus a radius_m disc at each point, named branch<k> (k past any such id)."""
    taken = set(nodes.ids())
    extra: list[Intersection] = []
    k = 0
    for x, y in points_m:
        while f"branch{k}" in taken:
            k += 1
        taken.add(f"branch{k}")
        extra.append(Intersection(f"branch{k}", float(x), float(y), radius_m))
    return NodeIndex.build([*nodes.nodes, *extra])


@dataclass(frozen=True)
class JoinStats:
    n_joins: int
    mean_gap_m: float
    max_gap_m: float
    mean_kink_deg: float
    max_kink_deg: float


def join_stats(segments: dict[SegmentId, Segment]) -> JoinStats:
    """Gap and heading kink between each segment's end and each successor's start."""
    gaps, kinks = [], []
    for seg_id, seg in segments.items():
        for q in successors(seg_id, segments):
            nxt = segments[q]
            gaps.append(float(np.linalg.norm(seg.xy_m(seg.length_m) - nxt.xy_m(0.0))))
            cos = float(np.clip(np.dot(seg.tangent(seg.length_m), nxt.tangent(0.0)), -1, 1))
            kinks.append(math.degrees(math.acos(cos)))
    if not gaps:
        return JoinStats(0, 0.0, 0.0, 0.0, 0.0)
    return JoinStats(
        len(gaps),
        float(np.mean(gaps)),
        float(np.max(gaps)),
        float(np.mean(kinks)),
        float(np.max(kinks)),
    )
