"""GeoJSON centreline export: the map for people, GIS tools and scoring (DESIGN.md domain notes).

The nets read directed segments; this view is one polyline per physical road. A two-way road's
two directed segments lie a lane apart; drawn twice they read as two roads (and halve a
one-to-one GEO precision), so they are averaged into one line. Each line is carried from the
node rims on to the node centres, so that lines meeting at a node share a vertex and the
exported graph is connected (turn segments are the nets' business, not this view's). The hub
of a node is the mean of the road ends at its rim, not the disc centre: a disc merged from
several junctions (ml.roadmap.graph) can have its centre off every road.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from ml.geo import LocalFrame
from ml.roadmap.graph import RoadId
from ml.roadmap.segments import RoadMap

FloatArray = npt.NDArray[np.float64]

PAIR_SEP_M = 20.0  # the two directions of one road: midpoints closer than this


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


def _hubs(road_map: RoadMap, shapes: dict[RoadId, FloatArray]) -> dict[str, FloatArray]:
    ends: dict[str, list[FloatArray]] = {}
    for r, xy in shapes.items():
        ends.setdefault(r.from_node, []).append(xy[0])
        ends.setdefault(r.to_node, []).append(xy[-1])
    return {n: np.mean(pts, axis=0) for n, pts in ends.items()}


def centreline_lines_m(road_map: RoadMap) -> list[tuple[tuple[RoadId, ...], FloatArray]]:
    """(directed roads drawn, polyline (K, 2) local frame) per physical road, deterministic."""
    roads = road_map.roads()
    shapes = {r: road_map.samples(r)[1] for r in roads}
    hubs = _hubs(road_map, shapes)
    used: set[RoadId] = set()
    lines: list[tuple[tuple[RoadId, ...], FloatArray]] = []
    for r in roads:
        if r in used:
            continue
        used.add(r)
        xy = shapes[r]
        members: tuple[RoadId, ...] = (r,)
        reverse = [
            q
            for q in roads
            if q not in used
            and (q.from_node, q.to_node) == (r.to_node, r.from_node)
            and float(np.hypot(*(_mid(shapes[q]) - _mid(xy)))) < PAIR_SEP_M
        ]
        if reverse:
            q = reverse[0]
            used.add(q)
            members = (r, q)
            n = max(xy.shape[0], shapes[q].shape[0])
            xy = 0.5 * (_resample(xy, n) + _resample(shapes[q][::-1], n))
        line = np.vstack((hubs[r.from_node], xy, hubs[r.to_node]))
        lines.append((members, line))
    return lines


def centreline_geojson(road_map: RoadMap, frame: LocalFrame) -> dict[str, Any]:
    """FeatureCollection of WGS84 LineStrings (RFC 7946: lon, lat), one per physical road."""
    features = []
    for members, line in centreline_lines_m(road_map):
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
