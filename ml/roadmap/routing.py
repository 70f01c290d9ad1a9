"""Routing on the analytical map (issue 6 item 5): pose -> destination node, with turn instructions.

The routing graph's vertices are the map's segments, and an edge S -> T exists where T continues
S (a driven turn after a road, the out-road after a turn), weighted by T's length. Routing over
segments, not nodes, keeps to the turns that were actually driven (a turn nobody made is not in
the map: it may be forbidden) and makes a route continue from the road the car is on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import networkx as nx
import numpy as np

from ml.geo import angle_diff_rad
from ml.roadmap.graph import RoadId, SegmentId, TurnId
from ml.roadmap.map import RoadMap, successors
from ml.roadmap.project import MapProjector

Maneuver = Literal["left", "right", "straight", "u-turn"]


@dataclass(frozen=True)
class RouteConfig:
    straight_max_rad: float = math.radians(30.0)  # |turn angle| below this: straight on
    uturn_min_rad: float = math.radians(150.0)  # above this (or back to the same node): U-turn

    def __post_init__(self) -> None:
        if not (0 < self.straight_max_rad < self.uturn_min_rad <= math.pi):
            raise ValueError(f"invalid RouteConfig {self}")


@dataclass(frozen=True)
class Instruction:
    """At node_id, do maneuver (turn angle_deg, counter-clockwise > 0); dist_m from the pose."""

    node_id: str
    maneuver: Maneuver
    angle_deg: float
    dist_m: float


@dataclass(frozen=True, eq=False)
class Route:
    """Segments from the pose's segment to the arrival at the destination's rim."""

    segments: tuple[SegmentId, ...]
    start_arc_m: float  # where on segments[0] the pose projects
    length_m: float  # pose -> destination rim
    instructions: tuple[Instruction, ...]
    geometry_m: np.ndarray  # (K, 2) polyline, local frame

    @property
    def arrived(self) -> bool:
        return self.length_m == 0.0


class NoRouteError(ValueError):
    """The pose is off the map or the destination is unreachable from it."""


def routing_graph(road_map: RoadMap) -> nx.DiGraph:
    g = nx.DiGraph()
    for seg_id in sorted(road_map.segments, key=str):
        g.add_node(seg_id)
        for q in successors(seg_id, road_map.segments):
            g.add_edge(seg_id, q, weight=road_map.segments[q].length_m)
    return g


def classify_turn(turn: TurnId, road_map: RoadMap, config: RouteConfig) -> tuple[Maneuver, float]:
    """Maneuver and signed angle (rad, CCW > 0) from the in-road's end to the out-road's start."""
    seg = road_map.segments[turn]
    t_in, t_out = seg.tangent(0.0), seg.tangent(seg.length_m)
    angle = float(angle_diff_rad(math.atan2(t_out[1], t_out[0]), math.atan2(t_in[1], t_in[0])))
    back = turn.out_road.to_node == turn.in_road.from_node and (
        turn.out_road.from_node == turn.in_road.to_node
    )
    if abs(angle) >= config.uturn_min_rad or (back and abs(angle) > config.straight_max_rad * 3):
        return "u-turn", angle
    if abs(angle) < config.straight_max_rad:
        return "straight", angle
    return ("left" if angle > 0 else "right"), angle


def plan_route(
    road_map: RoadMap,
    projector: MapProjector,
    xy_m: tuple[float, float],
    heading_rad: float,
    destination: str,
    config: RouteConfig | None = None,
    graph: nx.DiGraph | None = None,
) -> Route:
    """Shortest route from a pose (nearest segment agreeing with the heading) to a node."""
    config = config or RouteConfig()
    graph = graph if graph is not None else routing_graph(road_map)
    proj = projector.project(np.array([xy_m]), np.array([heading_rad]))
    if not bool(proj.valid[0]):
        raise NoRouteError(f"pose {xy_m} is not on the map (with heading {heading_rad:.2f} rad)")
    start = projector.seg_ids[int(proj.segment[0])]
    arc = float(proj.arc_m[0])
    targets: set[SegmentId] = {
        s for s in road_map.segments if isinstance(s, RoadId) and s.to_node == destination
    }
    if not targets:
        raise NoRouteError(f"no mapped road enters node {destination!r}")
    path = _shortest(graph, start, targets)
    lengths = [road_map.segments[s].length_m for s in path]
    total = max(lengths[0] - arc, 0.0) + sum(lengths[1:])
    instructions = []
    dist = max(lengths[0] - arc, 0.0)
    # A driver is told what to do where there is a choice: a node whose incoming road has one
    # way on (a waypoint of the map build, a bend) gets no instruction. A road's successors
    # in the routing graph are the turns leaving it.
    for seg_id, length in zip(path[1:], lengths[1:], strict=True):
        if isinstance(seg_id, TurnId) and graph.out_degree(seg_id.in_road) > 1:
            maneuver, angle = classify_turn(seg_id, road_map, config)
            instructions.append(Instruction(seg_id.node, maneuver, math.degrees(angle), dist))
        dist += length
    return Route(tuple(path), arc, total, tuple(instructions), _geometry(road_map, path, arc))


def _shortest(graph: nx.DiGraph, start: SegmentId, targets: set[SegmentId]) -> list[SegmentId]:
    if start in targets:
        return [start]
    sink = "__destination__"
    g = graph.copy()
    g.add_edges_from((t, sink, {"weight": 0.0}) for t in targets)
    try:
        path = nx.dijkstra_path(g, start, sink, weight="weight")
    except nx.NetworkXNoPath as e:
        raise NoRouteError(f"destination unreachable from segment {start}") from e
    return [s for s in path if s != sink]


def _geometry(road_map: RoadMap, path: list[SegmentId], arc_m: float) -> np.ndarray:
    parts = []
    for i, seg_id in enumerate(path):
        d, xy = road_map.samples(seg_id)
        if i == 0:
            xy = np.vstack((road_map.segments[seg_id].xy_m(arc_m)[None, :], xy[d > arc_m]))
        parts.append(xy if i == 0 else xy[1:])  # joins are shared points: drop the repeat
    return np.concatenate(parts)
