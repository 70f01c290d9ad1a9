"""Projection onto the map: point (+ heading) -> segment, arc length, lateral offset.

Vectorised for many points (localization post-processing, the paper's direction-accuracy
metric in § Learning to Navigate). The map is queried as its 1 m sampled polylines; a chord of
1 m under a road curvature radius of >= 10 m departs from the polynomial by < 1.3 cm, below the
fits' own error, so projecting onto chords instead of solving on the polynomial costs nothing.

A heading, when given, rules out pieces pointing the other way (the two directions of a road,
or the turns at a node): both lie within metres of a point, and only the heading tells them
apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from ml.geo import angle_diff_rad
from ml.roadmap.graph import SegmentId
from ml.roadmap.map import RoadMap

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class ProjectConfig:
    max_heading_diff_rad: float = math.radians(60.0)
    max_dist_m: float = 30.0  # farther than this from every piece: not on the map
    candidates: int = 64  # nearest pieces examined per point

    def __post_init__(self) -> None:
        if not (0 < self.max_heading_diff_rad <= math.pi and self.max_dist_m > 0):
            raise ValueError(f"invalid ProjectConfig {self}")
        if self.candidates < 1:
            raise ValueError("ProjectConfig.candidates must be >= 1")


@dataclass(frozen=True, eq=False)
class Projection:
    """Per point (N,): segment index into MapProjector.seg_ids (-1 if invalid), arc length
    from the segment start arc_m, signed lateral offset lateral_m (left of travel > 0),
    distance dist_m, the segment's heading there heading_rad, and valid."""

    segment: IntArray
    arc_m: FloatArray
    lateral_m: FloatArray
    dist_m: FloatArray
    heading_rad: FloatArray
    valid: BoolArray


@dataclass(frozen=True, eq=False)
class MapProjector:
    seg_ids: tuple[SegmentId, ...]
    start_m: FloatArray  # (M, 2) chord starts
    vec_m: FloatArray  # (M, 2) chord vectors
    piece_seg: IntArray  # (M,)
    piece_s0_m: FloatArray  # (M,) arc length of the chord start
    tree: cKDTree
    config: ProjectConfig

    @classmethod
    def build(cls, road_map: RoadMap, config: ProjectConfig | None = None) -> MapProjector:
        seg_ids = tuple(sorted(road_map.segments, key=str))
        starts, vecs, segs, s0 = [], [], [], []
        for k, seg_id in enumerate(seg_ids):
            d, xy = road_map.samples(seg_id)
            starts.append(xy[:-1])
            vecs.append(np.diff(xy, axis=0))
            segs.append(np.full(d.size - 1, k, dtype=np.int64))
            s0.append(d[:-1])
        start = np.concatenate(starts)
        vec = np.concatenate(vecs)
        return cls(
            seg_ids,
            start,
            vec,
            np.concatenate(segs),
            np.concatenate(s0),
            cKDTree(start + 0.5 * vec),
            config or ProjectConfig(),
        )

    def project(self, xy_m: npt.ArrayLike, heading_rad: npt.ArrayLike | None = None) -> Projection:
        """(N, 2) points, optional (N,) headings (rad CCW from x) -> Projection."""
        p = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        k = min(self.config.candidates, self.start_m.shape[0])
        _, idx = self.tree.query(p, k=k)
        idx = np.asarray(idx, dtype=np.int64).reshape(p.shape[0], k)
        a, v = self.start_m[idx], self.vec_m[idx]  # (N, k, 2)
        length2 = np.maximum(np.sum(v * v, axis=2), 1e-12)
        t = np.clip(np.sum((p[:, None, :] - a) * v, axis=2) / length2, 0.0, 1.0)
        foot = a + t[..., None] * v
        off = p[:, None, :] - foot
        dist = np.hypot(off[..., 0], off[..., 1])
        piece_heading = np.arctan2(v[..., 1], v[..., 0])
        cost = dist.copy()
        if heading_rad is not None:
            h = np.asarray(heading_rad, dtype=np.float64).reshape(-1, 1)
            wrong = np.abs(angle_diff_rad(piece_heading, h)) > self.config.max_heading_diff_rad
            cost[wrong] = np.inf
        best = np.argmin(cost, axis=1)
        rows = np.arange(p.shape[0])
        chosen = idx[rows, best]
        d_best = dist[rows, best]
        valid = np.isfinite(cost[rows, best]) & (d_best <= self.config.max_dist_m)
        vb = v[rows, best]
        cross = vb[:, 0] * off[rows, best, 1] - vb[:, 1] * off[rows, best, 0]
        lateral = np.sign(cross) * d_best
        arc = self.piece_s0_m[chosen] + t[rows, best] * np.sqrt(length2[rows, best])
        return Projection(
            segment=np.where(valid, self.piece_seg[chosen], -1).astype(np.int64),
            arc_m=np.where(valid, arc, np.nan),
            lateral_m=np.where(valid, lateral, np.nan),
            dist_m=np.where(valid, d_best, np.nan),
            heading_rad=np.where(valid, piece_heading[rows, best], np.nan),
            valid=valid,
        )
