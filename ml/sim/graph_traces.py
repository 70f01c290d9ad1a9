"""Phone GPS traces simulated on any truth road graph (issue 18 item 4).

The drive world (ml.sim.world) needs SUMO and a renderer; a map benchmark needs only where
the cars went and what their phones reported. Here a car drives the shortest path between two
random nodes (junctions, dead ends) of a truth graph (mapconstruction CSV, OSM, a town's
centrelines) on the right-hand lane (``lane_offset_m`` right of the centreline, so the two
directions of a road are two lanes apart as real traces are), slowing for bends; its phone
samples the path with the drive world's error model (ml.sim.phone_gps: Gauss-Markov error,
multipath jumps, dropouts) at ``rate_hz``. Deterministic: one seed gives the same traces.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from ml.roadmap.score import RoadGraph
from ml.sim.phone_gps import GpsConfig, GpsSample, sample_gps, to_track
from ml.track import Track

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

TRUTH_DT_S = 0.1  # the car's true path is sampled this often before the phone samples it
# Start of the first trip (2026-06-01 08:00 UTC); each trip starts an hour after the last, so
# traces of different trips never share a GPS second.
FIRST_START_UNIX_S = 1_780_300_800.0
TRIP_SPACING_S = 3600.0


@dataclass(frozen=True)
class TraceSimConfig:
    trips: int = 50
    rate_hz: float = 1.0
    cruise_mps: float = 11.0  # ~40 km/h in town
    bend_mps: float = 4.0  # speed through a right-angle turn
    bend_reach_m: float = 25.0  # distance over which the car slows before / speeds after a bend
    lane_offset_m: float = 1.8  # right of the centreline: half a 3.6 m lane
    min_trip_m: float = 200.0  # shorter random routes are drawn again
    seed: int = 0
    gps: GpsConfig = field(default_factory=GpsConfig)

    def __post_init__(self) -> None:
        if self.trips < 1:
            raise ValueError(f"trips must be >= 1, got {self.trips}")
        for name in ("rate_hz", "cruise_mps", "bend_mps", "bend_reach_m", "min_trip_m"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"TraceSimConfig.{name} must be positive")
        if self.bend_mps > self.cruise_mps or self.lane_offset_m < 0:
            raise ValueError(f"invalid TraceSimConfig {self}")


@dataclass(frozen=True)
class SimTrace:
    """One trip: the phone's fixes and the true positions at the same instants (truth frame)."""

    t_s: FloatArray  # (K,) Unix seconds
    xy_m: FloatArray  # (K, 2) what the phone reported
    true_xy_m: FloatArray  # (K, 2) where the car was
    route_m: float  # length of the centreline route driven
    route_vertices: IntArray  # (R,) the truth graph's vertices the route runs through, in order
    sample: GpsSample  # everything the phone reported (speed, bearing, accuracy, altitude)

    def track(
        self, to_lonlat: Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]
    ) -> Track:
        """The fixes as an upload's Track; to_lonlat maps truth-frame metres to WGS84."""
        lon, lat = to_lonlat(self.xy_m[:, 0], self.xy_m[:, 1])
        return to_track(self.sample, np.asarray(lon), np.asarray(lat))


def driven_edges(graph: RoadGraph, traces: list[SimTrace]) -> RoadGraph:
    """The truth cut to exactly the edges the routes ran along (no map matching: the
    simulation knows), for scoring a map of these traces."""
    used = {
        (min(u, v), max(u, v))
        for t in traces
        for u, v in itertools.pairwise(t.route_vertices.tolist())
    }
    keep = np.array([(int(u), int(v)) in used for u, v in graph.edges], dtype=bool)
    return graph.subgraph(keep)


def xyt_bytes(trace: SimTrace) -> bytes:
    """The fixes as a mapconstruction trip file: 'x y t' lines, metres in the truth CRS."""
    rows = (f"{x:.2f} {y:.2f} {t:.1f}" for (x, y), t in zip(trace.xy_m, trace.t_s, strict=True))
    return ("\n".join(rows) + "\n").encode()


def _adjacency(graph: RoadGraph) -> coo_matrix:
    n = len(graph.xy_m)
    e = graph.edges
    w = graph.edge_length_m
    return coo_matrix(
        (np.concatenate((w, w)), (np.concatenate((e[:, 0], e[:, 1])), np.concatenate(e.T[::-1]))),
        shape=(n, n),
    ).tocsr()


def route_endpoints(graph: RoadGraph) -> IntArray:
    """The nodes trips run between: junctions and dead ends (degree != 2) of the graph's
    largest connected part, so every pair has a route (all its vertices when it has fewer
    than two such nodes: a loop)."""
    adj = _adjacency(graph)
    _, comp = connected_components(adj, directed=False)
    largest = np.argmax(np.bincount(comp))
    degree = np.bincount(graph.edges.ravel(), minlength=len(graph.xy_m))
    ends = np.flatnonzero((comp == largest) & (degree != 2))
    if len(ends) < 2:
        ends = np.flatnonzero(comp == largest)
    return ends.astype(np.int64)


def _path(pred: IntArray, target: int) -> list[int]:
    out = [target]
    while pred[out[-1]] >= 0:
        out.append(int(pred[out[-1]]))
    return out[::-1]


def _resample_m(xy: FloatArray, step_m: float) -> FloatArray:
    s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))))
    q = np.linspace(0.0, s[-1], max(2, math.ceil(s[-1] / step_m) + 1))
    return np.stack([np.interp(q, s, xy[:, c]) for c in range(2)], axis=1)


def lane_path_m(route_xy_m: FloatArray, offset_m: float) -> FloatArray:
    """The route resampled every metre and moved offset_m to the right of travel."""
    xy = _resample_m(route_xy_m, 1.0)
    d = np.gradient(xy, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    right = np.stack((d[:, 1], -d[:, 0]), axis=1)  # x east, y north: right of (dx, dy)
    out: FloatArray = xy + offset_m * right
    return out


def _speed_profile_mps(xy: FloatArray, config: TraceSimConfig) -> FloatArray:
    """Speed at each 1 m sample: cruise, down to bend_mps through a right-angle bend (less
    for gentler ones), ramping linearly over bend_reach_m either side."""
    d = np.diff(xy, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    # Heading change over +-5 m: the bend a driver sees, not the 1 m jitter of the offset.
    k = 5
    h = np.concatenate((heading[:1].repeat(k), heading, heading[-1:].repeat(k)))
    turn = np.abs(h[2 * k :] - h[: -2 * k])
    turn = np.append(turn, turn[-1])
    target = config.cruise_mps - (config.cruise_mps - config.bend_mps) * np.clip(
        turn / (math.pi / 2), 0.0, 1.0
    )
    # A speed cap propagated along the path: the car can only be reach_m / (cruise - bend)
    # faster per metre away from a bend, so it brakes before and accelerates after.
    slope = (config.cruise_mps - config.bend_mps) / config.bend_reach_m
    v: FloatArray = np.array(target, dtype=np.float64)
    for i in range(1, len(v)):
        v[i] = min(v[i], v[i - 1] + slope)
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], v[i + 1] + slope)
    return v


def drive_route(
    route_xy_m: FloatArray,
    config: TraceSimConfig,
    start_unix_s: float,
    rng: np.random.Generator,
    route_vertices: IntArray | None = None,
) -> SimTrace:
    """The phone's fixes of one car driving a centreline route (truth frame metres)."""
    xy = lane_path_m(route_xy_m, config.lane_offset_m)
    v = _speed_profile_mps(xy, config) * float(rng.uniform(0.85, 1.1))
    step = np.hypot(*np.diff(xy, axis=0).T)
    t = np.concatenate(([0.0], np.cumsum(step / (0.5 * (v[1:] + v[:-1])))))
    t_truth = np.arange(0.0, t[-1], TRUTH_DT_S)
    x = np.interp(t_truth, t, xy[:, 0])
    y = np.interp(t_truth, t, xy[:, 1])
    heading = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    speed = np.interp(t_truth, t, v)
    gps = replace(config.gps, rate_hz=config.rate_hz)
    sample = sample_gps(t_truth, x, y, heading, speed, start_unix_s, 0.0, gps, rng)
    route_m = float(np.sum(np.hypot(*np.diff(route_xy_m, axis=0).T)))
    return SimTrace(
        t_s=sample.t_gps_s,
        xy_m=np.stack((sample.x_m, sample.y_m), axis=1),
        true_xy_m=np.stack((sample.true_x_m, sample.true_y_m), axis=1),
        route_m=route_m,
        route_vertices=np.zeros(0, np.int64) if route_vertices is None else route_vertices,
        sample=sample,
    )


def simulate_graph_traces(graph: RoadGraph, config: TraceSimConfig) -> list[SimTrace]:
    """config.trips cars, each between two random nodes (route_endpoints) by the shortest
    path."""
    if len(graph.edges) == 0:
        raise ValueError("the truth graph has no edges to drive")
    # Routes and each trip's car and phone draw from their own streams: the same seed at
    # another rate_hz drives the same routes (the phone draws as many numbers as it has fixes).
    rng = np.random.default_rng([config.seed, 18])
    ends = route_endpoints(graph)
    adj = _adjacency(graph)
    traces: list[SimTrace] = []
    draws = 0
    while len(traces) < config.trips:
        draws += 1
        if draws > 50 * config.trips:
            raise ValueError(
                f"only {len(traces)} of {config.trips} random routes were >= "
                f"{config.min_trip_m} m: the graph is too small for min_trip_m"
            )
        a, b = (int(v) for v in rng.choice(ends, size=2, replace=False))
        dist, pred = dijkstra(adj, indices=a, return_predecessors=True)
        if not math.isfinite(dist[b]) or dist[b] < config.min_trip_m:
            continue
        path = np.asarray(_path(pred.astype(np.int64), b), dtype=np.int64)
        start = FIRST_START_UNIX_S + TRIP_SPACING_S * len(traces)
        trip_rng = np.random.default_rng([config.seed, 19, len(traces)])
        trace = drive_route(graph.xy_m[path], config, start, trip_rng, path)
        if len(trace.t_s) >= 2:
            traces.append(trace)
    return traces
