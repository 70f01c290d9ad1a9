"""The analytical map: fitted segments and the nodes they join (paper § Analytical Map
Representation).

One segment per road direction and one per turn at a node, each a polynomial xy(d) of the
distance d from its start. Built by ml.roadmap.fit (buckets and least-squares fits) and
ml.roadmap.align (pass alignment, pinned joins, build_map); read by everything downstream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ml.poly import Poly
from ml.roadmap.graph import NodeIndex, RoadId, SegmentId, TurnId

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Segment:
    """A fitted segment: xy(d) = poly(d) for d in [0, length_m]; samples every step."""

    seg_id: SegmentId
    length_m: float
    poly: Poly  # coef (degree+1, 2): x and y columns
    n_traversals: int
    n_samples: int

    @property
    def degree(self) -> int:
        return self.poly.degree

    def sample_d_m(self, step_m: float) -> FloatArray:
        n = max(math.ceil(self.length_m / step_m), 1)
        return np.linspace(0.0, self.length_m, n + 1)

    def xy_m(self, d_m: npt.ArrayLike) -> FloatArray:
        return self.poly(d_m)

    def tangent(self, d_m: npt.ArrayLike) -> FloatArray:
        """Unit direction of travel at d_m, (..., 2)."""
        t = self.poly(d_m, derivative=1)
        return np.asarray(t / np.linalg.norm(t, axis=-1, keepdims=True), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class RoadMap:
    """Fitted segments plus the nodes they join; the paper's analytical map."""

    nodes: NodeIndex
    segments: dict[SegmentId, Segment]
    sample_step_m: float = 1.0

    def roads(self) -> list[RoadId]:
        return sorted(s for s in self.segments if isinstance(s, RoadId))

    def turns(self) -> list[TurnId]:
        return sorted(s for s in self.segments if isinstance(s, TurnId))

    def samples(self, seg_id: SegmentId) -> tuple[FloatArray, FloatArray]:
        """(d_m (K,), xy_m (K, 2)) every sample_step_m along the segment."""
        seg = self.segments[seg_id]
        d = seg.sample_d_m(self.sample_step_m)
        return d, seg.xy_m(d)


def successors(seg_id: SegmentId, segments: dict[SegmentId, Segment]) -> list[SegmentId]:
    """Segments that continue seg_id (driven turns after a road; the out-road after a turn)."""
    if isinstance(seg_id, TurnId):
        return [seg_id.out_road] if seg_id.out_road in segments else []
    return sorted((s for s in segments if isinstance(s, TurnId) and s.in_road == seg_id), key=str)


def predecessors(seg_id: SegmentId, segments: dict[SegmentId, Segment]) -> list[SegmentId]:
    if isinstance(seg_id, TurnId):
        return [seg_id.in_road] if seg_id.in_road in segments else []
    return sorted((s for s in segments if isinstance(s, TurnId) and s.out_road == seg_id), key=str)
