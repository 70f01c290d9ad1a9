"""The density skeleton floor (ml.roadmap.skeleton, issue 18): thinning, pixel graph, map."""

from __future__ import annotations

import numpy as np
import pytest

from ml.roadmap.score import RoadGraph, ScoreConfig, score_map
from ml.roadmap.skeleton import (
    SkeletonConfig,
    _chains,
    joined_lines,
    pixel_graph,
    skeleton_lines_m,
    trace_density,
    zhang_suen,
)
from ml.sim.graph_traces import TraceSimConfig, driven_edges, simulate_graph_traces


def _plus_town() -> RoadGraph:
    """Two 600 m streets crossing at the origin, plus a 300 m branch off the east arm."""
    xy = np.array([[-300, 0], [0, 0], [300, 0], [0, -300], [0, 300], [300, 300]], float)
    return RoadGraph.from_edges(xy, np.array([[0, 1], [1, 2], [3, 1], [1, 4], [2, 5]]), 0.5)


def test_thinning_leaves_a_one_pixel_line() -> None:
    mask = np.zeros((20, 80), dtype=bool)
    mask[6:13, 5:75] = True  # a band 7 pixels wide
    skel = zhang_suen(mask)
    assert skel.any()
    assert skel.sum(axis=0)[10:70].max() == 1  # one pixel across, away from the ends
    assert skel.sum() >= 55  # and it still runs most of the band's length
    assert not (skel & ~mask).any()


def test_a_corner_is_one_chain_not_a_triangle() -> None:
    skel = np.zeros((30, 30), dtype=bool)
    skel[5, 5:20] = True
    skel[5:25, 19] = True  # an L: (5, 18) and (6, 19) are diagonal neighbours too
    ij, links = pixel_graph(skel)
    chains = _chains(len(ij), links)
    assert len(chains) == 1
    assert len(chains[0]) == len(ij)


def test_density_counts_each_trace_once_per_cell() -> None:
    loop = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 0.0], [100.0, 0.0]])  # back and forth
    density, _ = trace_density([loop, loop + np.array([0.0, 0.5])], SkeletonConfig())
    assert density.max() == 2


def test_the_skeleton_maps_the_driven_streets_and_drops_a_stray() -> None:
    truth = _plus_town()
    traces = simulate_graph_traces(truth, TraceSimConfig(trips=30, seed=5, min_trip_m=250.0))
    xy = [t.xy_m for t in traces]
    stray = np.stack((np.linspace(500, 900, 60), np.full(60, 600.0)), axis=1)  # one trace only
    lines = skeleton_lines_m([*xy, stray])
    config = ScoreConfig(topo_seeds=200)
    s = score_map(driven_edges(truth, traces), RoadGraph.from_lines(lines, 0.5), config).score
    assert s.geo.f1 >= 0.8, s.geo
    assert s.topo.pooled.f1 >= 0.6, s.topo.pooled
    # the stray is one trace: below min_traces, nothing is drawn near it
    assert all(np.hypot(line[:, 0] - 700, line[:, 1] - 600).min() > 150 for line in lines)


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="cell_m"):
        SkeletonConfig(cell_m=0.0)
    with pytest.raises(ValueError):
        SkeletonConfig(min_traces=0)
    with pytest.raises(ValueError):
        SkeletonConfig(close_cells=2)
    with pytest.raises(ValueError, match="two fixes"):
        skeleton_lines_m([np.zeros((1, 2))])


def test_a_road_driven_once_is_kept_at_min_traces_1() -> None:
    # One noisy trace along a 400 m road: the floor (2 traces) draws nothing; the proposals'
    # skeleton (ml.roadmap.proposals: 1 trace, a 5-cell disc closing) draws one line.
    rng = np.random.default_rng(4)
    x = np.arange(0.0, 400.0, 1.0)
    trace = np.stack((x, 3.0 * np.sin(x / 40.0)), axis=1) + rng.normal(0.0, 1.5, (x.size, 2))
    assert skeleton_lines_m([trace]) == []
    once = skeleton_lines_m([trace], SkeletonConfig(min_traces=1, close_cells=5))
    assert len(once) == 1
    length = float(np.sum(np.hypot(*np.diff(once[0], axis=0).T)))
    assert 360.0 < length < 440.0


def test_lines_are_joined_where_two_meet_not_at_junctions() -> None:
    # A road of three lines with joints at x = 100 and 200 (the second drawn backwards), a
    # branch at x = 300 where it meets two more lines, and a separate loop of two lines.
    road = [
        np.array([[0.0, 0.0], [100.0, 0.0]]),
        np.array([[200.0, 0.0], [101.0, 0.0]]),
        np.array([[201.0, 1.0], [300.0, 0.0]]),
        np.array([[300.0, 2.0], [400.0, 0.0]]),
        np.array([[301.0, 0.0], [300.0, 100.0]]),
    ]
    loop = [
        np.array([[1000.0, 0.0], [1100.0, 0.0], [1100.0, 100.0]]),
        np.array([[1100.0, 101.0], [1000.0, 100.0], [1000.0, 1.0]]),
    ]
    out = joined_lines([*road, *loop], join_m=6.0)
    lengths = sorted(round(float(np.sum(np.hypot(*np.diff(c, axis=0).T)))) for c in out)
    # 0 -> 300 in one piece; the two branches at 300 stay apart; the loop is one chain.
    assert lengths == [100, 100, 300, 399]  # a joint's two ends are one point
    main = next(c for c in out if c[:, 0].min() < 1.0)
    assert np.all(np.diff(main[:, 0]) >= 0)  # chained in one direction, the backward line turned
    assert joined_lines([], join_m=6.0) == []
