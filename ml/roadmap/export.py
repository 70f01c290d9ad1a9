"""GeoJSON centreline export: the map for people, GIS tools and scoring (DESIGN.md domain notes).

The nets read directed segments; this view is one polyline per physical road. A two-way road's
two directed segments lie a lane apart; drawn twice they read as two roads (and halve a
one-to-one GEO precision), so they are averaged into one line. Two directions farther apart
than PAIR_SEP_M are a divided road (dual carriageway), which OSM and SUMO draw as two ways:
averaged, the line would run down the median, metres from either.

Each line is carried from the node rims on to a hub, so that lines meeting at a node share a
vertex and the exported graph is connected (turn segments are the nets' business, not this
view's). Hubs are the admin's junction centres when they are given: a disc merged from several
junctions (ml.roadmap.graph) then keeps one hub per junction, each road ends at the junction
nearest its rim point, and the junctions are linked as the driven turns pass them, so the short
roads a merged disc swallowed are drawn again. Without junctions a node's hub is the mean of the
road ends at its rim, not the disc centre, which can be off every road of a merged disc.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from ml.geo import LocalFrame
from ml.roadmap.graph import Intersection, RoadId
from ml.roadmap.map import RoadMap

FloatArray = npt.NDArray[np.float64]

# Two directions of one road are a lane or two apart (lane centres 3-7 m); a divided road's
# carriageways are 10 m and more apart. Measured as the mean distance between the two lines.
PAIR_SEP_M = 8.0
PAIR_MID_M = 20.0  # cheap first test on the midpoints before the mean separation


def _resample(xy: FloatArray, n: int) -> FloatArray:
    """n points at equal arc-length fractions of a polyline."""
    s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))))
    f = np.linspace(0.0, s[-1], n)
    return np.asarray(
        np.stack([np.interp(f, s, xy[:, c]) for c in range(2)], axis=1), dtype=np.float64
    )


def _mid(xy: FloatArray) -> FloatArray:
    mid: FloatArray = _resample(xy, 3)[1]
    return mid


def _mean_separation_m(a: FloatArray, b: FloatArray) -> float:
    """Symmetric mean distance of each polyline's vertices to the other's nearest vertex
    (1 m samples, so within half a metre of the distance to the line)."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return 0.5 * float(d.min(axis=1).mean() + d.min(axis=0).mean())


class _Hubs:
    """Where lines end inside each node: one or more hub points per map node."""

    def __init__(
        self,
        road_map: RoadMap,
        shapes: dict[RoadId, FloatArray],
        junctions: Sequence[Intersection] | None,
    ) -> None:
        self.points: dict[str, FloatArray] = {}  # (K, 2) hubs per map node
        self.radii: dict[str, FloatArray] = {}  # (K,) the junction discs, for passing turns
        if junctions:
            centres = np.array([[j.x_m, j.y_m] for j in junctions], dtype=np.float64)
            owner = road_map.nodes.membership(centres)
            ids = road_map.nodes.ids()
            for k, node_id in enumerate(ids):
                mine = np.flatnonzero(owner == k)
                if mine.size:
                    self.points[node_id] = centres[mine]
                    self.radii[node_id] = np.array([junctions[int(i)].radius_m for i in mine])
        ends: dict[str, list[FloatArray]] = {}
        for r, xy in shapes.items():
            ends.setdefault(r.from_node, []).append(xy[0])
            ends.setdefault(r.to_node, []).append(xy[-1])
        for node_id, pts in ends.items():
            if node_id not in self.points:  # no junction given inside this disc
                self.points[node_id] = np.mean(pts, axis=0)[None, :]
                self.radii[node_id] = np.array([road_map.nodes.by_id(node_id).radius_m])

    def nearest(self, node_id: str, xy: FloatArray) -> int:
        """The hub whose junction disc xy lies deepest in (|xy - c| - r least)."""
        depth = np.linalg.norm(self.points[node_id] - xy, axis=1) - self.radii[node_id]
        return int(np.argmin(depth))

    def point(self, node_id: str, k: int) -> FloatArray:
        hub: FloatArray = self.points[node_id][k]
        return hub

    def passed(self, node_id: str, path_xy: FloatArray) -> list[int]:
        """Hubs a path inside the node passes, in order: at each sample, the nearest hub whose
        junction disc contains it (consecutive repeats dropped)."""
        pts, radii = self.points[node_id], self.radii[node_id]
        d = np.linalg.norm(path_xy[:, None, :] - pts[None, :, :], axis=2)
        k = np.argmin(d, axis=1)
        inside = d[np.arange(k.size), k] < radii[k]
        out: list[int] = []
        for h in k[inside].tolist():
            if not out or out[-1] != h:
                out.append(h)
        return out


End = tuple[RoadId, str]  # (road, "from" | "to"): one end of a road, at a node
Link = tuple[str, int, int]  # (node, hub, hub), hub < hub


def _road_hubs(
    road_map: RoadMap, shapes: dict[RoadId, FloatArray], hubs: _Hubs
) -> tuple[dict[End, int], set[Link]]:
    """The hub each road end attaches to, and the hub-to-hub links inside merged nodes.

    A road end at the rim of a merged node attaches to the junction its driven turns reach
    first (the most-driven vote), not simply the nearest one: at a dual carriageway the rim
    point can be nearer the other carriageway's junction. The links are the junction
    sequences the turns pass.
    """
    votes: dict[End, dict[int, int]] = {}
    paths: list[tuple[str, End, list[int], End]] = []
    for turn in road_map.turns():
        node = turn.node
        if hubs.points[node].shape[0] < 2:
            continue
        seq = hubs.passed(node, road_map.samples(turn)[1])
        if not seq:
            continue
        weight = road_map.segments[turn].n_traversals
        a_end, b_end = (turn.in_road, "to"), (turn.out_road, "from")
        for end, h in ((a_end, seq[0]), (b_end, seq[-1])):
            tally = votes.setdefault(end, {})
            tally[h] = tally.get(h, 0) + weight
        paths.append((node, a_end, seq, b_end))
    attach: dict[End, int] = {}
    for r, xy in shapes.items():
        for end, node, p in (((r, "from"), r.from_node, xy[0]), ((r, "to"), r.to_node, xy[-1])):
            count = votes.get(end, {})
            attach[end] = (
                min(count, key=lambda h: (-count[h], h)) if count else hubs.nearest(node, p)
            )
    links: set[Link] = set()
    for node, a_end, seq, b_end in paths:
        full = [attach[a_end], *seq, attach[b_end]]
        for a, b in itertools.pairwise(full):
            if a != b:
                links.add((node, min(a, b), max(a, b)))
    return attach, links


def _reverse_partner(
    r: RoadId, roads: list[RoadId], used: set[RoadId], shapes: dict[RoadId, FloatArray]
) -> RoadId | None:
    for q in roads:
        if q in used or (q.from_node, q.to_node) != (r.to_node, r.from_node):
            continue
        if float(np.hypot(*(_mid(shapes[q]) - _mid(shapes[r])))) >= PAIR_MID_M:
            continue
        if _mean_separation_m(shapes[r], shapes[q]) < PAIR_SEP_M:
            return q
    return None


def centreline_lines_m(
    road_map: RoadMap, junctions: Sequence[Intersection] | None = None
) -> list[tuple[tuple[RoadId, ...], FloatArray]]:
    """(directed roads drawn, polyline (K, 2) local frame) per physical road, deterministic.

    junctions: the admin's node discs before merging (the map's nodes are merged); lines then
    end at their centres. Links between the junctions of one merged node come last, with no
    roads drawn on them.
    """
    roads = road_map.roads()
    shapes = {r: road_map.samples(r)[1] for r in roads}
    hubs = _Hubs(road_map, shapes, junctions)
    attach, links = _road_hubs(road_map, shapes, hubs)
    used: set[RoadId] = set()
    lines: list[tuple[tuple[RoadId, ...], FloatArray]] = []
    for r in roads:
        if r in used:
            continue
        used.add(r)
        xy = shapes[r]
        members: tuple[RoadId, ...] = (r,)
        q = _reverse_partner(r, roads, used, shapes)
        if q is not None:
            used.add(q)
            members = (r, q)
            n = max(xy.shape[0], shapes[q].shape[0])
            xy = 0.5 * (_resample(xy, n) + _resample(shapes[q][::-1], n))
        start = hubs.point(r.from_node, attach[(r, "from")])
        end = hubs.point(r.to_node, attach[(r, "to")])
        lines.append((members, np.vstack((start, xy, end))))
    lines += [((), np.vstack((hubs.point(n, a), hubs.point(n, b)))) for n, a, b in sorted(links)]
    return lines


def centreline_geojson(
    road_map: RoadMap, frame: LocalFrame, junctions: Sequence[Intersection] | None = None
) -> dict[str, Any]:
    """FeatureCollection of WGS84 LineStrings (RFC 7946: lon, lat), one per physical road."""
    features = []
    for members, line in centreline_lines_m(road_map, junctions):
        lat, lon = frame.to_wgs84(line[:, 0], line[:, 1])
        coords = [[round(float(x), 7), round(float(y), 7)] for x, y in zip(lon, lat, strict=True)]
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": coords},
                "properties": {
                    "roads": [str(m) for m in members],
                    "two_way": len(members) == 2,
                    "length_m": round(float(np.sum(np.hypot(*np.diff(line, axis=0).T))), 2),
                },
            }
        )
    return {"type": "FeatureCollection", "features": features}
