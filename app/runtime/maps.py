"""Loaded maps for the driver-facing endpoints: route planning and collection planning.

A map version is immutable, so a loaded one (the analytical map, its projector and routing
graph) is cached by version id for the life of the process; only the few most recent stay.
"""

import collections
import functools
import itertools
import json
import threading
from dataclasses import dataclass

import networkx as nx

from app.schemas import InstructionRead, RouteRead
from app.storage import Storage
from ml.geo import LocalFrame, bearing_deg_to_heading_rad
from ml.roadmap.graph import RoadId
from ml.roadmap.map import RoadMap
from ml.roadmap.mapjson import road_map_from_json
from ml.roadmap.planning import PlanConfig, RoadGraph, plan_routes, split_plan
from ml.roadmap.project import MapProjector
from ml.roadmap.routing import Route, plan_route, routing_graph

MAP_DOCUMENT = "map.json"
MAP_GEOJSON = "map.geojson"
MAP_PNG = "map.png"
# Per drive, its estimated slow GPS error (ml.roadmap.refine), and its labels refined by it.
MAP_CORRECTIONS = "corrections.npz"
# The build's state, which the next build of the area updates (ml.roadmap.update): the
# drives' aligned passes, so a deleted drive's version loses them (app.deletion).
BUILD_STATE_PREFIX = "build/"


def refined_labels_name(drive_id: str) -> str:
    return f"labels-{drive_id}.npz"


@dataclass(frozen=True, eq=False)
class LoadedMap:
    road_map: RoadMap
    frame: LocalFrame
    projector: MapProjector
    graph: nx.DiGraph

    @functools.cached_property
    def smoothing_projector(self) -> MapProjector:
        """Ours3's projector (its heading limit and cut-off), built on first use; ml.infer
        is imported here, not at the top, so the routes that import this never load torch."""
        from ml.infer import smoothing_projector

        return smoothing_projector(self.road_map)


class MapCache:
    """version id -> LoadedMap, least recently used evicted; safe across request threads."""

    def __init__(self, storage: Storage, size: int = 8) -> None:
        self.storage = storage
        self.size = size
        self._maps: collections.OrderedDict[str, LoadedMap] = collections.OrderedDict()
        self._lock = threading.Lock()

    def get(self, version_id: str, storage_key: str) -> LoadedMap:
        with self._lock:
            if version_id in self._maps:
                self._maps.move_to_end(version_id)
                return self._maps[version_id]
        road_map, frame = road_map_from_json(json.loads(self.storage.get_bytes(storage_key)))
        loaded = LoadedMap(road_map, frame, MapProjector.build(road_map), routing_graph(road_map))
        with self._lock:
            self._maps[version_id] = loaded
            while len(self._maps) > self.size:
                self._maps.popitem(last=False)
        return loaded


def route_from(loaded: LoadedMap, lat: float, lon: float, bearing_deg: float, to: str) -> Route:
    """Raises ml.roadmap.routing.NoRouteError when off the map or unreachable."""
    x, y = loaded.frame.to_local(lat, lon)
    heading = float(bearing_deg_to_heading_rad(bearing_deg))
    return plan_route(
        loaded.road_map, loaded.projector, (float(x), float(y)), heading, to, graph=loaded.graph
    )


def route_geojson(loaded: LoadedMap, route: Route) -> dict[str, object]:
    lat, lon = loaded.frame.to_wgs84(route.geometry_m[:, 0], route.geometry_m[:, 1])
    coords = [[round(float(a), 7), round(float(b), 7)] for a, b in zip(lon, lat, strict=True)]
    return {"type": "LineString", "coordinates": coords}


def route_read(loaded: LoadedMap, map_version: int, destination: str, route: Route) -> RouteRead:
    """A planned route as the API answers it (GET .../route and /v1/navigate alike)."""
    return RouteRead(
        map_version=map_version,
        destination=destination,
        length_m=route.length_m,
        segments=[str(s) for s in route.segments],
        instructions=[
            InstructionRead(
                node_id=i.node_id, maneuver=i.maneuver, angle_deg=i.angle_deg, dist_m=i.dist_m
            )
            for i in route.instructions
        ],
        geometry=route_geojson(loaded, route),
    )


@dataclass(frozen=True)
class PlanResult:
    length_m: float
    undercovered_turns: int
    drives: list[list[str]]  # node sequences
    coverage: list[tuple[str, str, str, int, int]]  # node, from, to, mapped, planned


def _road_graph(road_map: RoadMap) -> tuple[RoadGraph, list[RoadId]]:
    """The map's roads as the planner's graph; turns: every in/out pair at a node.

    A pair never driven is still a turn one could take (that is what the plan should send a
    driver to), except straight back where one came from, unless that is the only way on:
    at a dead end (a road's end, where the traces stop) the driver turns round.
    """
    roads = road_map.roads()
    index = {r: i for i, r in enumerate(roads)}
    onward = collections.defaultdict(set)
    for r in roads:
        onward[r.from_node].add(r.to_node)
    turns = {
        (index[a], index[b])
        for a, b in itertools.product(roads, roads)
        if a.to_node == b.from_node
        and (b.to_node != a.from_node or onward[a.to_node] == {a.from_node})
    }
    graph = RoadGraph(
        road_from={i: r.from_node for r, i in index.items()},
        road_to={i: r.to_node for r, i in index.items()},
        road_length_m={i: road_map.segments[r].length_m for r, i in index.items()},
        turns=frozenset(turns),
    )
    return graph, roads


def collection_plan(road_map: RoadMap, config: PlanConfig, drives: int) -> PlanResult:
    """The paper's route-selection simulation on this map, scored on what is still missing:
    turns the map's drives already crossed count towards min_crossings."""
    graph, roads = _road_graph(road_map)
    if not graph.turns:
        raise ValueError("the map has no turns to plan for (too few roads)")
    index = {r: i for i, r in enumerate(roads)}
    driven = {
        (index[t.in_road], index[t.out_road]): road_map.segments[t].n_traversals
        for t in road_map.turns()
        if t.in_road in index and t.out_road in index
    }
    plan = plan_routes(graph, config, covered=driven)
    crossed = collections.Counter(itertools.pairwise(plan.roads))
    coverage = [
        (
            roads[a].to_node,
            roads[a].from_node,
            roads[b].to_node,
            driven.get((a, b), 0),
            crossed[(a, b)],
        )
        for a, b in sorted(graph.turns)
    ]
    parts = split_plan(graph, plan, drives) if plan.roads else []
    sequences = [[roads[p[0]].from_node, *(roads[r].to_node for r in p)] for p in parts if p]
    return PlanResult(plan.length_m, plan.undercovered_turns, sequences, coverage)
