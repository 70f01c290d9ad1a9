"""The town: a SUMO road network plus extruded buildings, and its paper-style road graph.

Frames: the SUMO net frame is the local metric frame (x east, y north, metres; UTM + the net's
offset for OSM towns). `Town.to_lonlat` converts to WGS84 once, at the boundary.

Graph (paper § Creating the Dataset and the Map): nodes are intersections (and dead ends);
a directed road is the chain of SUMO edges between two nodes; a turn is a pair of directed
roads connected at a node (the paper's "pair edge").
"""

from __future__ import annotations

import gzip
import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ml.roadmap.planning import RoadGraph, largest_strong_component

DATA_DIR = Path(__file__).parent / "data"
DEFAULT_NET = DATA_DIR / "helsinki.net.xml.gz"
DEFAULT_BUILDINGS = DATA_DIR / "helsinki_buildings.json.gz"

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SumoEdge:
    edge_id: str
    from_node: str
    to_node: str
    shape_m: FloatArray  # (N, 2) centre of the driving lanes, in travel direction
    lane_count: int
    lane_width_m: float
    speed_limit_mps: float
    length_m: float
    name: str


@dataclass(frozen=True)
class Building:
    footprint_m: FloatArray  # (K, 2) polygon, not closed
    height_m: float
    height_source: str  # "height" | "levels" | "sampled"


@dataclass(frozen=True)
class Road:
    """A directed road between two graph nodes, made of consecutive SUMO edges."""

    road_id: int
    from_node: str
    to_node: str
    edge_ids: tuple[str, ...]
    shape_m: FloatArray  # (N, 2)
    length_m: float


@dataclass
class Town:
    net_path: Path
    proj_parameter: str  # "" for procedural towns (no geodetic frame; an origin is used)
    net_offset_m: tuple[float, float]
    origin_lonlat_deg: tuple[float, float]
    edges: dict[str, SumoEdge]
    connections: set[tuple[str, str]]  # (from edge, to edge) allowed by the net
    junctions_m: dict[str, tuple[float, float]]
    junction_shapes_m: dict[str, FloatArray]  # (K, 2) paved area of each junction
    buildings: list[Building]
    roads: list[Road] = field(default_factory=list)
    graph: RoadGraph | None = None

    def to_lonlat(self, x_m: FloatArray, y_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Net frame -> WGS84 degrees (lon, lat)."""
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        if self.proj_parameter:
            import pyproj

            proj = pyproj.Proj(self.proj_parameter)
            lon, lat = proj(
                x - self.net_offset_m[0], y - self.net_offset_m[1], inverse=True, errcheck=True
            )
            return np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)
        lon0, lat0 = self.origin_lonlat_deg
        lat = lat0 + np.degrees(y / 6_371_008.8)
        lon = lon0 + np.degrees(x / (6_371_008.8 * math.cos(math.radians(lat0))))
        return lon, lat

    def to_xy(self, lon_deg: FloatArray, lat_deg: FloatArray) -> tuple[FloatArray, FloatArray]:
        """WGS84 degrees -> net frame metres (inverse of to_lonlat)."""
        lon = np.asarray(lon_deg, dtype=np.float64)
        lat = np.asarray(lat_deg, dtype=np.float64)
        if self.proj_parameter:
            import pyproj

            x, y = pyproj.Proj(self.proj_parameter)(lon, lat)
            return (
                np.asarray(x, dtype=np.float64) + self.net_offset_m[0],
                np.asarray(y, dtype=np.float64) + self.net_offset_m[1],
            )
        lon0, lat0 = self.origin_lonlat_deg
        y = np.radians(lat - lat0) * 6_371_008.8
        x = np.radians(lon - lon0) * 6_371_008.8 * math.cos(math.radians(lat0))
        return x, y

    @property
    def intersections(self) -> list[str]:
        assert self.graph is not None
        return [n for n in self.graph.nodes if self.graph.degree(n) >= 3]


def _floats(shape: str) -> FloatArray:
    return np.array([[float(v) for v in p.split(",")] for p in shape.split()], dtype=np.float64)


def _read_xml(path: Path) -> ET.Element:
    if path.suffix == ".gz":
        with gzip.open(path, "rb") as f:
            return ET.parse(f).getroot()
    return ET.parse(path).getroot()


def _parse_edge(edge: ET.Element) -> SumoEdge:
    lanes = edge.findall("lane")
    shapes = [_floats(lane.get("shape", "")) for lane in lanes]
    # The driving centre is the mean of the lanes' centre lines when they have equal length
    # (they do after netconvert), else the middle lane.
    if all(len(s) == len(shapes[0]) for s in shapes):
        centre = np.mean(np.stack(shapes), axis=0)
    else:
        centre = shapes[len(shapes) // 2]
    width = float(lanes[0].get("width", "3.2"))
    return SumoEdge(
        edge_id=str(edge.get("id")),
        from_node=str(edge.get("from")),
        to_node=str(edge.get("to")),
        shape_m=centre,
        lane_count=len(lanes),
        lane_width_m=width,
        speed_limit_mps=float(lanes[0].get("speed", "13.89")),
        length_m=float(lanes[0].get("length", "0")),
        name=edge.get("name", ""),
    )


def load_town(
    net_path: Path = DEFAULT_NET,
    buildings_path: Path | None = DEFAULT_BUILDINGS,
    buildings: list[Building] | None = None,
) -> Town:
    """Read a SUMO net (+ a buildings JSON) and derive the road graph."""
    root = _read_xml(net_path)
    loc = root.find("location")
    offset = (0.0, 0.0)
    proj = ""
    if loc is not None:
        ox, oy = (float(v) for v in loc.get("netOffset", "0,0").split(","))
        offset = (ox, oy)
        proj_raw = loc.get("projParameter", "!")
        proj = "" if proj_raw == "!" else proj_raw
    edges = {
        e.edge_id: e
        for e in (_parse_edge(el) for el in root.iter("edge") if el.get("function") != "internal")
    }
    connections = {
        (str(c.get("from")), str(c.get("to")))
        for c in root.iter("connection")
        if c.get("from") in edges and c.get("to") in edges
    }
    junctions = {
        str(j.get("id")): (float(j.get("x", "0")), float(j.get("y", "0")))
        for j in root.iter("junction")
        if j.get("type") != "internal"
    }
    shapes = {
        str(j.get("id")): _floats(j.get("shape", ""))
        for j in root.iter("junction")
        if j.get("type") != "internal" and len(j.get("shape", "").split()) >= 3
    }
    blds = buildings if buildings is not None else _load_buildings(buildings_path)
    town = Town(
        net_path=net_path,
        proj_parameter=proj,
        net_offset_m=offset,
        origin_lonlat_deg=(24.94, 60.17),
        edges=edges,
        connections=connections,
        junctions_m=junctions,
        junction_shapes_m=shapes,
        buildings=blds,
    )
    if proj:
        cx, cy = np.mean(np.array(list(junctions.values())), axis=0)
        lon, lat = town.to_lonlat(np.array([cx]), np.array([cy]))
        town.origin_lonlat_deg = (float(lon[0]), float(lat[0]))
    roads = _chain_roads(edges, connections)
    keep = largest_strong_component(_road_graph(roads, connections))
    town.roads = [
        Road(i, r.from_node, r.to_node, r.edge_ids, r.shape_m, r.length_m)
        for i, r in enumerate(r for r in roads if r.road_id in keep)
    ]
    town.graph = _road_graph(town.roads, connections)
    return town


def _load_buildings(path: Path | None) -> list[Building]:
    if path is None or not path.exists():
        return []
    with gzip.open(path, "rt", encoding="utf-8") as f:
        doc: dict[str, Any] = json.load(f)
    return [
        Building(
            footprint_m=np.array(b["footprint_m"], dtype=np.float64),
            height_m=float(b["height_m"]),
            height_source=str(b["height_source"]),
        )
        for b in doc["buildings"]
    ]


def _node_degrees(edges: dict[str, SumoEdge]) -> dict[str, int]:
    """Undirected neighbour count per junction: 2 means a mere bend or split of one road."""
    neighbours: dict[str, set[str]] = {}
    for e in edges.values():
        neighbours.setdefault(e.from_node, set()).add(e.to_node)
        neighbours.setdefault(e.to_node, set()).add(e.from_node)
    return {n: len(s) for n, s in neighbours.items()}


def _chain_roads(edges: dict[str, SumoEdge], connections: set[tuple[str, str]]) -> list[Road]:
    """Join SUMO edges through degree-2 junctions into directed roads between graph nodes."""
    degree = _node_degrees(edges)
    is_node = {n: d != 2 for n, d in degree.items()}
    successors: dict[str, list[str]] = {}
    for a, b in sorted(connections):
        successors.setdefault(a, []).append(b)
    roads: list[Road] = []
    for start in sorted(edges):
        if not is_node[edges[start].from_node]:
            continue
        chain = [start]
        while not is_node[edges[chain[-1]].to_node]:
            # Through a bend node: continue straight on (not the U-turn back).
            back = edges[chain[-1]].from_node
            nxt = [s for s in successors.get(chain[-1], []) if edges[s].to_node != back]
            if not nxt or nxt[0] in chain:
                break
            chain.append(nxt[0])
        shape = np.concatenate(
            [edges[chain[0]].shape_m] + [edges[c].shape_m[1:] for c in chain[1:]]
        )
        roads.append(
            Road(
                road_id=len(roads),
                from_node=edges[chain[0]].from_node,
                to_node=edges[chain[-1]].to_node,
                edge_ids=tuple(chain),
                shape_m=shape,
                length_m=float(sum(edges[c].length_m for c in chain)),
            )
        )
    return roads


def _road_graph(roads: list[Road], connections: set[tuple[str, str]]) -> RoadGraph:
    turns = {
        (a.road_id, b.road_id)
        for a in roads
        for b in roads
        if a.to_node == b.from_node and (a.edge_ids[-1], b.edge_ids[0]) in connections
    }
    return RoadGraph(
        road_from={r.road_id: r.from_node for r in roads},
        road_to={r.road_id: r.to_node for r in roads},
        road_length_m={r.road_id: r.length_m for r in roads},
        turns=frozenset(turns),
    )


def town_stats(town: Town) -> dict[str, float | int]:
    assert town.graph is not None
    return {
        "intersections": len(town.intersections),
        "graph_nodes": len(town.graph.nodes),
        "directed_roads": len(town.roads),
        "sumo_edges": len(town.edges),
        "road_km": round(sum(r.length_m for r in town.roads) / 1000.0, 2),
        "centreline_km": round(centreline_length_m(town) / 1000.0, 2),
        "turns": len(town.graph.turns),
        "buildings": len(town.buildings),
    }


# Two directed roads between the same nodes are one physical road when their lines lie this
# close on average (opposite lanes are a few metres apart; parallel streets are tens).
_SAME_ROAD_M = 12.0
_RESAMPLE_POINTS = 64


def _resample(line: FloatArray, n: int = _RESAMPLE_POINTS) -> FloatArray:
    seg = np.hypot(*np.diff(line, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])], axis=1)


def centreline_roads(town: Town) -> list[FloatArray]:
    """One polyline per physical road (DESIGN.md domain note): a two-way road once, on the
    middle of its two directions, and every line ending at its junctions' centres, so the
    lines of a network meet at shared points like a real road graph."""
    groups: list[tuple[tuple[str, str], list[FloatArray]]] = []
    for road in town.roads:
        a, b = sorted((road.from_node, road.to_node))
        line = road.shape_m if road.from_node == a else road.shape_m[::-1]
        line = _resample(line)
        for key, members in groups:
            if key == (a, b) and np.mean(np.hypot(*(members[0] - line).T)) < _SAME_ROAD_M:
                members.append(line)
                break
        else:
            groups.append(((a, b), [line]))
    lines: list[FloatArray] = []
    for (a, b), members in groups:
        middle = np.mean(members, axis=0)
        ends = np.array([town.junctions_m[a]]), np.array([town.junctions_m[b]])
        lines.append(np.concatenate([ends[0], middle, ends[1]]))
    return lines


def centreline_length_m(town: Town) -> float:
    return float(sum(np.sum(np.hypot(*np.diff(line, axis=0).T)) for line in centreline_roads(town)))
