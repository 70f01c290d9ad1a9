"""Intersections (map nodes) proposed from GPS tracks (issues 6 and 18).

The paper's map build takes "the geolocation of the nodes centers and their radius" as given
(§ Analytical Map Representation). Here they are found in the tracks themselves, by one of
two methods (ProposalConfig.source):

- ``skeleton`` (the default, issue 18): where the lines of the tracks' density skeleton
  (ml.roadmap.skeleton) meet or stop: junctions and dead ends. It finds junctions every pass
  drives straight through and the ends of roads, which the map build needs (it fits a road
  only between two nodes). On every data set of bench/map_real.py it beats the events
  method, most on short trips and real GPS (Chicago GEO / TOPO F1 0.545 / 0.578 -> 0.754 /
  0.671, Helsinki 1 Hz 0.381 / 0.270 -> 0.935 / 0.912, with the build's waypoints,
  ml.roadmap.build);
- ``events`` (issue 6), below: where traces branch and merge; ``union`` adds the skeleton's
  nodes away from the events' ones.

The events method: a node is a place where passes that shared a road part (a branch) or
passes from different roads join (a merge). A bend is neither (every pass follows it), nor is
a track end or a dead end where everybody turns round, so none of them is proposed.

Method, all vectorised over samples:

1. Each track is resampled every ``step_m`` of arc length, so that a car waiting at a light
   does not weigh more than one driving by; its unit tangent comes from a chord.
2. Pairs of samples from different passes ("together"): closer than ``together_m``, headings
   within ``same_heading_deg``, at most ``max_partners`` per sample. A track that comes back
   to a place later is another pass.
3. A pair is a branch when, ``look_m``, 1.5 and 2 ``look_m`` further along both passes, they
   are apart by more than ``apart_m`` growing in proportion (the nearest of the partner's
   samples around that arc distance), and the leaving pass has company there; a merge when
   the same holds looking back. GPS noise between two passes of one road stays well under
   that (sigma ~4 m fixes are ~2-3 m after smoothing, and correlated along the road) and does
   not keep growing, while passes that took different roads are tens of metres apart.
4. One event per pass pair and parting, at the last sample where the gap is still within
   ``split_margin_m`` of what it was where the two were together.
5. Events are clustered by mean shift (flat kernel ``cluster_m``), modes closer than
   ``merge_m`` fused; one with ``min_events`` events from ``min_tracks`` tracks is a node,
   with a radius from the spread of its events plus a GPS margin, clipped like the bench's
   admin-given discs.
6. The node's centre is then moved to where the axes of its roads meet (least squares over
   the straight samples of its events' passes, leg_near_m to leg_far_m from each event):
   events sit where traffic parts, past the centre on the roads driven out of a junction and
   before it on those driven in, pulled towards the busiest turns.
7. ``realign_rounds`` times: every pass's slow GPS error is estimated against the roads
   between these nodes (ml.roadmap.align.align_passes, as the map build does, with a
   lower degree cap: ProposalConfig.realign_max_degree) and taken off, and 1-6 run again on
   the aligned passes. A pass whose slow error carries it 5-10 m off its road for a minute
   looks like a parting to every pass it leaves; aligned, it no longer does, and the passes
   of each road are tighter where they really part (drive world, 20 drives of 10 min, seeds
   2026 / 7 / 11, branching nodes with a proposal within 10 m of the junction, its road
   ends' mean or a member OSM junction: 85 / 100 / 77 % -> 92 / 100 / 92 %, spurious
   proposals 0 / 2 / 2 -> 0 / 0 / 0; a second round measured mixed).

A crossing where no pass ever turns has no branch or merge and is not found (nor is it
needed: build_map then keeps the two roads through it). Crossings of strands with different
headings are not proposed on their own either: a bridge is such a crossing too, and in the
bench town every degree >= 3 node with no turn driven is where a two-way road splits into
two carriageways, which no strands cross.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ml.roadmap.align import align_passes
from ml.roadmap.fit import MapBuildConfig
from ml.roadmap.graph import Intersection, NodeIndex
from ml.roadmap.skeleton import SkeletonConfig, joined_lines, line_ends, skeleton_lines_m

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


PROPOSAL_SOURCES = ("events", "skeleton", "union")


@dataclass(frozen=True)
class ProposalConfig:
    """Defaults suit phone GPS (sigma ~4 m fixes) after RTS smoothing, sampled ~1 m apart."""

    step_m: float = 2.0  # resampling step along each track
    tangent_m: float = 8.0  # chord for the heading: long enough to average the noise out
    together_m: float = 6.0  # two passes of one road, same direction, are this close
    same_heading_deg: float = 35.0
    look_m: float = 40.0  # how far past a candidate branch the passes are compared
    apart_m: float = 12.0  # ... and how far apart they must then be
    window_m: float = 12.0  # partner's samples within this arc of the look point count
    min_revisit_m: float = 150.0  # one track at one place again after this much is a new pass
    split_margin_m: float = 3.0  # gap growth that marks where two passes part
    anchor_every: int = 2  # test every n-th sample as a branch candidate (cost)
    max_partners: int = 32  # nearest anchors looked at per anchor (cost on busy roads)
    cluster_m: float = 7.0  # mean-shift bandwidth: junctions ~15 m apart stay apart
    merge_m: float = 14.0  # modes closer than this are one node
    mean_shift_iterations: int = 30
    min_company: int = 1  # together-pairs a leaving pass needs on its new road
    min_events: int = 8  # fewer parting pass pairs is noise, not a node
    min_tracks: int = 5  # distinct tracks whose events make the node
    extent_quantile: float = 0.8  # the node's extent: this quantile of its events' distance
    gps_margin_m: float = 5.0  # radius = extent + this (as the bench's admin discs)
    min_radius_m: float = 10.0  # smaller discs are missed by passes through them (bench)
    max_radius_m: float = 25.0
    # Centre refinement (_refine_centre): where the axes of the roads around a node meet.
    leg_near_m: float = 4.0  # an event's passes are sampled this far ...
    leg_far_m: float = 15.0  # ... to this far from it (short of a neighbouring junction)
    straight_m: float = 8.0  # a sample is on a road's axis when its pass runs straight ...
    straight_deg: float = 10.0  # ... (turns less than this) for straight_m either side
    axis_gate_m: float = 6.0  # an axis passing farther from the event mode is another road's
    axis_prior_share: float = 0.05  # weight kept on the mode: this share of the axes' ...
    axis_prior_min: float = 8.0  # ... and at least this many samples' worth
    max_axis_shift_m: float = 15.0  # the refined centre moves at most this far from the mode
    realign_rounds: int = 1  # propose again on the passes aligned to these nodes' roads (7.)
    # The realign rounds fit the roads between the first proposals with this degree cap, not
    # the map build's (24): at 24 there seed 11's proposals moved by up to 1 m, two discs
    # 20.1 m apart (radii 10 m) stopped merging and the map on them fell from GEO / TOPO F1
    # 0.900 / 0.763 to 0.896 / 0.745 (seed 7: 0.948 / 0.735 -> 0.946 / 0.699; bench/map_nodes.py).
    realign_max_degree: int = 16
    # Which nodes: "events" (1-7 above), "skeleton" (where the density skeleton's lines meet
    # or stop, _skeleton_nodes) or "union" (the events' nodes plus the skeleton's away from
    # them).
    source: str = "skeleton"
    skeleton_join_m: float = 6.0  # skeleton line ends this close are one place
    skeleton_radius_m: float = 15.0  # the disc of a skeleton node
    # The proposals' skeleton keeps a road driven once (SkeletonConfig.min_traces 1) and
    # closes with a 5-cell disc. bench/map_real.py, GEO / TOPO F1, 2 traces and 3 x 3 ->
    # these: Chicago 0.673 / 0.605 -> 0.752 / 0.642, Berlin 1 Hz 0.769 / 0.723 -> 0.910 /
    # 0.848, 0.1 Hz 0.677 / 0.579 -> 0.840 / 0.760, Helsinki 1 Hz 0.932 / 0.875 -> 0.955 /
    # 0.932, grid 1 Hz 0.972 / 0.960 -> 0.978 / 0.972, grid 0.2 Hz 0.939 / 0.896 -> 0.930 /
    # 0.914; worse only on Helsinki 0.2 Hz, 0.920 / 0.913 -> 0.854 / 0.797, where single
    # traces interpolated over 5 s add strays. 1 trace with the 3 x 3 square: Chicago 0.727 /
    # 0.600.
    skeleton_min_traces: int = 1
    skeleton_close_cells: int = 5

    def __post_init__(self) -> None:
        if self.source not in PROPOSAL_SOURCES:
            raise ValueError(f"source must be one of {PROPOSAL_SOURCES}, got {self.source!r}")
        if not (self.skeleton_join_m > 0 and self.skeleton_radius_m > 0):
            raise ValueError("skeleton_join_m and skeleton_radius_m must be > 0")
        if self.skeleton_min_traces < 1 or self.skeleton_close_cells < 3:
            raise ValueError("skeleton_min_traces must be >= 1 and skeleton_close_cells >= 3")
        positive = (
            self.step_m,
            self.tangent_m,
            self.together_m,
            self.look_m,
            self.apart_m,
            self.window_m,
            self.split_margin_m,
            self.cluster_m,
            self.merge_m,
            self.min_radius_m,
            self.leg_far_m,
            self.straight_m,
            self.axis_gate_m,
            self.axis_prior_min,
        )
        if not all(math.isfinite(v) and v > 0 for v in positive):
            raise ValueError(f"ProposalConfig lengths must be finite and > 0: {self}")
        if not 0 < self.same_heading_deg < 90:
            raise ValueError("same_heading_deg must be in (0, 90)")
        if self.apart_m <= self.together_m:
            raise ValueError("apart_m must exceed together_m")
        if self.look_m < 2 * self.step_m or self.window_m < self.step_m:
            raise ValueError("look_m must be >= 2 steps and window_m >= 1 step")
        if self.min_revisit_m < self.look_m:
            raise ValueError("min_revisit_m must be >= look_m")
        if self.realign_rounds < 0 or self.realign_max_degree < 3:
            raise ValueError("realign_rounds must be >= 0 and realign_max_degree >= 3")
        if self.anchor_every < 1 or self.mean_shift_iterations < 1 or self.max_partners < 1:
            raise ValueError("anchor_every, max_partners, mean_shift_iterations must be >= 1")
        if self.min_events < 1 or self.min_tracks < 1 or self.min_company < 0:
            raise ValueError("min_events, min_tracks must be >= 1, min_company >= 0")
        if not 0 < self.extent_quantile <= 1:
            raise ValueError("extent_quantile must be in (0, 1]")
        if not 0 <= self.leg_near_m < self.leg_far_m or not 0 < self.straight_deg < 90:
            raise ValueError("need 0 <= leg_near_m < leg_far_m and straight_deg in (0, 90)")
        if not 0 < self.axis_prior_share <= 1 or self.max_axis_shift_m < 0:
            raise ValueError("axis_prior_share must be in (0, 1] and max_axis_shift_m >= 0")
        if self.gps_margin_m < 0 or self.max_radius_m < self.min_radius_m:
            raise ValueError("gps_margin_m must be >= 0 and max_radius_m >= min_radius_m")


# --------------------------------------------------------------------------- samples


@dataclass(frozen=True, eq=False)
class _Samples:
    """All tracks resampled and concatenated: xy_m (M, 2), unit tangent (M, 2), track (M,),
    index within the track (M,) and each sample's track length in samples (M,)."""

    xy_m: FloatArray
    tangent: FloatArray
    track: IntArray
    index: IntArray
    count: IntArray


def _resample(xy_m: FloatArray, step_m: float) -> FloatArray:
    """Points every step_m of arc length along a polyline (its end dropped if short)."""
    step = np.hypot(*np.diff(xy_m, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(step)))
    keep = np.concatenate(([True], step > 0))  # interp needs strictly increasing s
    grid = np.arange(0.0, s[-1], step_m)
    return np.stack([np.interp(grid, s[keep], xy_m[keep, c]) for c in range(2)], axis=1)


def _samples(tracks_xy_m: Sequence[FloatArray], config: ProposalConfig) -> _Samples:
    """Resampled tracks; one too short to look ahead of and behind a point is dropped."""
    half = max(round(config.tangent_m / (2 * config.step_m)), 1)
    min_count = 2 * _steps(config.look_m + config.window_m, config) + 2
    parts: list[FloatArray] = []
    tangents: list[FloatArray] = []
    for t in tracks_xy_m:
        xy = np.asarray(t, dtype=np.float64).reshape(-1, 2)
        if xy.shape[0] < 2:
            continue
        r = _resample(xy, config.step_m)
        if r.shape[0] < min_count:
            continue
        idx = np.arange(r.shape[0])
        chord = r[np.minimum(idx + half, idx[-1])] - r[np.maximum(idx - half, 0)]
        norm = np.maximum(np.linalg.norm(chord, axis=1, keepdims=True), 1e-9)
        parts.append(r)
        tangents.append(chord / norm)
    counts = [p.shape[0] for p in parts]
    return _Samples(
        xy_m=np.concatenate(parts) if parts else np.zeros((0, 2)),
        tangent=np.concatenate(tangents) if parts else np.zeros((0, 2)),
        track=np.repeat(np.arange(len(parts), dtype=np.int64), counts),
        index=np.concatenate([np.arange(n, dtype=np.int64) for n in counts])
        if parts
        else np.zeros(0, dtype=np.int64),
        count=np.repeat(np.asarray(counts, dtype=np.int64), counts),
    )


def _steps(length_m: float, config: ProposalConfig) -> int:
    return max(round(length_m / config.step_m), 1)


# --------------------------------------------------------------------------- together pairs


def _together_pairs(s: _Samples, config: ProposalConfig) -> tuple[IntArray, IntArray]:
    """(anchor, partner) global sample indices of two passes on one road, same direction.

    Both ends are taken from the anchor grid (every anchor_every-th sample): a pass within
    together_m still has an anchor there. Each anchor looks at its max_partners nearest
    anchors only, so that the cost grows with the kilometres driven, not with their square
    where a road is driven very often; a node needs a few parting pairs, not all of them.
    """
    anchors = np.flatnonzero(s.index % config.anchor_every == 0)
    tree = cKDTree(s.xy_m[anchors])
    cos_max = math.cos(math.radians(config.same_heading_deg))
    revisit = _steps(config.min_revisit_m, config)
    k = min(config.max_partners + 1, anchors.size)  # + 1: an anchor finds itself first
    out_a: list[IntArray] = []
    out_b: list[IntArray] = []
    chunk = 50_000  # bounds the (chunk, k) arrays
    for start in range(0, anchors.size, chunk):
        a_idx = anchors[start : start + chunk]
        dist, j = tree.query(s.xy_m[a_idx], k=k, distance_upper_bound=config.together_m, workers=-1)
        dist, j = np.asarray(dist).reshape(a_idx.size, k), np.asarray(j).reshape(a_idx.size, k)
        found = np.isfinite(dist)
        a = np.repeat(a_idx, k).reshape(a_idx.size, k)[found]
        b = anchors[j[found]]
        same_dir = np.einsum("ij,ij->i", s.tangent[a], s.tangent[b]) > cos_max
        other_pass = (s.track[a] != s.track[b]) | (np.abs(s.index[a] - s.index[b]) > revisit)
        ok = same_dir & other_pass
        out_a.append(a[ok])
        out_b.append(b[ok])
    if not out_a:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(out_a), np.concatenate(out_b)


def _gap_m(s: _Samples, a: IntArray, b: IntArray, shift: int, half_window: int) -> FloatArray:
    """Distance from anchor's sample `shift` along its pass to the partner's samples around
    `shift` along its own: (P,). Callers ensure every index stays inside its track."""
    offs = np.arange(-half_window, half_window + 1)
    out = np.empty(a.size, dtype=np.float64)
    chunk = 200_000  # (chunk, window, 2) temporaries stay in the tens of MB
    for start in range(0, a.size, chunk):
        sl = slice(start, start + chunk)
        pa = s.xy_m[a[sl] + shift]
        pb = s.xy_m[(b[sl] + shift)[:, None] + offs[None, :]]
        d2 = np.sum((pb - pa[:, None, :]) ** 2, axis=2)
        out[sl] = np.sqrt(np.min(d2, axis=1))
    return out


def _in_track(s: _Samples, g: IntArray, lo: int, hi: int) -> BoolArray:
    """Whether samples g + lo ... g + hi all lie in g's own track."""
    return np.asarray((s.index[g] + lo >= 0) & (s.index[g] + hi < s.count[g]))


# --------------------------------------------------------------------------- events


def _parted(
    s: _Samples,
    a: IntArray,
    b: IntArray,
    company: IntArray,
    direction: int,
    config: ProposalConfig,
) -> tuple[IntArray, IntArray]:
    """The pairs whose passes are apart_m apart at look_m, 1.5 and 2 look_m on (direction
    +1) or back (-1): they took different roads. A pass that drifts off a bend's bundle and
    comes back (GPS noise) fails the later checks."""
    look = _steps(config.look_m, config)
    w = _steps(config.window_m, config)
    checks = [(direction * k, max(w, k // 2)) for k in (look, (3 * look) // 2, 2 * look)]
    # The partner's window grows with the distance looked: two passes of one road drift
    # apart in arc length (lanes on bends, a hairpin cut by the smoother), which a fixed
    # window would take for parting.
    far_shift, far_w = checks[-1]
    lo, hi = min(0, far_shift), max(0, far_shift)
    ok = _in_track(s, a, lo, hi) & _in_track(s, b, lo - far_w, hi + far_w)
    a, b = a[ok], b[ok]
    for shift, half_window in checks:
        # Roads that part keep parting: the gap must grow with the distance looked (apart_m
        # at look_m, in proportion beyond). A pass that a GPS error carries 10-15 m off its
        # road for a while stays at about the same gap.
        apart = config.apart_m * abs(shift) / look
        # The gap at the window's centre bounds the window's minimum from above: a cheap
        # first cut that removes the many pairs still on one road.
        centre = np.linalg.norm(s.xy_m[a + shift] - s.xy_m[b + shift], axis=1)
        a, b = a[centre > apart], b[centre > apart]
        far = _gap_m(s, a, b, shift, half_window) > apart
        a, b = a[far], b[far]
    # On its new road the leaving pass must have company: a pass that a GPS error carries
    # off the bundle is alone there, while a road that was driven once only is no node the
    # map could fit anyway (issue 6 asks >= 3 traversals per segment).
    at = a + far_shift
    at -= s.index[at] % config.anchor_every  # company is counted on the anchor grid
    keep = company[at] >= config.min_company
    return a[keep], b[keep]


def _one_per_parting(
    s: _Samples, a: IntArray, b: IntArray, direction: int, config: ProposalConfig
) -> tuple[IntArray, IntArray]:
    """One pair per (anchor track, partner track, parting): the anchor farthest from it.

    Every anchor within look_m before a branch sees it; counting each once makes a node's
    support the number of pass pairs that part there, whatever the anchor spacing. The
    farthest anchor has the whole approach in its look range, so its baseline gap is taken
    where the two were still together.
    """
    if a.size == 0:
        return a, b
    ta, tb, ia = s.track[a], s.track[b], s.index[a]
    order = np.lexsort((ia, tb, ta))
    ta, tb, ia = ta[order], tb[order], ia[order]
    look = _steps(config.look_m, config)
    new = np.ones(order.size, dtype=bool)
    new[1:] = (ta[1:] != ta[:-1]) | (tb[1:] != tb[:-1]) | (ia[1:] - ia[:-1] > look)
    starts = np.flatnonzero(new)
    # Branches look ahead: the run's first anchor is farthest; merges look back: its last.
    pick = starts if direction > 0 else np.append(starts[1:], order.size) - 1
    return a[order[pick]], b[order[pick]]


@dataclass(frozen=True, eq=False)
class _Events:
    """Branch and merge points (E, 2), the two tracks of each (E, 2), and the axis lines of
    the roads either pass drives near its event: a point (L, 2), a unit normal (L, 2) and
    the event each line belongs to (L,)."""

    xy_m: FloatArray
    tracks: IntArray
    line_xy_m: FloatArray
    line_normal: FloatArray
    line_event: IntArray


def _straight(s: _Samples, config: ProposalConfig) -> BoolArray:
    """Samples whose pass turns less than straight_deg over straight_m either side: their
    tangent is their road's axis, not a turn's."""
    k = _steps(config.straight_m, config)
    g = np.arange(s.xy_m.shape[0])
    full = (s.index >= k) & (s.index + k < s.count)
    lo, hi = np.where(full, g - k, g), np.where(full, g + k, g)
    cos_min = math.cos(math.radians(config.straight_deg))
    return np.asarray(full & (np.einsum("ij,ij->i", s.tangent[lo], s.tangent[hi]) > cos_min))


def _shifted(s: _Samples, g: IntArray, off: IntArray) -> tuple[IntArray, BoolArray]:
    """Samples g + off (broadcast) and whether each lies in g's own track (else g)."""
    ok = (s.index[g] + off >= 0) & (s.index[g] + off < s.count[g])
    return np.where(ok, g + off, g), np.asarray(ok)


def _leg_lines(
    s: _Samples,
    straight: BoolArray,
    pa: IntArray,
    pb: IntArray,
    where: IntArray,
    direction: int,
    config: ProposalConfig,
) -> tuple[IntArray, IntArray]:
    """(sample, event) of the straight samples on the roads around each event: the anchor's
    pass on both sides of it, the partner's past it (before it, it is the anchor's road)."""
    ks = np.arange(_steps(config.leg_near_m, config), _steps(config.leg_far_m, config) + 1, 2)
    at = (where - pa) * direction
    ev = np.broadcast_to(np.arange(pa.size)[:, None], (pa.size, ks.size))
    out_g: list[IntArray] = []
    out_e: list[IntArray] = []
    for g0, off in (
        (where, direction * ks),
        (where, -direction * ks),
        (pb, direction * (at[:, None] + ks[None, :])),
    ):
        g, ok = _shifted(s, np.broadcast_to(g0[:, None], (pa.size, ks.size)), off)
        ok &= straight[g]
        out_g.append(g[ok])
        out_e.append(ev[ok])
    return np.concatenate(out_g), np.concatenate(out_e)


def _events(s: _Samples, config: ProposalConfig) -> _Events:
    """Branch and merge points, their tracks and the lines of their roads."""
    a, b = _together_pairs(s, config)
    company = np.bincount(a, minlength=s.xy_m.shape[0]).astype(np.int64)
    straight = _straight(s, config)
    points: list[FloatArray] = []
    tracks: list[IntArray] = []
    line_g: list[IntArray] = []
    line_e: list[IntArray] = []
    n_events = 0
    for direction in (1, -1):  # +1 along the passes: branches; -1 against them: merges
        pa, pb = _parted(s, a, b, company, direction, config)
        pa, pb = _one_per_parting(s, pa, pb, direction, config)
        if pa.size == 0:
            continue
        where = _parting_sample(s, pa, pb, direction, config)
        points.append(s.xy_m[where])
        tracks.append(np.stack((s.track[pa], s.track[pb]), axis=1))
        g, e = _leg_lines(s, straight, pa, pb, where, direction, config)
        line_g.append(g)
        line_e.append(e + n_events)
        n_events += pa.size
    if not points:
        z = np.zeros((0, 2))
        zi = np.zeros(0, dtype=np.int64)
        return _Events(z, np.zeros((0, 2), dtype=np.int64), z, z, zi)
    g = np.concatenate(line_g)
    t = s.tangent[g]
    return _Events(
        np.concatenate(points),
        np.concatenate(tracks),
        s.xy_m[g],
        np.stack((-t[:, 1], t[:, 0]), axis=1),
        np.concatenate(line_e).astype(np.int64),
    )


def _refine_centre(
    mode: FloatArray, line_xy_m: FloatArray, line_normal: FloatArray, config: ProposalConfig
) -> FloatArray:
    """The point nearest, in least squares, to the axes of the roads that a node's events'
    passes drive: where the roads meet, which is what a map's node is.

    The event mode sits where traffic parts: past the junction's centre on every road
    driven out of it (before it for merges), pulled towards the busiest turns. Each straight
    sample of the events' passes near them is a line (its point and tangent); both lanes of
    a two-way road average onto its axis. Lines passing more than axis_gate_m from the mode
    belong to another road, often a neighbouring junction's, and are left out; the gate is
    around the mode, not re-centred, so the estimate cannot creep to that junction. Along a
    road that runs straight through, only the crossing roads place the node, which the
    normal equations weigh by themselves; a prior at the mode (axis_prior_share of the
    lines' weight) holds a shallow fork, whose arms barely constrain it along the road.
    """
    off = np.einsum("ij,ij->i", mode[None, :] - line_xy_m, line_normal)
    use = np.abs(off) < config.axis_gate_m
    n, p = line_normal[use], line_xy_m[use]
    if n.shape[0] == 0:
        return mode
    a = np.einsum("ij,ik->jk", n, n)
    prior = max(config.axis_prior_min, config.axis_prior_share * float(np.trace(a)))
    b = np.einsum("ij,ik,ik->j", n, n, p) + prior * mode
    x = np.linalg.solve(a + prior * np.eye(2), b)
    shift = float(np.linalg.norm(x - mode))
    if shift > config.max_axis_shift_m:
        x = mode + (x - mode) * (config.max_axis_shift_m / shift)
    return np.asarray(x, dtype=np.float64)


def _parting_sample(
    s: _Samples, a: IntArray, b: IntArray, direction: int, config: ProposalConfig
) -> IntArray:
    """Global index, on the anchor's pass, after which its gap to the partner stays more
    than split_margin_m above the gap at the anchor (where the two were together).

    The last sample still within the margin, not the first one beyond it: at a shallow fork
    the gap creeps up through the noise for tens of metres before it takes off.
    """
    look = _steps(config.look_m, config)
    w = _steps(config.window_m, config)
    gaps = np.stack([_gap_m(s, a, b, direction * k, w) for k in range(look + 1)], axis=1)
    base = np.min(gaps[:, :2], axis=1, keepdims=True)
    within = gaps <= base + config.split_margin_m
    last = look - np.argmax(within[:, ::-1], axis=1)  # column 0 or 1 is always within
    return np.asarray(a + direction * np.minimum(last + 1, look), dtype=np.int64)


# --------------------------------------------------------------------------- clustering


def _mean_shift(points: FloatArray, config: ProposalConfig) -> FloatArray:
    """Modes (K, 2) of the points under a flat kernel, deterministic, sorted by x then y.

    Points are binned to 1 m first so that the cost follows the area covered, not the
    number of events; seeds are the occupied cells of a bandwidth/2 grid.
    """
    h = config.cluster_m
    cells, weight = np.unique(np.round(points), axis=0, return_counts=True)
    cells = cells.astype(np.float64)
    w = weight.astype(np.float64)
    tree = cKDTree(cells)
    seeds = np.unique(np.floor(points / (h / 2)), axis=0) * (h / 2) + h / 4
    for _ in range(config.mean_shift_iterations):
        m = cKDTree(seeds).sparse_distance_matrix(tree, h, output_type="ndarray")
        i, j = m["i"].astype(np.int64), m["j"].astype(np.int64)
        total = np.bincount(i, w[j], minlength=seeds.shape[0])
        has = total > 0
        new: FloatArray = np.stack(
            [np.bincount(i, w[j] * cells[j, c], minlength=seeds.shape[0]) for c in range(2)],
            axis=1,
        ).astype(np.float64)
        new[has] /= total[has, None]
        new[~has] = seeds[~has]
        moved = float(np.max(np.linalg.norm(new - seeds, axis=1)))
        seeds = new
        if moved < 1e-3:
            break
    return _fuse_modes(seeds, h / 2)


def _fuse_modes(modes: FloatArray, within_m: float, weight: FloatArray | None = None) -> FloatArray:
    """One mode per group of modes linked closer than within_m (their weighted mean),
    sorted by x then y."""
    n = modes.shape[0]
    w = np.ones(n) if weight is None else weight
    pairs = cKDTree(modes).query_pairs(within_m, output_type="ndarray")
    graph = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    total = np.bincount(label, w)
    fused = np.stack([np.bincount(label, w * modes[:, c]) / total for c in range(2)], axis=1)
    order = np.lexsort((fused[:, 1], fused[:, 0]))
    return np.asarray(fused[order], dtype=np.float64)


def _nodes_from_events(events: _Events, config: ProposalConfig) -> list[Intersection]:
    """Modes with enough support -> discs, ids p0, p1, ... in x-then-y order of the centres.

    Modes closer than merge_m are one node (their event-weighted mean): the small bandwidth
    keeps junctions ~15 m apart apart, but also splits one wide junction's events into
    several modes, and build_map would merge such overlapping discs anyway.
    """
    points, tracks = events.xy_m, events.tracks
    if points.shape[0] == 0:
        return []
    modes = _mean_shift(points, config)
    _, label = cKDTree(modes).query(points, distance_upper_bound=config.cluster_m)
    count = np.bincount(label[label < modes.shape[0]], minlength=modes.shape[0])
    keep = count > 0
    modes = _fuse_modes(modes[keep], config.merge_m, count[keep].astype(np.float64))
    dist, label = cKDTree(modes).query(points, distance_upper_bound=config.merge_m)
    nodes: list[Intersection] = []
    for k, centre in enumerate(modes):
        mine = label == k
        if int(mine.sum()) < config.min_events:
            continue
        if np.unique(tracks[mine]).size < config.min_tracks:
            continue
        lines = mine[events.line_event]
        centre = _refine_centre(centre, events.line_xy_m[lines], events.line_normal[lines], config)
        extent = float(np.quantile(dist[mine], config.extent_quantile))
        radius = float(
            np.clip(extent + config.gps_margin_m, config.min_radius_m, config.max_radius_m)
        )
        nodes.append(Intersection(f"p{len(nodes)}", float(centre[0]), float(centre[1]), radius))
    return nodes


# --------------------------------------------------------------------------- API


def propose_nodes(
    tracks_xy_m: Sequence[FloatArray],
    config: ProposalConfig = ProposalConfig(),
    build: MapBuildConfig | None = None,
    lines: Sequence[FloatArray] | None = None,
) -> list[Intersection]:
    """Dense smoothed tracks (each (N, 2), local frame, ~1 m apart) -> proposed nodes.

    `build` is the map build's configuration, whose pass alignment the realign rounds use
    (step 7 of the module comment). Deterministic for the same tracks and configs; ids "p0",
    "p1", ... follow the centres' x, then y. Overlapping discs are left as they are:
    NodeIndex.build merges them, as it does for admin-given nodes.
    """
    if config.source != "events" and lines is None:
        lines = track_skeleton(tracks_xy_m, config)
    if config.source == "skeleton":
        return _skeleton_nodes(lines or [], config)
    nodes = _event_nodes(tracks_xy_m, config, build)
    if config.source == "union":
        extra = _away_from(nodes, _skeleton_nodes(lines or [], config))
        nodes += [
            Intersection(f"p{len(nodes) + i}", n.x_m, n.y_m, n.radius_m)
            for i, n in enumerate(extra)
        ]
    return nodes


def _event_nodes(
    tracks_xy_m: Sequence[FloatArray], config: ProposalConfig, build: MapBuildConfig | None
) -> list[Intersection]:
    nodes = _propose_once(tracks_xy_m, config)
    for _ in range(config.realign_rounds):
        if not nodes:
            break
        base = build or MapBuildConfig()
        realign = replace(base, max_degree=max(config.realign_max_degree, base.min_degree))
        aligned, _ = align_passes(tracks_xy_m, NodeIndex.build(nodes), realign)
        nodes = _propose_once(aligned, config)
    return nodes


def track_skeleton(
    tracks_xy_m: Sequence[FloatArray], config: ProposalConfig = ProposalConfig()
) -> list[FloatArray]:
    """The tracks' density skeleton lines (ml.roadmap.skeleton); none without a track."""
    tracks = [np.asarray(t, dtype=np.float64).reshape(-1, 2) for t in tracks_xy_m]
    if not any(t.shape[0] >= 2 for t in tracks):
        return []
    return skeleton_lines_m(tracks, skeleton_config(config))


def skeleton_config(config: ProposalConfig) -> SkeletonConfig:
    """The skeleton the proposals and waypoints are read from."""
    return SkeletonConfig(
        min_traces=config.skeleton_min_traces, close_cells=config.skeleton_close_cells
    )


def _skeleton_nodes(lines: Sequence[FloatArray], config: ProposalConfig) -> list[Intersection]:
    """Junctions (>= 3 line ends) and dead ends (1) of the tracks' density skeleton
    (ml.roadmap.skeleton), as skeleton_radius_m discs, ids s0, s1, ... in x-then-y order.

    The skeleton counts where traces go, not where they part, so it also finds the junctions
    every pass drives straight through and the ends of roads driven to a stop: the map build
    only fits a road between two nodes, and without a node at its end a dead end is never
    drawn. Two ends (one line going on) are no node.
    """
    xy, degree = line_ends(list(lines), config.skeleton_join_m)
    return _discs(xy[degree != 2], config.skeleton_radius_m, "s")


def _discs(xy: FloatArray, radius_m: float, prefix: str) -> list[Intersection]:
    order = np.lexsort((xy[:, 1], xy[:, 0]))
    return [
        Intersection(f"{prefix}{i}", float(xy[k, 0]), float(xy[k, 1]), radius_m)
        for i, k in enumerate(order)
    ]


def waypoints(
    lines: Sequence[FloatArray],
    nodes: Sequence[Intersection],
    split_m: float,
    radius_m: float,
    join_m: float = 6.0,
) -> list[Intersection]:
    """Degree-2 nodes w0, w1, ... along the skeleton's roads (its lines joined where two
    meet, join_m), splitting each into equal parts no longer than split_m, except where a disc
    would overlap one of `nodes`.

    A segment is fitted from the passes that cross both of its nodes' rims, so a road longer
    than the trips driving it is never drawn between its junctions alone (a trip that starts
    and ends between two nodes adds nothing). Nodes every split_m along it give those trips
    complete passes of the parts they drive; they add no junction, only straight-on turns.
    """
    if split_m <= 0 or not lines:
        return []
    roads = joined_lines(lines, join_m)  # a road runs on through a place two lines meet
    xy = np.concatenate([_along(np.asarray(road), split_m) for road in roads])
    kept = _away_from(list(nodes), _discs(xy, radius_m, "w"))
    # Numbered afresh past any node id of that form, so that no id is taken twice.
    taken = {n.node_id for n in nodes}
    ids = (f"w{k}" for k in itertools.count() if f"w{k}" not in taken)
    return [Intersection(next(ids), w.x_m, w.y_m, w.radius_m) for w in kept]


def _along(line: FloatArray, split_m: float) -> FloatArray:
    """Points splitting the polyline into equal parts no longer than split_m (ends excluded)."""
    s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))))
    parts = math.ceil(s[-1] / split_m)
    q = np.linspace(0.0, s[-1], parts + 1)[1:-1]
    return np.stack([np.interp(q, s, line[:, c]) for c in range(2)], axis=1).reshape(-1, 2)


def _away_from(nodes: list[Intersection], extra: list[Intersection]) -> list[Intersection]:
    """The extra discs that overlap none of the nodes' discs."""
    if not nodes:
        return extra
    centres = np.array([[n.x_m, n.y_m] for n in nodes])
    radii = np.array([n.radius_m for n in nodes])
    return [
        e
        for e in extra
        if np.all(np.hypot(centres[:, 0] - e.x_m, centres[:, 1] - e.y_m) > radii + e.radius_m)
    ]


def _propose_once(tracks_xy_m: Sequence[FloatArray], config: ProposalConfig) -> list[Intersection]:
    s = _samples(tracks_xy_m, config)
    if s.xy_m.shape[0] == 0:
        return []
    return _nodes_from_events(_events(s, config), config)


def match_node_ids(
    previous: Sequence[Intersection],
    proposed: Sequence[Intersection],
    max_dist_m: float = 15.0,
) -> list[Intersection]:
    """Proposed nodes with ids carried over from the previous build, so ids stay stable.

    One-to-one (a minimum total distance assignment, Hungarian method) between previous and
    proposed centres closer than max_dist_m: each matched proposal takes its previous node's
    id. The rest get fresh ids "p<k>" that no previous node uses, in the proposals' order.
    Returned in the proposals' order.
    """
    if not (math.isfinite(max_dist_m) and max_dist_m > 0):
        raise ValueError("max_dist_m must be finite and > 0")
    ids: list[str | None] = [None] * len(proposed)
    if previous and proposed:
        a = np.array([[n.x_m, n.y_m] for n in previous], dtype=np.float64)
        b = np.array([[n.x_m, n.y_m] for n in proposed], dtype=np.float64)
        dist = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
        # Pairs beyond max_dist_m must never be chosen: a cost above any feasible total.
        big = max_dist_m * (len(previous) + len(proposed) + 1)
        rows, cols = linear_sum_assignment(np.where(dist <= max_dist_m, dist, big))
        for r, c in zip(rows, cols, strict=True):
            if dist[r, c] <= max_dist_m:
                ids[c] = previous[r].node_id
    taken = {n.node_id for n in previous}
    fresh = 0
    out: list[Intersection] = []
    for node, node_id in zip(proposed, ids, strict=True):
        if node_id is None:
            while f"p{fresh}" in taken:
                fresh += 1
            node_id = f"p{fresh}"
            taken.add(node_id)
        out.append(Intersection(node_id, node.x_m, node.y_m, node.radius_m))
    return out
