"""Phone GPS traces simulated on a truth graph (ml.sim.graph_traces, issue 18 item 4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ml.roadmap.chicago import read_xyt
from ml.roadmap.score import RoadGraph
from ml.sim.graph_traces import (
    TraceSimConfig,
    drive_route,
    driven_edges,
    simulate_graph_traces,
    xyt_bytes,
)
from ml.sim.phone_gps import GpsConfig


def _street() -> RoadGraph:
    """One 1 km street, west to east, drawn with a vertex every 100 m."""
    xy = np.stack((np.arange(0.0, 1001.0, 100.0), np.zeros(11)), axis=1)
    return RoadGraph.from_edges(xy, np.stack((np.arange(10), np.arange(1, 11)), axis=1), 0.5)


def test_same_seed_same_traces_other_seed_other_traces() -> None:
    config = TraceSimConfig(trips=4, seed=1)
    a = simulate_graph_traces(_street(), config)
    b = simulate_graph_traces(_street(), config)
    c = simulate_graph_traces(_street(), TraceSimConfig(trips=4, seed=2))
    assert all(
        np.array_equal(x.xy_m, y.xy_m) and np.array_equal(x.t_s, y.t_s)
        for x, y in zip(a, b, strict=True)
    )
    assert not np.array_equal(a[0].xy_m, c[0].xy_m)


def test_cars_drive_the_right_hand_lane_and_phones_err_like_the_drive_world() -> None:
    traces = simulate_graph_traces(_street(), TraceSimConfig(trips=12, seed=3, min_trip_m=900.0))
    for t in traces:
        eastward = t.true_xy_m[-1, 0] > t.true_xy_m[0, 0]
        middle = (t.true_xy_m[:, 0] > 100) & (t.true_xy_m[:, 0] < 900)
        # right of travel: south of the line going east, north going west
        np.testing.assert_allclose(t.true_xy_m[middle, 1], -1.8 if eastward else 1.8, atol=0.05)
    err = np.concatenate([t.xy_m - t.true_xy_m for t in traces])
    # GpsConfig's 4 m per axis, plus multipath jumps now and then
    assert 3.0 < float(np.median(np.abs(err)) / 0.6745) < 6.0
    assert np.median(np.diff(traces[0].t_s)) == pytest.approx(1.0)


def test_the_rate_and_the_error_model_are_the_callers() -> None:
    config = TraceSimConfig(
        trips=3, rate_hz=0.2, seed=4, gps=GpsConfig(sigma_m=0.0, multipath_per_s=0.0)
    )
    traces = simulate_graph_traces(_street(), config)
    for t in traces:
        assert np.median(np.diff(t.t_s)) == pytest.approx(5.0)
        np.testing.assert_allclose(t.xy_m, t.true_xy_m, atol=1e-9)


def test_cars_slow_down_for_a_bend() -> None:
    route = np.array([[0.0, 0.0], [400.0, 0.0], [400.0, 400.0]])  # a right-angle turn
    config = TraceSimConfig(gps=GpsConfig(sigma_m=0.0, multipath_per_s=0.0, dropout_per_s=0.0))
    t = drive_route(route, config, 1.78e9, np.random.default_rng(0))
    speed = t.sample.speed_mps
    at_bend = np.hypot(t.true_xy_m[:, 0] - 400, t.true_xy_m[:, 1]).argmin()
    assert speed[at_bend] < 0.6 * np.median(speed)


def test_the_driven_truth_is_the_routes_edges() -> None:
    g = _street()
    config = TraceSimConfig(gps=GpsConfig(sigma_m=0.0))
    t = drive_route(
        g.xy_m[[2, 3, 4]], config, 1.78e9, np.random.default_rng(0), np.array([2, 3, 4])
    )
    cut = driven_edges(g, [t])
    assert cut.length_m == pytest.approx(200.0)


def test_xyt_files_read_back_as_the_benchmark_reads_them() -> None:
    t = simulate_graph_traces(_street(), TraceSimConfig(trips=1, seed=6))[0]
    shifted = t.xy_m + np.array([385_000.0, 6_672_000.0])
    track = read_xyt(xyt_bytes(dataclasses.replace(t, xy_m=shifted)), "EPSG:32635")
    assert len(track) == len(t.t_s)
    np.testing.assert_allclose(track.t_s, np.round(t.t_s, 1))


def test_a_graph_too_small_for_the_trips_is_refused() -> None:
    with pytest.raises(ValueError, match="min_trip_m"):
        simulate_graph_traces(_street(), TraceSimConfig(trips=2, min_trip_m=5000.0))


def test_another_rate_drives_the_same_routes() -> None:
    g = RoadGraph.from_edges(
        np.array([[0.0, 0.0], [500.0, 0.0], [500.0, 500.0], [0.0, 500.0]]),
        np.array([[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]]),
        0.5,
    )
    fast = simulate_graph_traces(g, TraceSimConfig(trips=6, rate_hz=1.0, seed=8))
    slow = simulate_graph_traces(g, TraceSimConfig(trips=6, rate_hz=0.2, seed=8))
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(a.route_vertices, b.route_vertices)
        assert len(b.t_s) < len(a.t_s)
