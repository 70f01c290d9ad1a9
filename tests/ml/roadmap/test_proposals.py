"""Proposed nodes (ml.roadmap.proposals) on synthetic tracks with GPS-like correlated errors."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from ml.roadmap.align import align_passes, build_map
from ml.roadmap.fit import MapBuildConfig
from ml.roadmap.graph import Intersection, NodeIndex
from ml.roadmap.proposals import (
    ProposalConfig,
    match_node_ids,
    propose_nodes,
    track_skeleton,
    waypoints,
)
from ml.roadmap.skeleton import line_ends
from tests.ml.roadmap.crossroads import ROUTES, drive, nodes

# The branch-and-merge proposer (source "events"); the default is the skeleton's.
EVENTS = ProposalConfig(source="events")
GPS_SIGMA_M = 2.0  # smoothed phone GPS: ~2-3 m off the lane, slowly varying


def _gps_error(n: int, rng: np.random.Generator, sigma_m: float = GPS_SIGMA_M) -> np.ndarray:
    """(n, 2) error correlated over ~30 samples (15 m at 0.5 m spacing), std sigma_m."""
    k = np.exp(-0.5 * (np.arange(-60, 61) / 20.0) ** 2)
    white = rng.normal(0.0, 1.0, (n + k.size - 1, 2))
    err = np.stack([np.convolve(white[:, c], k, mode="valid") for c in range(2)], axis=1)
    return np.asarray(err / err.std(axis=0) * sigma_m)


def _noisy_crossroads(seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    tracks = []
    for route in ROUTES:
        xy = drive(route, rng, noise_m=0.0)
        tracks.append(xy + _gps_error(xy.shape[0], rng))
    return tracks


def _winding_road(reverse: bool, rng: np.random.Generator) -> np.ndarray:
    """A 700 m road: a 90 deg bend (radius 30 m), an S-bend and a hairpin (radius 12 m),
    right lane, GPS error of 3 m."""
    s = np.arange(0.0, 700.0, 0.5)
    heading = np.clip((s - 200.0) / 30.0, 0.0, math.pi / 2)
    heading += 0.6 * np.exp(-0.5 * ((s - 350.0) / 25.0) ** 2)
    heading += np.clip((s - 500.0) / 12.0, 0.0, math.pi)
    xy = np.cumsum(np.stack((np.cos(heading), np.sin(heading)), axis=1) * 0.5, axis=0)
    if reverse:
        xy = xy[::-1]
    d = np.gradient(xy, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lane = 1.5 * np.stack((d[:, 1], -d[:, 0]), axis=1)
    return np.asarray(xy + lane + _gps_error(xy.shape[0], rng, sigma_m=3.0))


@pytest.fixture(scope="module")
def crossroads_tracks() -> list[np.ndarray]:
    return _noisy_crossroads(1)


@pytest.fixture(scope="module")
def proposed(crossroads_tracks: list[np.ndarray]) -> list[Intersection]:
    return propose_nodes(crossroads_tracks, EVENTS)


def test_crossroads_gives_one_node_at_the_centre(proposed: list[Intersection]) -> None:
    # The arm ends are track ends (every trace starts or stops there): no node.
    assert len(proposed) == 1
    centre = proposed[0]
    assert math.hypot(centre.x_m, centre.y_m) < 5.0
    assert 10.0 <= centre.radius_m <= 25.0
    assert centre.node_id == "p0"


def test_crossroads_found_from_clean_tracks_too(tracks: list[np.ndarray]) -> None:
    out = propose_nodes(tracks, EVENTS)
    assert len(out) == 1
    assert math.hypot(out[0].x_m, out[0].y_m) < 5.0


def test_two_junctions_are_told_apart() -> None:
    # From the west: turn north at C, or go on 120 m east to a second junction and turn
    # north or south there, or go straight on: two nodes, one at each.
    rng = np.random.default_rng(3)
    east = np.array([120.0, 0.0])
    ways = [
        [(-200.0, -1.5), (1.5, -1.5), (1.5, 200.0)],
        [(-200.0, -1.5), (121.5, -1.5), (121.5, 200.0)],
        [(-200.0, -1.5), (118.5, -1.5), (118.5, -200.0)],
        [(-200.0, -1.5), (400.0, -1.5)],
    ]
    tracks = []
    for _ in range(4):
        for way in ways:
            dense = _polyline(np.array(way), 0.5)
            tracks.append(dense + _gps_error(dense.shape[0], rng))
    out = propose_nodes(tracks, EVENTS)
    centres = np.array([[n.x_m, n.y_m] for n in out])
    assert len(out) == 2, centres
    assert np.linalg.norm(centres[0]) < 6.0
    assert np.linalg.norm(centres[1] - east) < 6.0


def _offset_two_junction_tracks(
    rng: np.random.Generator, start_x_m: float, second_x_m: float, leg_m: float, end_x_m: float
) -> list[np.ndarray]:
    """Eastbound passes from start_x_m: turning north at x = 0, north or south at second_x_m
    (legs leg_m long), or straight on to end_x_m; five of each, each pass off by its own GPS
    error plus a constant offset (sigma 3 m per axis)."""
    ways = [
        [(start_x_m, -1.5), (1.5, -1.5), (1.5, leg_m)],
        [(start_x_m, -1.5), (second_x_m + 1.5, -1.5), (second_x_m + 1.5, leg_m)],
        [(start_x_m, -1.5), (second_x_m - 1.5, -1.5), (second_x_m - 1.5, -leg_m)],
        [(start_x_m, -1.5), (end_x_m, -1.5)],
    ]
    tracks = []
    for _ in range(5):
        for way in ways:
            dense = _polyline(np.array(way), 0.5)
            tracks.append(dense + _gps_error(dense.shape[0], rng) + rng.normal(0.0, 3.0, 2))
    return tracks


def test_realign_round_proposes_again_on_aligned_passes() -> None:
    # The two junctions of the test above, each pass also off by a slow error of its own
    # (constant over its 600 m, sigma 3 m per axis): the realign round aligns the passes
    # to the roads between the first proposals and proposes again on them. (Its gain is
    # measured on the drive world, bench/map_nodes.py; here it must keep the two nodes.)
    tracks = _offset_two_junction_tracks(np.random.default_rng(3), -200.0, 120.0, 200.0, 400.0)
    once = dataclasses.replace(EVENTS, realign_rounds=0)
    first = propose_nodes(tracks, once)
    realign = MapBuildConfig(max_degree=EVENTS.realign_max_degree)
    aligned, _ = align_passes(tracks, NodeIndex.build(first), realign)
    out = propose_nodes(tracks, EVENTS)
    assert out == propose_nodes(aligned, once)
    assert [n.node_id for n in out] == ["p0", "p1"]
    centres = np.array([[n.x_m, n.y_m] for n in out])
    assert np.linalg.norm(centres[0]) < 6.0
    assert np.linalg.norm(centres[1] - [120.0, 0.0]) < 6.0
    # Without alignment (align_iterations 0) the round changes nothing.
    still = propose_nodes(tracks, EVENTS, MapBuildConfig(align_iterations=0))
    assert still == first


def _polyline(corners: np.ndarray, step_m: float) -> np.ndarray:
    """Dense points along the corners, rounded like a car's turn (Gaussian of 4 m)."""
    parts = []
    for a, b in itertools.pairwise(corners):
        n = max(int(np.linalg.norm(b - a) / step_m), 1)
        parts.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    xy = np.concatenate([*parts, corners[-1:]])
    half = int(12.0 / step_m)
    k = np.exp(-0.5 * (np.arange(-half, half + 1) * step_m / 4.0) ** 2)
    pad = np.pad(xy, ((half, half), (0, 0)), mode="edge")
    return np.stack([np.convolve(pad[:, c], k / k.sum(), mode="valid") for c in range(2)], axis=1)


def _t_junction_tracks(seed: int) -> list[np.ndarray]:
    """A T at the origin: a two-way road west-east, a stem north; the traffic turns
    between west and north, or goes straight on. Right-hand lanes 1.5 m off the axes."""
    rng = np.random.default_rng(seed)
    lane = 1.5
    ways = [
        ([(-200.0, -lane), (200.0, -lane)], 5),
        ([(200.0, lane), (-200.0, lane)], 5),
        ([(-200.0, -lane), (-lane, -lane), (-lane, 200.0)], 6),
        ([(lane, 200.0), (lane, lane), (-200.0, lane)], 6),
    ]
    tracks = []
    for way, n in ways:
        for _ in range(n):
            dense = _polyline(np.array(way), 0.5)
            tracks.append(dense + _gps_error(dense.shape[0], rng))
    return tracks


def test_realign_round_fits_with_its_own_degree_cap() -> None:
    # Two junctions 420 m apart (the road between them would get degree 24 from its length):
    # the realign round aligns the passes with ProposalConfig.realign_max_degree, whatever
    # the map build's cap (a higher one moved the drive world's proposals, ProposalConfig).
    tracks = _offset_two_junction_tracks(np.random.default_rng(4), -100.0, 420.0, 150.0, 520.0)
    once = dataclasses.replace(EVENTS, realign_rounds=0)
    first = NodeIndex.build(propose_nodes(tracks, once))
    assert len(first.nodes) == 2
    low, _ = align_passes(tracks, first, MapBuildConfig(max_degree=16))
    high, _ = align_passes(tracks, first, MapBuildConfig(max_degree=24))
    assert max(float(np.abs(a - b).max()) for a, b in zip(low, high, strict=True)) > 0.01
    for build in (MapBuildConfig(max_degree=16), MapBuildConfig(max_degree=24)):
        assert propose_nodes(tracks, EVENTS, build) == propose_nodes(low, once)
    with pytest.raises(ValueError):
        ProposalConfig(realign_max_degree=2)


def test_centre_is_where_the_road_axes_meet() -> None:
    # Where the traffic parts is a few metres up the stem (the turns cut the corner); the
    # axes of the through road and of the stem meet at the origin.
    unrefined = dataclasses.replace(EVENTS, max_axis_shift_m=0.0)
    refined_m, mode_m = [], []
    for seed in range(4):
        tracks = _t_junction_tracks(seed)
        [node] = propose_nodes(tracks, EVENTS)
        [mode] = propose_nodes(tracks, unrefined)
        refined_m.append(math.hypot(node.x_m, node.y_m))
        mode_m.append(math.hypot(mode.x_m, mode.y_m))
    assert max(refined_m) < 2.5, refined_m
    assert np.mean(refined_m) < np.mean(mode_m) - 1.0, (refined_m, mode_m)


def test_curved_road_without_junctions_gives_no_node() -> None:
    rng = np.random.default_rng(2)
    tracks = [_winding_road(reverse=i % 2 == 1, rng=rng) for i in range(24)]
    assert propose_nodes(tracks, EVENTS) == []


def test_dead_end_with_u_turns_gives_no_node() -> None:
    # Everybody drives to the end of a cul-de-sac and back: no traces part there.
    rng = np.random.default_rng(4)
    theta = np.linspace(0.0, math.pi, 10)
    turn = np.stack((300.0 + 1.5 * np.sin(theta), -1.5 * np.cos(theta)), axis=1)
    there = _polyline(np.array([[0.0, -1.5], [300.0, -1.5]]), 0.5)
    back = _polyline(np.array([[300.0, 1.5], [0.0, 1.5]]), 0.5)
    xy = np.concatenate((there, turn, back))
    tracks = [xy + _gps_error(xy.shape[0], rng) for _ in range(12)]
    assert propose_nodes(tracks, EVENTS) == []


def test_deterministic_and_order_free_ids(crossroads_tracks: list[np.ndarray]) -> None:
    a = propose_nodes(crossroads_tracks, EVENTS)
    b = propose_nodes(list(crossroads_tracks), EVENTS)
    assert a == b


def test_proposed_nodes_build_a_map(
    crossroads_tracks: list[np.ndarray], proposed: list[Intersection]
) -> None:
    # The proposed centre disc buckets the crossroads' turns like the admin-given one does.
    truth = build_map(crossroads_tracks, NodeIndex.build(nodes()), MapBuildConfig())
    ends = [n for n in nodes() if n.node_id != "C"]
    mine = build_map(crossroads_tracks, NodeIndex.build([*proposed, *ends]), MapBuildConfig())
    assert len(mine.turns()) == len(truth.turns())
    assert len(mine.roads()) == len(truth.roads())


def test_config_validates() -> None:
    with pytest.raises(ValueError):
        ProposalConfig(apart_m=5.0, together_m=6.0)
    with pytest.raises(ValueError):
        ProposalConfig(step_m=0.0)
    with pytest.raises(ValueError):
        ProposalConfig(min_radius_m=30.0, max_radius_m=25.0)
    with pytest.raises(ValueError):
        ProposalConfig(leg_near_m=20.0, leg_far_m=15.0)
    with pytest.raises(ValueError):
        ProposalConfig(axis_prior_share=0.0)
    with pytest.raises(ValueError):
        ProposalConfig(realign_rounds=-1)
    with pytest.raises(ValueError, match="source"):
        ProposalConfig(source="kde")
    with pytest.raises(ValueError, match="skeleton_min_traces"):
        ProposalConfig(skeleton_min_traces=0)
    assert dataclasses.replace(EVENTS, cluster_m=9.0).cluster_m == 9.0


def test_empty_and_short_tracks() -> None:
    assert propose_nodes([], EVENTS) == []
    assert propose_nodes([np.zeros((1, 2)), np.array([[0.0, 0.0], [5.0, 0.0]])], EVENTS) == []
    for source in ("skeleton", "union"):
        config = ProposalConfig(source=source)
        assert propose_nodes([], config) == []
        assert propose_nodes([np.zeros((1, 2)), np.array([[0.0, 0.0], [5.0, 0.0]])], config) == []


# --------------------------------------------------------------------------- id matching


def _disc(node_id: str, x: float, y: float) -> Intersection:
    return Intersection(node_id, x, y, 12.0)


def test_ids_follow_their_nodes_across_rebuilds() -> None:
    previous = [_disc("C", 0.0, 0.0), _disc("p0", 300.0, 0.0), _disc("x", 0.0, 300.0)]
    proposed = [
        _disc("p0", 4.0, -3.0),  # C moved 5 m
        _disc("p1", 0.0, 305.0),  # x moved 5 m
        _disc("p2", 600.0, 0.0),  # new
        _disc("p3", 302.0, 1.0),  # p0 moved 2 m
    ]
    out = match_node_ids(previous, proposed)
    assert [n.node_id for n in out] == ["C", "x", "p1", "p0"]
    assert [(n.x_m, n.y_m) for n in out] == [(n.x_m, n.y_m) for n in proposed]
    assert len({n.node_id for n in out}) == len(out)


def test_matching_is_one_to_one_and_bounded() -> None:
    previous = [_disc("a", 0.0, 0.0)]
    # Two proposals near "a": the nearer takes its id; one 20 m off is not "a" at all.
    out = match_node_ids(previous, [_disc("p0", 6.0, 0.0), _disc("p1", 2.0, 0.0)])
    assert [n.node_id for n in out] == ["p0", "a"]
    out = match_node_ids(previous, [_disc("p0", 20.0, 0.0)], max_dist_m=15.0)
    assert [n.node_id for n in out] == ["p0"]
    assert match_node_ids([], [_disc("p0", 1.0, 1.0)])[0].node_id == "p0"
    with pytest.raises(ValueError):
        match_node_ids(previous, [], max_dist_m=0.0)


def test_fresh_ids_skip_previous_ones() -> None:
    previous = [_disc("p0", 0.0, 0.0), _disc("p1", 100.0, 0.0)]
    out = match_node_ids(previous, [_disc("q", 500.0, 0.0), _disc("r", 700.0, 0.0)])
    assert [n.node_id for n in out] == ["p2", "p3"]


def test_rebuild_on_shifted_tracks_keeps_ids(crossroads_tracks: list[np.ndarray]) -> None:
    first = propose_nodes(crossroads_tracks, EVENTS)
    moved = [t + np.array([3.0, -2.0]) for t in crossroads_tracks]
    second = match_node_ids(first, propose_nodes(moved, EVENTS))
    assert [n.node_id for n in second] == [n.node_id for n in first]


# --------------------------------------------------------------------------- skeleton nodes


def test_line_ends_joins_a_junction_and_keeps_ends_apart() -> None:
    # Three lines whose ends near the origin lie a cell or two apart, as thinning leaves them.
    lines = [
        np.array([[-100.0, 0.0], [-1.0, 0.0]]),
        np.array([[1.0, 0.5], [100.0, 0.0]]),
        np.array([[0.0, 2.0], [0.0, 100.0]]),
    ]
    xy, count = line_ends(lines, join_m=6.0)
    assert sorted(count.tolist()) == [1, 1, 1, 3]
    junction = xy[count == 3][0]
    assert np.hypot(*junction) < 1.5
    far = xy[count == 1]
    assert np.all(np.hypot(far[:, 0], far[:, 1]) > 99.0)


def test_skeleton_source_finds_the_junction_and_the_road_ends() -> None:
    out = propose_nodes(_t_junction_tracks(3), ProposalConfig(source="skeleton"))
    xy = np.array([[n.x_m, n.y_m] for n in out])
    # The T's centre and its three ends (west, east, north), nothing else.
    expected = np.array([[0.0, 0.0], [-200.0, 0.0], [200.0, 0.0], [0.0, 200.0]])
    dist = np.linalg.norm(xy[:, None, :] - expected[None, :, :], axis=2)
    assert len(out) == 4
    assert np.all(dist.min(axis=0) < 12.0), dist.min(axis=0)
    assert all(n.radius_m == ProposalConfig().skeleton_radius_m for n in out)


def test_waypoints_split_long_roads_away_from_the_nodes() -> None:
    tracks = _t_junction_tracks(3)
    nodes_ = propose_nodes(tracks, ProposalConfig(source="skeleton"))
    out = waypoints(track_skeleton(tracks), nodes_, split_m=60.0, radius_m=15.0)
    assert [w.node_id for w in out] == [f"w{i}" for i in range(len(out))]
    xy = np.array([[n.x_m, n.y_m] for n in out])
    on_stem = np.sort(xy[np.abs(xy[:, 0]) < 10.0, 1])
    # The 200 m stem in 4 parts of 50 m: three waypoints between the junction and its end.
    assert on_stem.size == 3
    assert np.allclose(np.diff(on_stem), 50.0, atol=8.0)
    for w in out:  # none overlaps a node's disc
        assert all(
            math.hypot(w.x_m - n.x_m, w.y_m - n.y_m) > w.radius_m + n.radius_m for n in nodes_
        )
    assert waypoints(track_skeleton(tracks), nodes_, split_m=0.0, radius_m=15.0) == []
    # An admin's node may be called w0: the waypoints' ids never repeat one.
    far = Intersection("w0", 5000.0, 5000.0, 10.0)
    again = waypoints(track_skeleton(tracks), [*nodes_, far], split_m=60.0, radius_m=15.0)
    assert [w.node_id for w in again] == [f"w{i}" for i in range(1, len(out) + 1)]


def test_union_adds_only_skeleton_nodes_away_from_the_event_nodes() -> None:
    tracks = _t_junction_tracks(3)
    events = propose_nodes(tracks, EVENTS)
    union = propose_nodes(tracks, ProposalConfig(source="union"))
    assert union[: len(events)] == events
    added = union[len(events) :]
    assert len(added) == 3  # the three road ends; the junction is the events' node
    for a in added:
        assert all(
            math.hypot(a.x_m - e.x_m, a.y_m - e.y_m) > a.radius_m + e.radius_m for e in events
        )


def _short_trips(seed: int, trip_m: float) -> list[np.ndarray]:
    """One 1 km two-way straight road driven by trips of trip_m starting anywhere on it."""
    rng = np.random.default_rng(seed)
    tracks = []
    for k in range(60):
        start = rng.uniform(0.0, 1000.0 - trip_m)
        s = np.arange(start, start + trip_m, 0.5)
        lane = -1.5 if k % 2 == 0 else 1.5
        xy = np.stack((s, np.full_like(s, lane)), axis=1)
        xy = xy if k % 2 == 0 else xy[::-1]
        tracks.append(xy + _gps_error(xy.shape[0], rng))
    return tracks


def test_waypoints_map_a_road_longer_than_every_trip() -> None:
    # A segment is fitted from passes that cross both of its nodes' rims; with nodes only at
    # the road's ends, no 300 m trip ever completes the 1 km road.
    tracks = _short_trips(5, trip_m=300.0)
    nodes_ = propose_nodes(tracks, ProposalConfig(source="skeleton"))
    lines = track_skeleton(tracks)
    built = {}
    for split in (0.0, 100.0):
        between = waypoints(lines, nodes_, split_m=split, radius_m=15.0)
        road_map = build_map(tracks, NodeIndex.build([*nodes_, *between]), MapBuildConfig())
        # Roads and the straight-on turns through the nodes between them: the drawn length.
        built[split] = sum(seg.length_m for seg in road_map.segments.values())
    assert built[0.0] < 100.0
    assert built[100.0] > 2 * 800.0  # both directions, most of the kilometre


def test_segment_between_all_but_touching_discs_is_fitted() -> None:
    # Two discs 1 m apart, driven through: the one road between them, ~1 m long and with no
    # neighbour segment, has fewer 1 m samples than a cubic has coefficients.
    rng = np.random.default_rng(2)
    tracks = []
    for _ in range(6):
        xy = np.stack((np.arange(-50.0, 50.0, 0.5), np.zeros(200)), axis=1)
        tracks.append(xy + rng.normal(0.0, 0.2, xy.shape))
    discs = [Intersection("a", -10.5, 0.0, 10.0), Intersection("b", 10.5, 0.0, 10.0)]
    road_map = build_map(tracks, NodeIndex.build(discs), MapBuildConfig())
    (road,) = road_map.roads()
    assert road_map.segments[road].length_m < 3.0


def test_waypoints_split_a_road_made_of_several_lines() -> None:
    # Two 100 m lines meeting at a joint (a pruned spur's junction): one 200 m road between
    # its end nodes, so split at 150 m it gets one waypoint, halfway.
    lines = [np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[101.0, 0.0], [200.0, 0.0]])]
    ends = [Intersection("a", 0.0, 0.0, 15.0), Intersection("b", 200.0, 0.0, 15.0)]
    [w] = waypoints(lines, ends, split_m=150.0, radius_m=15.0)
    assert abs(w.x_m - 100.0) < 2.0 and abs(w.y_m) < 1e-9
