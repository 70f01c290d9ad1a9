"""A hand-made road map with one junction, and synthetic net output maps along a route on it.

Nodes A (-110, 0), B (0, 0) the junction, C (0, 110) north, D (0, -110) south, radius 10 m.
Segments: road A>B east along y = 0; at B a left turn onto B>C (north along x = 0) and a right
turn onto B>D (south); and the way back B>A, 3 m north of A>B, pointing west (a two-way road's
other direction, which only the heading tells apart). Built from geometry (no fitting of
tracks), so the tests run in milliseconds.
"""

from __future__ import annotations

import math

import numpy as np

from ml.poly import fit_poly
from ml.roadmap.graph import Intersection, NodeIndex, RoadId, SegmentId, TurnId
from ml.roadmap.map import RoadMap, Segment
from ml.roadmap.raster import AreaRaster

AB = RoadId("A", "B")
BA = RoadId("B", "A")
BC = RoadId("B", "C")
BD = RoadId("B", "D")
LEFT = TurnId(AB, BC)
RIGHT = TurnId(AB, BD)
TO_C = (AB, LEFT, BC)
TO_D = (AB, RIGHT, BD)
RADIUS_PX = 5.0


def _segment(seg_id: SegmentId, d_m: np.ndarray, xy_m: np.ndarray, degree: int) -> Segment:
    length = float(d_m[-1])
    poly = fit_poly(d_m, xy_m, degree, t0_s=0.5 * length, scale_s=0.5 * length)
    return Segment(seg_id, length, poly, n_traversals=1, n_samples=int(d_m.size))


def _line(seg_id: SegmentId, a: tuple[float, float], b: tuple[float, float]) -> Segment:
    length = math.dist(a, b)
    d = np.linspace(0.0, length, 50)
    f = (d / length)[:, None]
    xy = np.array(a) + f * (np.array(b) - np.array(a))
    return _segment(seg_id, d, xy, 1)


def _arc(
    seg_id: SegmentId, centre: tuple[float, float], radius_m: float, th0: float, th1: float
) -> Segment:
    th = np.linspace(th0, th1, 60)
    xy = np.stack((centre[0] + radius_m * np.cos(th), centre[1] + radius_m * np.sin(th)), axis=1)
    d = np.abs(th - th0) * radius_m
    return _segment(seg_id, d, xy, 7)


def road_map() -> RoadMap:
    nodes = NodeIndex.build(
        [
            Intersection("A", -110.0, 0.0, 10.0),
            Intersection("B", 0.0, 0.0, 10.0),
            Intersection("C", 0.0, 110.0, 10.0),
            Intersection("D", 0.0, -110.0, 10.0),
        ]
    )
    segs = [
        _line(AB, (-100.0, 0.0), (-10.0, 0.0)),
        _line(BA, (-10.0, 3.0), (-100.0, 3.0)),
        _arc(LEFT, (-10.0, 10.0), 10.0, -math.pi / 2, 0.0),
        _arc(RIGHT, (-10.0, -10.0), 10.0, math.pi / 2, 0.0),
        _line(BC, (0.0, 10.0), (0.0, 100.0)),
        _line(BD, (0.0, -10.0), (0.0, -100.0)),
    ]
    return RoadMap(nodes, {s.seg_id: s for s in segs})


def grid() -> AreaRaster:
    """The net's output grid: 1 px = 1 m over x -130 ... 30, y -130 ... 130."""
    return AreaRaster(np.zeros((261, 161), dtype=np.uint8), -130.0, 130.0, 1.0)


def along(
    rm: RoadMap, route: tuple[SegmentId, ...], dist_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[SegmentId]]:
    """Poses at distances from the start of route[0]: xy (N, 2), heading (N,), segment."""
    xy, heading, seg_of = [], [], []
    for d in np.asarray(dist_m, dtype=np.float64):
        rest = float(d)
        for k, seg_id in enumerate(route):
            seg = rm.segments[seg_id]
            if rest <= seg.length_m or k == len(route) - 1:
                s = min(rest, seg.length_m)
                xy.append(seg.xy_m(s))
                t = seg.tangent(s)
                heading.append(math.atan2(float(t[1]), float(t[0])))
                seg_of.append(seg_id)
                break
            rest -= seg.length_m
    return np.array(xy), np.array(heading), seg_of


def dot_maps(
    area: AreaRaster, xy_m: np.ndarray, heading_rad: np.ndarray, radius_px: float = RADIUS_PX
) -> tuple[np.ndarray, np.ndarray]:
    """Anti-aliased dot and half-dot maps (N, H, W) centred on each pose (the net's target)."""
    rows, cols = np.mgrid[0 : area.height_px, 0 : area.width_px].astype(np.float64)
    dots, halves = [], []
    for p, h in zip(xy_m, heading_rad, strict=True):
        c, r = area.to_px(p)
        dist = np.hypot(cols - c, rows - r)
        dot = np.clip(radius_px + 0.5 - dist, 0.0, 1.0)
        # Ahead of the centre along the heading; rows go south, so the row step is -sin.
        ahead = (cols - c) * math.cos(h) - (rows - r) * math.sin(h)
        dots.append(dot)
        halves.append(dot * (ahead > 1e-9))
    return np.array(dots), np.array(halves)
