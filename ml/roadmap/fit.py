"""Segments from tracks and their polynomial fits, paper § Analytical Map Representation.

Steps, as the paper lists them:

1. ``bucket_tracks``: every track sample goes into the bucket of its segment, with its distance
   d from the segment start (0 on entering, then summed Euclidean steps). The entry and exit
   points are the interpolated crossings of the node rims, so that d = 0 is the same place on
   every traversal and adjacent segments share their boundary point.
2. ``fit_initial``: x(d), y(d) least squares per segment (ml.poly.fit_poly), degree growing with
   the length but far below the sample count; sampled every 1 m.
3. ``refit_with_neighbours``: each segment refitted on its own 1 m samples plus the last / first
   delta metres of its predecessors / successors, over s = -delta ... end + delta.

Beyond the paper, ``drop_duplicates``: a road that retraces better-driven segments (a pass that
missed a node's disc draws a road past the node on top of the real ones) is left out.

Pass alignment and pinned joins, and build_map which runs every step, are in ml.roadmap.align.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from ml.poly import Poly, fit_poly
from ml.roadmap.evidence import BranchConfig, EvidenceConfig
from ml.roadmap.graph import NodeIndex, RoadId, SegmentId, TurnId
from ml.roadmap.map import Segment, predecessors, successors

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class MapBuildConfig:
    metres_per_degree: float = 20.0  # one more polynomial degree per this much length
    min_degree: int = 3  # cubic at least: the join constraints fix value and slope at both ends
    # Long roads need the degree: a 464 m road with two sharp corners was cut by 3 m at 16
    # (issue 6, seed 11; lane p95 on seeds 11 / 2026 / 7 2.52 / 1.94 / 2.14 -> 2.35 / 1.86 /
    # 1.98 m at 24). The alignment's consensus curves need it too: cut corners there are
    # taken for the passes' GPS error. The power basis on [-1, 1] is solved by QR / lstsq
    # (never normal equations), which keeps this far from float64's limit.
    max_degree: int = 24
    samples_per_coef: int = 5  # degree <= samples / this: "significantly smaller" (paper)
    sample_step_m: float = 1.0  # the paper samples every 1 m
    delta_m: float = 8.0  # neighbour overlap of the refit (paper's delta)
    pin_joins: bool = True
    variant_sep_m: float = 20.0  # traversals of one node pair this far apart are parallel roads
    min_excursion_m: float = 5.0  # a shorter trip out of a node and back into it is rim noise
    # A road pass this close to a third node's rim drove through that node: GPS error carried
    # it outside the disc, and kept it would draw a false road past the node (issue 6).
    graze_m: float = 5.0
    # Pass alignment (align_passes, issue 6): each pass's GPS error is slow (phone GPS: about
    # sigma 4 m per axis, correlated over ~30 s), so it is estimated along the whole track,
    # where other passes share each of its segments, and taken off before the fit.
    # 0: off (the paper's plain averaging). More than 1 measured worse on the drive world:
    # each round re-buckets, and passes that move across a rim change segment.
    align_iterations: int = 1
    track_dt_s: float = 0.1  # tracks are sampled uniformly in time at this step (callers do)
    pass_sigma_m: float = 4.0  # prior per-axis std of a pass's slow error
    pass_tau_s: float = 30.0  # its correlation time
    align_knot_s: float = 2.0  # the error is linear between knots this far apart in time
    align_noise_m: float = 1.0  # std of one lateral residual left after the slow error
    align_bin_m: float = 20.0  # knots of each segment's own lateral correction
    align_bin_step_m: float = 1.0  # std of that correction's change from one knot to the next
    # Segments driven fewer times are left out (with the turns onto and off them): a fleet's
    # one-off detours and GPS excursions are "roads" to the segmentation. 1 keeps everything.
    min_traversals: int = 1
    # A road whose samples run within duplicate_m of better-driven segments, in the same
    # direction, over duplicate_share of its length is one of those roads driven with a GPS
    # error too large for the alignment (a pass that missed a node's disc and drew a road
    # past it, or a variant of a road through its neighbour): it is left out. 0: keep all.
    # Drive world, 3 seeds, true and proposed nodes: every road retraces 0.3 or less except
    # three one-pass roads on proposed nodes, at 0.95 (726 m, seed 11), 0.80 and 0.74 (307 m
    # and a 1131 m one past a node, seed 2026); 0.6 is between the two groups.
    duplicate_m: float = 8.0
    duplicate_share: float = 0.6
    # Roads driven once or twice: kept when their evidence is consistent, dropped as stray
    # traces otherwise (ml.roadmap.evidence, issue 18; thresholds from bench/map_evidence.py).
    evidence: EvidenceConfig = field(default_factory=EvidenceConfig)
    # Nodes where a rare road leaves a confirmed one, and a second bucketing (align.py);
    # None: the given nodes only.
    branch: BranchConfig | None = None

    def __post_init__(self) -> None:
        if not (self.metres_per_degree > 0 and self.sample_step_m > 0 and self.delta_m >= 0):
            raise ValueError(f"invalid MapBuildConfig {self}")
        if not (1 <= self.min_degree <= self.max_degree and self.samples_per_coef >= 1):
            raise ValueError(f"invalid MapBuildConfig degrees {self}")
        if self.pin_joins and self.min_degree < 3:
            raise ValueError("pin_joins needs min_degree >= 3")
        if not (self.variant_sep_m > 0 and self.min_excursion_m >= 0 and self.graze_m >= 0):
            raise ValueError("variant_sep_m must be > 0, min_excursion_m and graze_m >= 0")
        if self.align_iterations < 0 or not (
            self.track_dt_s > 0
            and self.pass_sigma_m > 0
            and self.pass_tau_s > 0
            and self.align_knot_s > 0
            and self.align_noise_m > 0
            and self.align_bin_m > 0
            and self.align_bin_step_m > 0
        ):
            raise ValueError(f"invalid MapBuildConfig alignment settings {self}")
        if self.min_traversals < 1:
            raise ValueError("min_traversals must be >= 1")
        if self.duplicate_m < 0 or not 0 < self.duplicate_share <= 1:
            raise ValueError("duplicate_m must be >= 0 and duplicate_share in (0, 1]")


# --------------------------------------------------------------------------- step 1: buckets


@dataclass(frozen=True, eq=False)
class Traversal:
    """One pass through one segment: samples xy_m (K, 2) with distances d_m (K,) from its start.

    The first and last samples are the rim crossings (d = 0 and d = length_m).
    """

    track: int
    node_before: str
    node_after: str
    inside: str | None  # the node for a turn traversal, None on a road
    xy_m: FloatArray
    d_m: FloatArray
    first_index: int = -1  # index in its track of xy_m[1] (the first sample after entering)

    @property
    def length_m(self) -> float:
        return float(self.d_m[-1])


@dataclass(frozen=True, eq=False)
class Buckets:
    """Step 1's output: traversals per segment, and each track's segment sequence."""

    by_segment: dict[SegmentId, list[Traversal]]
    sequences: list[list[SegmentId]]  # per track, in driving order


def _crossing(
    p0: FloatArray, p1: FloatArray, depth0: float, depth1: float
) -> tuple[float, FloatArray]:
    """Fraction along p0 -> p1 where the rim depth changes sign, and the point there."""
    f = depth0 / (depth0 - depth1) if depth0 != depth1 else 0.5
    f = min(max(f, 0.0), 1.0)
    return f, p0 + f * (p1 - p0)


def _debounce(member: npt.NDArray[np.int64], xy: FloatArray, min_excursion_m: float) -> None:
    """In place: an outside run between two visits of one node, shorter than min_excursion_m
    of path, becomes inside: noise on the rim, not a road from the node back to itself."""
    change = np.flatnonzero(member[1:] != member[:-1]) + 1
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change, [member.size]))
    step = np.concatenate(([0.0], np.hypot(*np.diff(xy, axis=0).T)))
    s = np.cumsum(step)
    for j in range(1, starts.size - 1):
        a, b = starts[j], ends[j]
        if member[a] < 0 and member[a - 1] == member[b] and s[b] - s[a - 1] < min_excursion_m:
            member[a:b] = member[a - 1]


def _track_pieces(
    track_xy_m: FloatArray, nodes: NodeIndex, track: int, min_excursion_m: float
) -> list[Traversal]:
    """Split one track at node rims into complete traversals, in order.

    A piece before the first rim crossing or after the last one is dropped: its segment start
    (or end) was never observed, so its distances d would not line up with other passes.
    """
    xy = np.asarray(track_xy_m, dtype=np.float64).reshape(-1, 2)
    if xy.shape[0] < 2:
        return []
    member = nodes.membership(xy)
    _debounce(member, xy, min_excursion_m)
    centres, radii = nodes.centres_m, nodes.radii_m
    change = np.flatnonzero(member[1:] != member[:-1])  # crossing between i and i+1
    ids = nodes.ids()
    cross: list[tuple[int, FloatArray]] = []  # (index of the sample after, crossing point)
    for i in change:
        a, b = int(member[i]), int(member[i + 1])
        k = a if a >= 0 else b  # the node whose rim is crossed (touching discs: leaving one)
        depth = np.linalg.norm(xy[[i, i + 1]] - centres[k], axis=1) - radii[k]
        _, point = _crossing(xy[i], xy[i + 1], float(depth[0]), float(depth[1]))
        cross.append((int(i) + 1, point))
    pieces: list[Traversal] = []
    for (i0, p_in), (i1, p_out) in itertools.pairwise(cross):
        inside_k = int(member[i0])
        before = int(member[i0 - 1]) if inside_k < 0 else inside_k
        after = int(member[i1]) if inside_k < 0 else inside_k
        pts = np.vstack((p_in, xy[i0:i1], p_out))
        step = np.hypot(*np.diff(pts, axis=0).T)
        d = np.concatenate(([0.0], np.cumsum(step)))
        pieces.append(
            Traversal(
                track=track,
                node_before=ids[before] if before >= 0 else "",
                node_after=ids[after] if after >= 0 else "",
                inside=ids[inside_k] if inside_k >= 0 else None,
                xy_m=pts,
                d_m=d,
                first_index=i0,
            )
        )
    return pieces


def _grazing(roads: list[Traversal], nodes: NodeIndex, graze_m: float) -> BoolArray:
    """Which road passes come within graze_m of the rim of a node they do not join."""
    if not roads:
        return np.zeros(0, dtype=bool)
    # One query over every pass's samples: the rims within graze_m of each.
    idx, _ = nodes.rims_within(np.concatenate([p.xy_m for p in roads]), graze_m)
    position = {node_id: k for k, node_id in enumerate(nodes.ids())}
    ends = np.array(
        [[position.get(p.node_before, -1), position.get(p.node_after, -1)] for p in roads]
    )
    owner = np.repeat(np.arange(len(roads)), [p.xy_m.shape[0] for p in roads])
    joined = (idx == ends[owner, :1]) | (idx == ends[owner, 1:])
    close = np.any((idx >= 0) & ~joined, axis=1)
    return np.bincount(owner, close, minlength=len(roads)) > 0


# Per node pair, the middle of each parallel road known so far, variant k at index k.
VariantSeeds = dict[tuple[str, str], list[FloatArray]]


def variant_seeds(segments: dict[SegmentId, Segment]) -> VariantSeeds:
    """The middles of fitted roads as _road_variants' start: a map updated from a subset of
    its passes numbers each parallel road as the build that fitted it did (a variant number
    missing from segments gets a middle no pass comes near)."""
    seeds: VariantSeeds = {}
    for seg_id, seg in segments.items():
        if isinstance(seg_id, RoadId):
            known = seeds.setdefault((seg_id.from_node, seg_id.to_node), [])
            known += [np.full(2, np.inf)] * (seg_id.variant + 1 - len(known))
            known[seg_id.variant] = seg.xy_m(seg.length_m / 2)
    return seeds


def _road_variants(
    pieces: list[list[Traversal]],
    nodes: NodeIndex,
    config: MapBuildConfig,
    seeds: VariantSeeds | None = None,
) -> dict[int, RoadId]:
    """RoadId of every road piece (keyed by id()), telling parallel roads of one pair apart.

    A piece that grazes a third node gets none (see MapBuildConfig.graze_m), so it and the
    turns on either side of it are left out of the map.
    Deterministic: the first traversal (track order) of a pair defines variant 0, after the
    seeds' variants.
    """
    sep_m = config.variant_sep_m
    centres: VariantSeeds = {pair: list(mids) for pair, mids in (seeds or {}).items()}
    out: dict[int, RoadId] = {}
    roads = [p for track in pieces for p in track if p.inside is None]
    grazing = _grazing(roads, nodes, config.graze_m)
    for p, grazes in zip(roads, grazing, strict=True):
        if grazes:
            continue
        mid = np.array([np.interp(p.length_m / 2, p.d_m, p.xy_m[:, c]) for c in range(2)])
        known = centres.setdefault((p.node_before, p.node_after), [])
        dist = [float(np.hypot(*(mid - c))) for c in known]
        if dist and min(dist) < sep_m:
            variant = int(np.argmin(dist))
        else:
            variant = len(known)
            known.append(mid)
        out[id(p)] = RoadId(p.node_before, p.node_after, variant)
    return out


def bucket_tracks(
    tracks_xy_m: Sequence[FloatArray],
    nodes: NodeIndex,
    config: MapBuildConfig,
    seeds: VariantSeeds | None = None,
) -> Buckets:
    """Step 1 of the paper: tracks (each (N, 2), densely sampled, local frame) -> buckets.

    A turn needs the road before and after it, so a turn traversal is kept only between two
    complete road traversals. seeds: parallel roads known before (variant_seeds).
    """
    pieces = [_track_pieces(t, nodes, i, config.min_excursion_m) for i, t in enumerate(tracks_xy_m)]
    road_of = _road_variants(pieces, nodes, config, seeds)
    by_segment: dict[SegmentId, list[Traversal]] = {}
    sequences: list[list[SegmentId]] = []
    for track in pieces:
        seq: list[SegmentId] = []
        for j, p in enumerate(track):
            seg: SegmentId | None = None
            if p.inside is None:
                seg = road_of.get(id(p))
            elif (
                0 < j < len(track) - 1
                and id(track[j - 1]) in road_of
                and id(track[j + 1]) in road_of
            ):
                seg = TurnId(road_of[id(track[j - 1])], road_of[id(track[j + 1])])
            if seg is None:
                continue
            by_segment.setdefault(seg, []).append(p)
            seq.append(seg)
        sequences.append(seq)
    return Buckets(by_segment=by_segment, sequences=sequences)


# --------------------------------------------------------------------------- step 2: fits


def _degree(length_m: float, n_samples: int, config: MapBuildConfig) -> int:
    by_length = config.min_degree + int(length_m // config.metres_per_degree)
    by_count = max(n_samples // config.samples_per_coef - 1, 1)
    return max(
        min(by_length, config.max_degree, by_count), 1 if n_samples < 8 else config.min_degree
    )


def fit_scale(length_m: float, delta_m: float) -> tuple[float, float]:
    """t0 and scale of the normalised parameter: [-delta, L + delta] -> [-1, 1]."""
    return 0.5 * length_m, max(0.5 * length_m + delta_m, 0.5)


def fit_initial(buckets: Buckets, config: MapBuildConfig) -> dict[SegmentId, Segment]:
    """Step 2: least-squares x(d), y(d) per segment from its bucket."""
    out: dict[SegmentId, Segment] = {}
    for seg_id in sorted(buckets.by_segment, key=str):
        passes = buckets.by_segment[seg_id]
        length = float(np.median([p.length_m for p in passes]))
        # Each pass is stretched to the median length: a pass on the outside of a bend is a
        # few percent longer, and unscaled its exit would blur the fit's end over metres.
        d = np.concatenate([p.d_m * (length / max(p.length_m, 1e-9)) for p in passes])
        xy = np.concatenate([p.xy_m for p in passes])
        deg = _degree(length, d.size, config)
        t0, scale = fit_scale(length, 0.0)
        poly = fit_poly(d, xy, deg, t0_s=t0, scale_s=scale)
        # Summed steps between noisy samples overstate the length (noise adds to every step),
        # so d is mapped to the arc length of the first fit and the fit is done again on that.
        d, length = _arc_length(poly, length, d)
        t0, scale = fit_scale(length, 0.0)
        poly = fit_poly(d, xy, deg, t0_s=t0, scale_s=scale)
        out[seg_id] = Segment(seg_id, length, poly, len(passes), int(d.size))
    return out


def _arc_length(poly: Poly, length_m: float, d_m: FloatArray) -> tuple[FloatArray, float]:
    """d on the fitted curve -> its arc length from d = 0; and the curve's total length."""
    grid = np.linspace(0.0, length_m, max(int(length_m / 0.25), 8) + 1)
    step = np.hypot(*np.diff(poly(grid), axis=0).T)
    arc = np.concatenate(([0.0], np.cumsum(step)))
    return np.interp(d_m, grid, arc), float(arc[-1])


# --------------------------------------------------------------------------- step 3: refit


def neighbour_data(
    seg: Segment, segments: dict[SegmentId, Segment], config: MapBuildConfig
) -> tuple[FloatArray, FloatArray]:
    """Own 1 m samples plus neighbours' ends, on the parameter s in [-delta, L + delta]."""
    step, delta = config.sample_step_m, config.delta_m
    own = seg.sample_d_m(step)
    if own.size <= 2 * (seg.degree + 1):
        # A segment a few metres long (two discs all but touching) has fewer 1 m samples than
        # its polynomial has coefficients; its own fit sampled more densely is as good data.
        own = np.linspace(0.0, seg.length_m, 2 * (seg.degree + 1) + 1)
    d_parts = [own]
    xy_parts = [seg.xy_m(d_parts[0])]
    for p in predecessors(seg.seg_id, segments):
        other = segments[p]
        d = other.sample_d_m(step)
        d = d[d >= other.length_m - delta]
        d_parts.append(d - other.length_m)
        xy_parts.append(other.xy_m(d))
    for q in successors(seg.seg_id, segments):
        other = segments[q]
        d = other.sample_d_m(step)
        d = d[d <= delta]
        d_parts.append(seg.length_m + d)
        xy_parts.append(other.xy_m(d))
    return np.concatenate(d_parts), np.concatenate(xy_parts)


def refit_with_neighbours(
    segments: dict[SegmentId, Segment], config: MapBuildConfig
) -> dict[SegmentId, Segment]:
    """Step 3 (paper): refit each segment on s = -delta ... end + delta with its neighbours."""
    out: dict[SegmentId, Segment] = {}
    for seg_id, seg in segments.items():
        d, xy = neighbour_data(seg, segments, config)
        t0, scale = fit_scale(seg.length_m, config.delta_m)
        poly = fit_poly(d, xy, seg.degree, t0_s=t0, scale_s=scale)
        out[seg_id] = replace(seg, poly=poly)
    return out


# --------------------------------------------------------------------------- left out


def _turns_between_kept(kept: dict[SegmentId, Segment]) -> dict[SegmentId, Segment]:
    return {
        s: g
        for s, g in kept.items()
        if not isinstance(s, TurnId) or (s.in_road in kept and s.out_road in kept)
    }


def drop_rare(segments: dict[SegmentId, Segment], min_traversals: int) -> dict[SegmentId, Segment]:
    """Segments driven at least min_traversals times, and only turns between kept roads."""
    return _turns_between_kept(
        {s: g for s, g in segments.items() if g.n_traversals >= min_traversals}
    )


# Tangents within this angle go the same way: a duplicate runs along its road, give or take
# the GPS error's own wander; the other direction of a two-way road is ~180 deg away.
_SAME_WAY_DEG = 30.0


def drop_duplicates(
    segments: dict[SegmentId, Segment], config: MapBuildConfig
) -> dict[SegmentId, Segment]:
    """Roads that retrace better-driven segments (MapBuildConfig.duplicate_m) left out, with
    the turns onto and off them. Deterministic: it depends only on the segments."""
    from scipy.spatial import cKDTree

    if config.duplicate_m <= 0 or not segments:
        return segments
    ids = sorted(segments, key=str)
    d = [segments[s].sample_d_m(config.sample_step_m) for s in ids]
    xy = np.concatenate([segments[s].xy_m(di) for s, di in zip(ids, d, strict=True)])
    tangent = np.concatenate([segments[s].tangent(di) for s, di in zip(ids, d, strict=True)])
    owner = np.repeat(np.arange(len(ids)), [di.size for di in d])
    count = np.array([segments[s].n_traversals for s in ids])[owner]
    pairs = cKDTree(xy).query_pairs(config.duplicate_m, output_type="ndarray")
    a, b = np.concatenate((pairs[:, 0], pairs[:, 1])), np.concatenate((pairs[:, 1], pairs[:, 0]))
    # Sample a is retraced by b: b's segment was driven more, in the same direction.
    along = np.sum(tangent[a] * tangent[b], axis=1) > math.cos(math.radians(_SAME_WAY_DEG))
    covered = np.zeros(xy.shape[0], dtype=bool)
    covered[a[along & (count[b] > count[a])]] = True
    share = np.bincount(owner, covered, minlength=len(ids)) / np.bincount(owner)
    dropped = {
        s
        for s, f in zip(ids, share, strict=True)
        if isinstance(s, RoadId) and f >= config.duplicate_share
    }
    return _turns_between_kept({s: g for s, g in segments.items() if s not in dropped})
