from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from ml.geo import LocalFrame
from ml.roadmap.align import build_map, join_stats, pin_joins
from ml.roadmap.evidence import EvidenceConfig
from ml.roadmap.export import centreline_geojson, centreline_lines_m
from ml.roadmap.fit import MapBuildConfig, bucket_tracks, fit_initial, refit_with_neighbours
from ml.roadmap.graph import Intersection, NodeIndex, RoadId, TurnId, merge_intersections
from ml.roadmap.map import RoadMap
from ml.roadmap.project import MapProjector, ProjectConfig
from ml.roadmap.routing import NoRouteError, RouteConfig, plan_route, routing_graph
from tests.ml.roadmap.crossroads import LANE_M, nodes

W_C, C_E, C_N = RoadId("W", "C"), RoadId("C", "E"), RoadId("C", "N")


# --------------------------------------------------------------------------- nodes


def test_merge_overlapping_discs_is_transitive_and_order_free() -> None:
    discs = [
        Intersection("b", 0.0, 0.0, 5.0),
        Intersection("a", 8.0, 0.0, 5.0),
        Intersection("c", 16.0, 0.0, 5.0),
        Intersection("z", 100.0, 0.0, 5.0),
    ]
    merged = merge_intersections(discs)
    assert [n.node_id for n in merged] == ["a", "z"]
    assert merged == merge_intersections(discs[::-1])
    big = merged[0]
    for d in discs[:3]:  # the merged disc contains every member disc
        assert math.hypot(d.x_m - big.x_m, d.y_m - big.y_m) + d.radius_m <= big.radius_m + 1e-9


@pytest.mark.parametrize("bad", [("", 0, 0, 5), ("n", math.nan, 0, 5), ("n", 0, 0, 0)])
def test_intersection_validates(bad: tuple[str, float, float, float]) -> None:
    with pytest.raises(ValueError):
        Intersection(*bad)


def test_node_membership() -> None:
    idx = NodeIndex.build(nodes())
    member = idx.membership(np.array([[0.0, 0.0], [50.0, 0.0], [199.0, 0.0]]))
    assert [idx.ids()[k] if k >= 0 else None for k in member] == ["C", None, "E"]


def test_nearest_rims_match_the_full_distance_table() -> None:
    # Many nodes (more than the tree's candidates) and very unequal radii: the nearest rim is
    # often not the nearest centre's, which is what the exactness check must catch.
    rng = np.random.default_rng(5)
    centres = rng.uniform(-2000.0, 2000.0, (300, 2))
    # A few 400 m discs: near their rims (4278 of these points) the nearest rims are not
    # among the nearest centres the tree returns, and only the exactness check finds them.
    big, wide = rng.random(300) < 0.03, rng.random(300) < 0.1
    radii = np.select([big, wide], [400.0, 90.0], rng.uniform(8.0, 20.0, 300))
    discs = [
        Intersection(f"n{i}", x, y, r)
        for i, ((x, y), r) in enumerate(zip(centres, radii, strict=True))
    ]
    idx = NodeIndex(tuple(discs))
    points = rng.uniform(-2500.0, 2500.0, (20000, 2))
    table = np.linalg.norm(points[:, None] - centres[None], axis=2) - radii
    want = np.argsort(table, axis=1, kind="stable")[:, :3]
    got_idx, got_gap = idx.nearest_rims(points, 3)
    np.testing.assert_array_equal(got_idx, want)
    np.testing.assert_allclose(got_gap, np.take_along_axis(table, want, 1), atol=1e-9)
    k, depth = idx.signed_depth_m(points)
    np.testing.assert_array_equal(k, want[:, 0])
    np.testing.assert_allclose(depth, table[np.arange(len(points)), want[:, 0]], atol=1e-9)
    assert idx.nearest_rims(points[:0], 3)[0].shape == (0, 3)
    two = NodeIndex(idx.nodes[:2])  # fewer nodes than asked for: all of them
    assert two.nearest_rims(points[:5], 3)[0].shape == (5, 2)
    # The grid query bucketing uses: inside, and every rim within a reach, as the table says.
    member = idx.membership(points)
    np.testing.assert_array_equal(member, np.where(depth < 0, want[:, 0], -1))
    near, gap = idx.rims_within(points, 5.0)
    for i in range(0, len(points), 37):
        close = np.flatnonzero(table[i] < 5.0)
        np.testing.assert_array_equal(near[i][near[i] >= 0], close[np.argsort(table[i, close])])
        np.testing.assert_allclose(gap[i][near[i] >= 0], np.sort(table[i, close]), atol=1e-9)
    assert (idx.rims_within(points, 5.0)[0] >= 0).sum() == (table < 5.0).sum()
    far = np.array([[1e7, 1e7], [-1e7, 0.0], [np.nan, 0.0]])
    assert (idx.membership(far) == -1).all()


# --------------------------------------------------------------------------- buckets


def test_a_pass_grazing_a_third_node_gets_no_road() -> None:
    # A and B joined by straight passes at y = 0, -6 and 20 m; node G sits beside the road:
    # its rim is 4 m from the first pass (within graze_m = 5), 10 m from the second, 2 m
    # from the third (on the other side). Only the second is a road A -> B.
    ends = [Intersection("A", 0.0, 0.0, 25.0), Intersection("B", 200.0, 0.0, 25.0)]
    nodes_ab = NodeIndex.build([*ends, Intersection("G", 100.0, 11.0, 7.0)])
    x = np.arange(-30.0, 230.0, 0.5)
    passes = [np.stack((x, np.full_like(x, y)), axis=1) for y in (0.0, -6.0, 20.0)]
    b = bucket_tracks(passes, nodes_ab, MapBuildConfig(graze_m=5.0))
    assert [len(seq) for seq in b.sequences] == [0, 1, 0]
    assert b.sequences[1] == [RoadId("A", "B")]
    # With no grazing margin all three are roads (two of them variants apart).
    loose = bucket_tracks(passes, nodes_ab, MapBuildConfig(graze_m=0.0))
    assert [len(seq) for seq in loose.sequences] == [1, 1, 1]


def test_buckets_hold_paper_segments(tracks: list[np.ndarray], config: MapBuildConfig) -> None:
    b = bucket_tracks(tracks, NodeIndex.build(nodes()), config)
    assert b.sequences[0] == [W_C, TurnId(W_C, C_E), C_E]
    assert TurnId(RoadId("E", "C"), RoadId("C", "E")) in b.by_segment  # the U-turn
    for t in b.by_segment[W_C]:
        assert t.d_m[0] == 0.0 and np.all(np.diff(t.d_m) > 0)
        # Starts on the rim of W, ends on the rim of C.
        assert np.hypot(*(t.xy_m[0] - [-200.0, 0.0])) == pytest.approx(10.0, abs=0.05)
        assert np.hypot(*t.xy_m[-1]) == pytest.approx(12.0, abs=0.05)
    # Partial pieces (before the first rim, after the last) are dropped: 3 per track.
    assert all(len(s) == 3 for s in b.sequences)


# --------------------------------------------------------------------------- fits


def test_fit_follows_the_lane_with_modest_degree(road_map: RoadMap) -> None:
    seg = road_map.segments[W_C]
    d, xy = road_map.samples(W_C)
    assert np.allclose(np.diff(d), d[1] - d[0]) and d[1] - d[0] <= 1.0
    # Right lane of an eastbound road: y = -LANE_M.
    assert np.max(np.abs(xy[:, 1] + LANE_M)) < 0.3
    assert seg.degree < seg.n_samples / 5
    turn = road_map.segments[TurnId(W_C, C_E)]
    assert turn.degree < seg.degree  # shorter segment, lower degree


def test_refit_closes_joins_and_pinning_makes_them_exact(
    tracks: list[np.ndarray], config: MapBuildConfig
) -> None:
    b = bucket_tracks(tracks, NodeIndex.build(nodes()), config)
    initial = fit_initial(b, config)
    refit = refit_with_neighbours(initial, config)
    pinned = pin_joins(refit, config)
    s0, s1, s2 = join_stats(initial), join_stats(refit), join_stats(pinned)
    assert s0.n_joins == s1.n_joins == s2.n_joins > 0
    assert s1.mean_gap_m < s0.mean_gap_m
    assert s2.max_gap_m < 1e-6 and s2.max_kink_deg < 1.0


def test_segments_are_parametrised_by_arc_length(road_map: RoadMap) -> None:
    # d is arc length: a 1 m step of d is 1 m of road, at the pinned ends too (the pins once
    # fixed the slope in the normalised parameter, which left a speed of ~0.01 m/m there).
    for seg_id, seg in road_map.segments.items():
        ends = np.linalg.norm(seg.poly(np.array([0.0, seg.length_m]), derivative=1), axis=1)
        assert np.allclose(ends, 1.0, atol=1e-6), seg_id
    for road in road_map.roads():
        seg = road_map.segments[road]
        speed = np.linalg.norm(seg.poly(seg.sample_d_m(0.5), derivative=1), axis=1)
        assert speed.min() > 0.9 and speed.max() < 1.1, road


def test_build_is_deterministic(tracks: list[np.ndarray], config: MapBuildConfig) -> None:
    from ml.roadmap.align import build_map

    a = build_map(tracks, NodeIndex.build(nodes()), config)
    b = build_map(tracks, NodeIndex.build(nodes()), config)
    assert list(a.segments) == list(b.segments)
    assert all(np.array_equal(a.segments[k].poly.coef, b.segments[k].poly.coef) for k in a.segments)


@pytest.mark.parametrize(
    "kw", [{"metres_per_degree": 0}, {"min_degree": 0}, {"min_degree": 2}, {"delta_m": -1}]
)
def test_build_config_validates(kw: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        MapBuildConfig(**kw)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- projection


def test_projection_arc_lateral_and_heading(road_map: RoadMap) -> None:
    proj = MapProjector.build(road_map)
    east, west = 0.0, math.pi
    # Lanes at y = -1.5 (eastbound) and +1.5 (westbound): y = -3 is right of the eastbound
    # lane, y = 0 left of the westbound one (facing west, south is on the left).
    pts = np.array([[-100.0, -3.0], [-100.0, 0.0], [-100.0, 500.0]])
    res = proj.project(pts, np.array([east, west, east]))
    assert proj.seg_ids[res.segment[0]] == W_C
    assert proj.seg_ids[res.segment[1]] == RoadId("C", "W")
    assert res.lateral_m[0] == pytest.approx(-LANE_M, abs=0.3)  # left of travel > 0
    assert res.lateral_m[1] == pytest.approx(LANE_M, abs=0.3)
    assert res.arc_m[0] == pytest.approx(100.0 - 10.0, abs=0.5)  # from W's rim
    assert not res.valid[2] and res.segment[2] == -1
    assert ProjectConfig().max_dist_m < 500.0


def test_projection_is_vectorised_and_matches_single_calls(road_map: RoadMap) -> None:
    proj = MapProjector.build(road_map)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-150, 150, (200, 2)) * np.array([1.0, 0.02])
    heading = np.zeros(200)
    many = proj.project(pts, heading)
    one = [proj.project(p[None], h[None]) for p, h in zip(pts[:5], heading[:5], strict=True)]
    assert np.allclose([o.arc_m[0] for o in one], many.arc_m[:5])


# --------------------------------------------------------------------------- routing


@pytest.mark.parametrize(("dest", "maneuver"), [("N", "left"), ("S", "right"), ("E", "straight")])
def test_route_instructions(road_map: RoadMap, dest: str, maneuver: str) -> None:
    proj = MapProjector.build(road_map)
    route = plan_route(road_map, proj, (-100.0, -LANE_M), 0.0, dest)
    assert route.segments[0] == W_C and route.segments[-1] == RoadId("C", dest)
    assert [i.maneuver for i in route.instructions] == [maneuver]
    assert route.instructions[0].node_id == "C"
    # Distance to the turn: from x = -100 to C's rim at x = -12.
    assert route.instructions[0].dist_m == pytest.approx(88.0, abs=1.0)
    assert route.length_m > route.instructions[0].dist_m
    assert np.all(np.hypot(*np.diff(route.geometry_m, axis=0).T) < 1.5)  # continuous


def test_u_turn_and_unreachable(road_map: RoadMap) -> None:
    proj = MapProjector.build(road_map)
    route = plan_route(road_map, proj, (100.0, LANE_M), math.pi, "E")
    assert [i.maneuver for i in route.instructions] == ["u-turn"]
    with pytest.raises(NoRouteError):
        plan_route(road_map, proj, (0.0, 900.0), 0.0, "E")
    with pytest.raises(NoRouteError):  # not a node of the map
        plan_route(road_map, proj, (-100.0, -LANE_M), 0.0, "X")
    assert routing_graph(road_map).number_of_nodes() == len(road_map.segments)
    with pytest.raises(ValueError):
        RouteConfig(straight_max_rad=2.0, uturn_min_rad=1.0)


# --------------------------------------------------------------------------- export


def test_centreline_export_one_line_per_road_and_connected(road_map: RoadMap) -> None:
    lines = centreline_lines_m(road_map)
    roads = {frozenset((r.from_node, r.to_node)) for r in road_map.roads()}
    assert len(lines) == len(roads) == 4
    we = next(line for members, line in lines if {m.from_node for m in members} == {"W", "C"})
    # Both directions averaged: on the road axis, not on a lane.
    assert np.max(np.abs(we[1:-1, 1])) < 0.3
    hubs = [tuple(np.round(line[0], 6)) for _, line in lines] + [
        tuple(np.round(line[-1], 6)) for _, line in lines
    ]
    assert max(hubs.count(h) for h in hubs) == 4  # all four roads share C's hub vertex
    doc = centreline_geojson(road_map, LocalFrame(60.17, 24.94))
    json.dumps(doc)
    assert {f["geometry"]["type"] for f in doc["features"]} == {"LineString"}
    lon, lat = doc["features"][0]["geometry"]["coordinates"][0]
    assert 24.9 < lon < 25.0 and 60.1 < lat < 60.2


def _line_track(y_m: float, x0_m: float, x1_m: float, rng: np.random.Generator) -> np.ndarray:
    """A straight drive along y = y_m from x0 to x1, 0.5 m steps, 0.2 m noise."""
    x = np.arange(x0_m, x1_m, 0.5 if x1_m > x0_m else -0.5)
    return np.stack((x, np.full_like(x, y_m)), axis=1) + rng.normal(0.0, 0.2, (x.size, 2))


@pytest.mark.parametrize(("half_sep_m", "n_lines"), [(1.6, 1), (7.0, 2)])
def test_centreline_pairs_directions_a_lane_apart_but_not_a_divided_road(
    half_sep_m: float, n_lines: int
) -> None:
    # Right-hand traffic: eastbound south of the axis, westbound north of it. Carriageways
    # 14 m apart are two roads in OSM / SUMO; averaged, the line would run down the median.
    rng = np.random.default_rng(3)
    idx = NodeIndex.build(
        [Intersection("A", -200.0, 0.0, 10.0), Intersection("B", 200.0, 0.0, 10.0)]
    )
    east = [_line_track(-half_sep_m, -215.0, 215.0, rng) for _ in range(3)]
    west = [_line_track(half_sep_m, 215.0, -215.0, rng) for _ in range(3)]
    from ml.roadmap.align import build_map

    lines = centreline_lines_m(build_map(east + west, idx, MapBuildConfig()))
    assert len(lines) == n_lines
    for _, line in lines:
        assert np.max(np.abs(np.abs(line[1:-1, 1]) - (0.0 if n_lines == 1 else half_sep_m))) < 0.5


def test_centreline_with_junctions_ends_roads_at_them_and_links_a_merged_node() -> None:
    # J1 and J2 overlap, so the map has one node there; given the junctions, the export ends
    # each road at the junction its traffic enters and draws the short road J1 - J2 again.
    rng = np.random.default_rng(4)
    junctions = [
        Intersection("W", -200.0, 0.0, 10.0),
        Intersection("J1", 0.0, 0.0, 12.0),
        Intersection("J2", 20.0, 0.0, 12.0),
        Intersection("E", 220.0, 0.0, 10.0),
    ]
    idx = NodeIndex.build(junctions)
    assert len(idx.nodes) == 3
    tracks = [_line_track(-1.6, -215.0, 235.0, rng) for _ in range(3)]
    from ml.roadmap.align import build_map

    road_map = build_map(tracks, idx, MapBuildConfig())
    lines = centreline_lines_m(road_map, junctions)
    roads = {members[0].from_node: line for members, line in lines if members}
    links = [line for members, line in lines if not members]
    merged = idx.membership(np.array([[10.0, 0.0]]))[0]
    mid_id = idx.ids()[merged]
    assert np.allclose(roads["W"][-1], [0.0, 0.0])  # W -> merged ends at J1
    assert np.allclose(roads[mid_id][0], [20.0, 0.0])  # merged -> E starts at J2
    assert len(links) == 1 and {tuple(p) for p in links[0]} == {(0.0, 0.0), (20.0, 0.0)}
    doc = centreline_geojson(road_map, LocalFrame(60.17, 24.94), junctions)
    assert len(doc["features"]) == 3


def test_a_pass_grazing_a_third_node_is_not_a_road() -> None:
    # GPS error carried one pass A -> B just outside C's disc (it drove through C): kept, it
    # would be a false road A -> B running past C.
    rng = np.random.default_rng(5)
    idx = NodeIndex.build(
        [
            Intersection("A", -200.0, 0.0, 10.0),
            Intersection("B", 200.0, 0.0, 10.0),
            Intersection("C", 0.0, 20.0, 12.0),
        ]
    )
    config = MapBuildConfig()
    far = bucket_tracks([_line_track(0.0, -215.0, 215.0, rng)], idx, config)
    assert RoadId("A", "B") in far.by_segment  # 8 m from C's rim: a road past C
    near = bucket_tracks([_line_track(5.0, -215.0, 215.0, rng)], idx, config)
    assert RoadId("A", "B") not in near.by_segment  # 3 m: drove through C
    with pytest.raises(ValueError):
        MapBuildConfig(graze_m=-1.0)


# --------------------------------------------------------------------------- pass alignment


def _corridor_tracks(rng: np.random.Generator, sigma_m: float) -> list[np.ndarray]:
    """Eastbound passes along y = -1.6 through nodes every 150 m, each over 2-3 of the 5
    roads and off by its own error (sigma_m per axis, the same along the pass)."""
    tracks = []
    for _ in range(16):
        first = int(rng.integers(0, 4))
        last = min(first + int(rng.integers(2, 4)), 5)
        track = _line_track(-1.6, 150.0 * first - 5.0, 150.0 * last + 5.0, rng)
        tracks.append(track + rng.normal(0.0, sigma_m, 2))
    return tracks


def test_alignment_takes_off_each_pass_offset() -> None:
    # Phone GPS puts each pass off by its own slowly varying error: averaging leaves
    # sigma / sqrt(passes) on every road; aligned, each pass is compared with the others on
    # every road it drove, so each road's fit draws on all the passes of the corridor.
    idx = NodeIndex.build([Intersection(f"N{i}", 150.0 * i, 0.0, 10.0) for i in range(6)])
    ratios = []
    for seed in range(8):
        tracks = _corridor_tracks(np.random.default_rng(20 + seed), 2.0)
        plain = build_map(tracks, idx, MapBuildConfig(align_iterations=0))
        aligned = build_map(tracks, idx, MapBuildConfig())
        assert set(aligned.segments) == set(plain.segments)
        assert join_stats(aligned.segments).max_gap_m < 1e-6
        ratios.append(_lane_error_m(aligned) / _lane_error_m(plain))
    assert max(ratios) < 1.05 and float(np.mean(ratios)) < 0.8  # measured 0.69 on average
    with pytest.raises(ValueError):
        MapBuildConfig(align_iterations=-1)


def _lane_error_m(road_map: RoadMap) -> float:
    """Mean distance of the road segments' samples to the lane y = -1.6."""
    return float(
        np.mean([np.abs(road_map.samples(r)[1][:, 1] + 1.6).mean() for r in road_map.roads()])
    )


def test_rarely_driven_segments_are_left_out(
    tracks: list[np.ndarray], config: MapBuildConfig, road_map: RoadMap
) -> None:
    counts = sorted({s.n_traversals for s in road_map.segments.values()})
    floor = counts[len(counts) // 2]  # leaves some segments out and keeps others
    strict = build_map(
        tracks, NodeIndex.build(nodes()), dataclasses.replace(config, min_traversals=floor)
    )
    assert 0 < len(strict.segments) < len(road_map.segments)
    assert all(s.n_traversals >= floor for s in strict.segments.values())
    for turn in strict.turns():
        assert turn.in_road in strict.segments and turn.out_road in strict.segments
    assert join_stats(strict.segments).max_gap_m < 1e-6


# --------------------------------------------------------------------------- long roads


def _winding_lane_m(corner_radius_m: float, step_m: float = 0.25) -> np.ndarray:
    """East 180 m, a 90-degree left corner, north 100 m, a right corner, east 180 m."""
    pieces = [(180.0, 0.0), (corner_radius_m * math.pi / 2, 1.0 / corner_radius_m)]
    pieces += [(100.0, 0.0), (corner_radius_m * math.pi / 2, -1.0 / corner_radius_m)]
    pieces += [(180.0, 0.0)]
    heading, points = 0.0, [np.zeros(2)]
    for length_m, curvature in pieces:
        for _ in range(int(length_m / step_m)):
            heading += curvature * step_m
            points.append(points[-1] + step_m * np.array([math.cos(heading), math.sin(heading)]))
    return np.array(points)


def _winding_drives() -> tuple[np.ndarray, NodeIndex, list[np.ndarray]]:
    """Four noisy passes (1 m apart, 0.3 m noise) over a ~510 m road between two nodes."""
    lane = _winding_lane_m(25.0)
    end = lane[-1]
    before = np.stack((np.linspace(-30.0, -1.0, 30), np.zeros(30)), axis=1)
    after = end + np.stack((np.linspace(1.0, 30.0, 30), np.zeros(30)), axis=1)
    rng = np.random.default_rng(5)
    path = np.concatenate((before, lane[::4], after))
    tracks = [path + rng.normal(0.0, 0.3, path.shape) for _ in range(4)]
    nodes = [Intersection("A", 0.0, 0.0, 10.0), Intersection("B", *map(float, end), 10.0)]
    return lane, NodeIndex.build(nodes), tracks


def test_a_long_road_keeps_its_corners() -> None:
    # Degree grows with length (one per 20 m); capped at 16, a 510 m road with two 25 m
    # corners was cut by 4.8 m there (issue 6's long drive-world roads: lane p95 2.52 m).
    from scipy.spatial import cKDTree

    lane, idx, tracks = _winding_drives()
    tree = cKDTree(lane)
    error_m = {}
    for max_degree in (16, MapBuildConfig().max_degree):
        road_map = build_map(tracks, idx, MapBuildConfig(max_degree=max_degree))
        error_m[max_degree] = tree.query(road_map.samples(RoadId("A", "B"))[1])[0]
    default = error_m[MapBuildConfig().max_degree]
    assert default.mean() < 0.7 and default.max() < 2.5  # measured 0.47 / 1.77
    assert error_m[16].mean() > 1.2 and error_m[16].max() > 4.0  # measured 1.45 / 4.79


def _bulging_track(depth_m: float, half_width_m: float, rng: np.random.Generator) -> np.ndarray:
    """An eastbound pass along y = -1.6 from x = -20 to 320, carried depth_m south around
    x = 150 over about +-half_width_m (a flat-bottomed bulge)."""
    track = _line_track(-1.6, -20.0, 320.0, rng)
    bump = np.exp(-(((track[:, 0] - 150.0) / half_width_m) ** 8))
    track[:, 1] -= depth_m * bump
    return track


def test_a_pass_that_missed_a_node_draws_no_second_road() -> None:
    # Six passes drive A -> B -> C; one more is carried 17 m south at B, misses B's disc (and
    # its graze margin) and would draw a road A -> C on top of A -> B and B -> C. A real
    # street 40 m south of B (most of its length away from the others) stays. Measured
    # shares retraced: 0.80 and 0.25 (MapBuildConfig.duplicate_share 0.6).
    idx = NodeIndex.build([Intersection(n, 150.0 * i, 0.0, 10.0) for i, n in enumerate("ABC")])
    rng = np.random.default_rng(3)
    tracks = [_line_track(-1.6, -20.0, 320.0, rng) for _ in range(6)]
    missed = _bulging_track(17.0, 16.0, rng)
    street = _bulging_track(40.0, 90.0, rng)
    a_c = RoadId("A", "C")
    # Without either filter: the one-pass road that shadows A -> B -> C is also a stray
    # to ml.roadmap.evidence (issue 18), which would drop it too.
    unfiltered = MapBuildConfig(duplicate_m=0.0, evidence=EvidenceConfig(min_off_share=0.0))
    kept = build_map([*tracks, missed], idx, unfiltered)
    assert a_c in kept.segments  # the duplicate, without the filter
    assert a_c not in build_map([*tracks, missed], idx, MapBuildConfig(duplicate_m=0.0)).segments
    deduped = build_map([*tracks, missed], idx, MapBuildConfig())
    assert a_c not in deduped.segments
    assert {RoadId("A", "B"), RoadId("B", "C")} <= set(deduped.segments)
    assert not any(
        isinstance(s, TurnId) and a_c in (s.in_road, s.out_road) for s in deduped.segments
    )
    assert join_stats(deduped.segments).max_gap_m < 1e-6
    assert a_c in build_map([*tracks, street], idx, MapBuildConfig()).segments
    with pytest.raises(ValueError):
        MapBuildConfig(duplicate_share=0.0)
