"""Roads driven once or twice: kept when their evidence is consistent, dropped as stray
traces otherwise (issue 18, item 2).

A fleet drives most roads many times, but a map from crowd-sourced GPS must also carry the
side street one driver took once. Dropping every road driven fewer than three times (issue 6)
lost 11.7 of Chicago's 48.4 km of driven truth (bench/results/map_diagnose_chicago.json). Kept
unfiltered, the roads driven once or twice there are 188 roads, 32.9 km, of which about 6.7 km
lie on an OSM road: the rest are a pass whose GPS error carried it along a busy road a lane or
a block off, a detour drawn through a node it missed, or the shuttles' loops through parking
lots and campus paths.

What tells the two apart without a truth map is the rest of the map: a real road driven once
runs where no other road runs (except at its ends, where it meets them), while a stray trace
shadows a road that other passes drove. So a road driven fewer than ``confirm_traversals``
times is judged against the confirmed roads (driven at least that often):

- ``off_share``: the share of its samples, away from its ends, farther than ``near_m`` from
  every confirmed road; kept when it is at least ``min_off_share``;
- a road whose reverse (same two nodes, the other way) is confirmed and runs within a lane of
  it is kept whatever its share: one road driven both ways is one centreline with two
  directed segments, and its rare direction is as real as the busy one.

What was measured (bench/map_evidence.py, bench/results/map_evidence.json): on the simulated
town (20 drives x 10 min, seed 2026, proposed nodes) only one road is rare and it is real, so
every setting keeps it; on Chicago, labelled by its own traces (a rare road is confirmed when
another trip runs along it), no setting of near_m / min_off_share beats keeping every rare
road (F1 0.39 at share 0, 0.35 at the default 0.5): Chicago's non-roads are off every road as
much as its side streets are. The defaults are the midpoint between the stray and the street
of tests/ml/roadmap/test_evidence.py (shares < 0.2 and > 0.5), not a fit. Against Chicago's
truth (validation only): GEO / TOPO F1 0.575 / 0.526 keeping every rare road, 0.589 / 0.540
judged, 0.638 / 0.621 with no rare road at all.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from ml.roadmap.graph import RoadId, SegmentId, TurnId
from ml.roadmap.map import Segment

FloatArray = npt.NDArray[np.float64]

# Two directions of one road lie a lane or two apart (ml.roadmap.export.PAIR_SEP_M).
_REVERSE_SEP_M = 8.0


@dataclass(frozen=True)
class EvidenceConfig:
    confirm_traversals: int = 3  # roads driven this often need no further evidence; 1: off
    near_m: float = 12.0  # a sample this close to a confirmed road lies on that road
    end_m: float = 30.0  # samples this far (arc) from either end are judged: ends meet roads
    min_off_share: float = 0.5  # of the judged samples, at least this share off other roads
    step_m: float = 2.0  # sample spacing of the judgement

    def __post_init__(self) -> None:
        if self.confirm_traversals < 1:
            raise ValueError("confirm_traversals must be >= 1")
        if not (self.near_m > 0 and self.end_m >= 0 and self.step_m > 0):
            raise ValueError(f"invalid EvidenceConfig {self}")
        if not 0 <= self.min_off_share <= 1:
            raise ValueError("min_off_share must be in [0, 1]")


@dataclass(frozen=True)
class RoadEvidence:
    """One rare road's judgement: off_share (nan when too short to judge: it is kept, as a
    road between two nodes that close cannot shadow another), reverse_confirmed, kept."""

    road: RoadId
    n_traversals: int
    length_m: float
    off_share: float
    reverse_confirmed: bool
    kept: bool


def _samples(seg: Segment, step_m: float) -> FloatArray:
    n = max(int(np.ceil(seg.length_m / step_m)), 1)
    return np.linspace(0.0, seg.length_m, n + 1)


def _mean_gap_m(a: Segment, b: Segment, step_m: float) -> float:
    """Mean distance from a's samples to b's (b sampled as densely)."""
    tree = cKDTree(b.xy_m(_samples(b, step_m)))
    dist, _ = tree.query(a.xy_m(_samples(a, step_m)))
    return float(np.mean(dist))


def judge_rare_roads(
    segments: dict[SegmentId, Segment], config: EvidenceConfig
) -> list[RoadEvidence]:
    """The evidence of every road driven fewer than confirm_traversals times, sorted by id."""
    confirmed = [
        s
        for s, g in segments.items()
        if isinstance(s, RoadId) and g.n_traversals >= config.confirm_traversals
    ]
    rare = sorted(
        s
        for s, g in segments.items()
        if isinstance(s, RoadId) and g.n_traversals < config.confirm_traversals
    )
    if not rare:
        return []
    tree = None
    if confirmed:
        pts = np.concatenate(
            [segments[s].xy_m(_samples(segments[s], config.step_m)) for s in confirmed]
        )
        tree = cKDTree(pts)
    by_pair: dict[tuple[str, str], list[RoadId]] = {}
    for s in confirmed:
        by_pair.setdefault((s.from_node, s.to_node), []).append(s)
    out: list[RoadEvidence] = []
    for r in rare:
        seg = segments[r]
        reverse = any(
            _mean_gap_m(seg, segments[q], config.step_m) < _REVERSE_SEP_M
            for q in by_pair.get((r.to_node, r.from_node), [])
        )
        d = _samples(seg, config.step_m)
        d = d[(d >= config.end_m) & (d <= seg.length_m - config.end_m)]
        if d.size == 0:
            share = float("nan")
        elif tree is None:
            share = 1.0
        else:
            dist, _ = tree.query(seg.xy_m(d), distance_upper_bound=config.near_m)
            share = float(np.mean(~np.isfinite(dist)))
        kept = reverse or not (share < config.min_off_share)  # nan: too short to judge, kept
        out.append(RoadEvidence(r, seg.n_traversals, seg.length_m, share, reverse, kept))
    return out


def drop_strays(
    segments: dict[SegmentId, Segment], config: EvidenceConfig
) -> dict[SegmentId, Segment]:
    """Segments without the rare roads judge_rare_roads does not keep, nor turns onto them."""
    dropped = {e.road for e in judge_rare_roads(segments, config) if not e.kept}
    kept = {s: g for s, g in segments.items() if s not in dropped}
    return {
        s: g
        for s, g in kept.items()
        if not isinstance(s, TurnId) or (s.in_road in kept and s.out_road in kept)
    }


# --------------------------------------------------------------------------- branch nodes
#
# A rare road often shares its first or last stretch with a confirmed one: the driver came
# along a busy road and turned off where nobody else did, so the proposals (which need several
# passes parting, ml.roadmap.proposals) put no node there, and the road runs from the busy
# road's last node, on top of it, before it leaves. Judged whole it is half a duplicate; a
# node where it leaves (and one where it comes back) splits it into the busy road's part,
# which joins that road's bucket, and its own part, which is judged alone.


@dataclass(frozen=True)
class BranchConfig:
    min_off_m: float = 40.0  # an off-road run this long is a road of its own
    min_on_m: float = 20.0  # ... and an on-road run this long is on the confirmed road
    radius_m: float = 12.0  # disc of a branch node (the admin discs' minimum, + GPS margin)
    clear_m: float = 10.0  # no branch node within this of an existing node's rim

    def __post_init__(self) -> None:
        if not (self.min_off_m > 0 and self.min_on_m > 0 and self.radius_m > 0):
            raise ValueError(f"invalid BranchConfig {self}")
        if self.clear_m < 0:
            raise ValueError("clear_m must be >= 0")


def _runs(flag: npt.NDArray[np.bool_]) -> list[tuple[int, int, bool]]:
    """(start, end exclusive, value) of the runs of equal values."""
    change = np.flatnonzero(flag[1:] != flag[:-1]) + 1
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change, [flag.size]))
    return [(int(a), int(b), bool(flag[a])) for a, b in zip(starts, ends, strict=True)]


def branch_points(
    segments: dict[SegmentId, Segment],
    node_centres_m: FloatArray,
    node_radii_m: FloatArray,
    config: EvidenceConfig,
    branch: BranchConfig,
) -> FloatArray:
    """(K, 2) points on confirmed roads where a rare road leaves or rejoins them.

    Along each rare road (samples every step_m, whole length): on = within near_m of a
    confirmed road. Where an on-run of min_on_m meets an off-run of min_off_m, the point is
    the confirmed road's sample nearest the last (first) on sample. Points within clear_m of
    a node's rim, or of an earlier point's disc, are left out.
    """
    confirmed = [
        s
        for s, g in segments.items()
        if isinstance(s, RoadId) and g.n_traversals >= config.confirm_traversals
    ]
    rare = sorted(
        s
        for s, g in segments.items()
        if isinstance(s, RoadId) and g.n_traversals < config.confirm_traversals
    )
    if not confirmed or not rare:
        return np.zeros((0, 2))
    pts = np.concatenate(
        [segments[s].xy_m(_samples(segments[s], config.step_m)) for s in confirmed]
    )
    tree = cKDTree(pts)
    found: list[FloatArray] = []
    for r in rare:
        seg = segments[r]
        xy = seg.xy_m(_samples(seg, config.step_m))
        dist, j = tree.query(xy, distance_upper_bound=config.near_m)
        on = np.isfinite(dist)
        runs = _runs(on)
        for (a0, a1, av), (b0, b1, bv) in itertools.pairwise(runs):
            on_len, off_len = ((a1 - a0), (b1 - b0)) if av else ((b1 - b0), (a1 - a0))
            if av == bv or on_len * config.step_m < branch.min_on_m:
                continue
            if off_len * config.step_m < branch.min_off_m:
                continue
            k = a1 - 1 if av else b0  # the on sample next to the off run
            found.append(pts[j[k]])
    out: list[FloatArray] = []
    for p in found:
        rim = np.linalg.norm(node_centres_m - p, axis=1) - node_radii_m
        if rim.size and float(rim.min()) < branch.clear_m:
            continue
        if any(float(np.linalg.norm(p - q)) < 2 * branch.radius_m + branch.clear_m for q in out):
            continue
        out.append(p)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)
