"""Navigation metrics (paper § Learning to Navigate, Experiments): Table 2 and direction accuracy.

Every method is scored on the same footing: a method that predicts points is turned into
per-second speed and steering by ml/trajectory.py, and one that predicts commands into points
by its inverse, before anything here sees it. All trajectories are (N, 7, 2) ego-frame points
(x forward, y left) at t + 1 ... 7 s.

- speed MAE (m/s) and steering MAE (deg) per second 1 ... 7 (Table 2). A step whose true speed
  is under MIN_STEER_SPEED_MPS has no defined direction (a standing car), so it is left out of
  the steering MAE (and only of it);
- ADE / FDE (m), and minADE over K hypotheses for a multi-modal head;
- direction accuracy at intersections: each predicted point, placed in the local frame by the
  car's pose, is measured against every route the car could take from the upcoming node (the
  rest of its road, one turn, the turn's out-road); it is correct when the route the drive
  took is the closest. A second is scored only where the true point itself is closer to the
  taken route than to every other by at least `min_margin_m`: before the node all routes
  share the road, and the paper notes such "borderline points" cannot be told apart;
- `constant_velocity`: the "constant speed, straight ahead" baseline.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from ml.geo import angle_diff_rad, ego_to_world
from ml.roadmap.graph import RoadId, SegmentId, TurnId
from ml.roadmap.map import RoadMap
from ml.trajectory import TRAJ_STEP_S, TRAJ_STEPS, traj_to_speed_steering

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MIN_STEER_SPEED_MPS = 0.5


def constant_velocity(speed_mps: npt.ArrayLike, steps: int = TRAJ_STEPS) -> FloatArray:
    """(N,) current speeds -> (N, steps, 2): straight ahead at that speed, one point a second."""
    v = np.asarray(speed_mps, dtype=np.float64).reshape(-1)
    t_s = TRAJ_STEP_S * np.arange(1, steps + 1)
    out = np.zeros((v.size, steps, 2))
    out[..., 0] = v[:, None] * t_s[None, :]
    return out


def _check_traj(pred_m: FloatArray, true_m: FloatArray) -> None:
    if pred_m.shape != true_m.shape or pred_m.ndim != 3 or pred_m.shape[-1] != 2:
        raise ValueError(f"trajectories must both be (N, K, 2): {pred_m.shape} vs {true_m.shape}")


def command_mae(pred_m: npt.ArrayLike, true_m: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """(N, 7, 2) predicted and true points -> speed MAE (m/s) and steering MAE (deg), (7,) each.

    A second with no scorable example reads NaN.
    """
    p, t = np.asarray(pred_m, dtype=np.float64), np.asarray(true_m, dtype=np.float64)
    _check_traj(p, t)
    p_speed, p_steer = traj_to_speed_steering(p)
    t_speed, t_steer = traj_to_speed_steering(t)
    speed_mae = (
        np.abs(p_speed - t_speed).mean(axis=0) if p.shape[0] else np.full(p.shape[1], np.nan)
    )
    moving = t_speed >= MIN_STEER_SPEED_MPS
    err_deg = np.degrees(np.abs(angle_diff_rad(p_steer, t_steer)))
    count = moving.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        steer_mae = np.where(count > 0, (err_deg * moving).sum(axis=0) / count, np.nan)
    return speed_mae, steer_mae


def displacement_errors(pred_m: npt.ArrayLike, true_m: npt.ArrayLike) -> tuple[float, float]:
    """ADE (mean over points and examples) and FDE (at the last point), metres."""
    p, t = np.asarray(pred_m, dtype=np.float64), np.asarray(true_m, dtype=np.float64)
    _check_traj(p, t)
    if p.shape[0] == 0:
        return math.nan, math.nan
    d = np.hypot(*(p - t).transpose(2, 0, 1))
    return float(d.mean()), float(d[:, -1].mean())


def min_ade(hypotheses_m: npt.ArrayLike, true_m: npt.ArrayLike) -> float:
    """(N, K, 7, 2) hypotheses, (N, 7, 2) truth -> mean over N of the best hypothesis' ADE."""
    h, t = np.asarray(hypotheses_m, dtype=np.float64), np.asarray(true_m, dtype=np.float64)
    if h.ndim != 4 or h.shape[0] != t.shape[0] or h.shape[2:] != t.shape[1:]:
        raise ValueError(f"hypotheses (N, K, 7, 2) vs truth (N, 7, 2): {h.shape}, {t.shape}")
    if h.shape[0] == 0:
        return math.nan
    d = np.linalg.norm(h - t[:, None], axis=-1).mean(axis=-1)  # (N, K)
    return float(d.min(axis=1).mean())


def ego_to_local(traj_m: npt.ArrayLike, poses: npt.ArrayLike) -> FloatArray:
    """(N, 7, 2) ego points, (N, 3) poses (x_m, y_m, heading_rad) -> (N, 7, 2) local frame."""
    t = np.asarray(traj_m, dtype=np.float64)
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    x, y = ego_to_world(t[..., 0], t[..., 1], p[:, :1], p[:, 1:2], p[:, 2:3])
    return np.stack((x, y), axis=-1)


# --------------------------------------------------------------------------- intersections


@dataclass(frozen=True, eq=False)
class IntersectionCase:
    """The routes a car could take from the node ahead, and which one the drive took.

    candidates: one local-frame polyline (M_k, 2) per possible turn (the rest of the in-road
    from the car, the turn, its out-road); correct: the index of the taken one.
    """

    node_id: str
    candidates: tuple[FloatArray, ...]
    turns: tuple[TurnId, ...]
    correct: int

    def __post_init__(self) -> None:
        if len(self.candidates) < 2 or not 0 <= self.correct < len(self.candidates):
            raise ValueError("an intersection case needs >= 2 candidates and a valid index")


@dataclass(frozen=True)
class DirectionConfig:
    approach_m: float = 40.0  # on the in-road this close to its end: "at an intersection"
    min_margin_m: float = 1.0  # the true point must be this much closer to its own route

    def __post_init__(self) -> None:
        if self.approach_m < 0 or self.min_margin_m < 0:
            raise ValueError(f"invalid DirectionConfig {self}")


def _piece(road_map: RoadMap, seg_id: SegmentId, from_arc_m: float = 0.0) -> FloatArray:
    d, xy = road_map.samples(seg_id)
    if from_arc_m <= 0.0:
        return xy
    head = road_map.segments[seg_id].xy_m(np.array([from_arc_m]))
    return np.vstack((head, xy[d > from_arc_m]))


def intersection_case(
    road_map: RoadMap,
    route: Sequence[SegmentId],
    route_index: int,
    arc_m: float,
    config: DirectionConfig | None = None,
) -> IntersectionCase | None:
    """The case of a car on route[route_index] at arc_m (its map-matched place), or None.

    None when the car is not at an intersection (farther than approach_m from the end of its
    road), when the node offers a single way on, or when the route ends before a turn.
    """
    config = config or DirectionConfig()
    cur = route[route_index]
    if isinstance(cur, RoadId):
        if road_map.segments[cur].length_m - arc_m > config.approach_m:
            return None
        nxt = route[route_index + 1] if route_index + 1 < len(route) else None
        if not isinstance(nxt, TurnId):
            return None
        in_road, taken = cur, nxt
        lead = _piece(road_map, cur, arc_m)
        turn_from_m = 0.0
    else:
        in_road, taken = cur.in_road, cur
        lead = np.empty((0, 2))
        turn_from_m = arc_m
    turns = tuple(
        sorted(s for s in road_map.segments if isinstance(s, TurnId) and s.in_road == in_road)
    )
    if len(turns) < 2 or taken not in turns:
        return None
    candidates = []
    for turn in turns:
        # On the turn already, every candidate starts at the same arc: the car's place.
        from_m = min(turn_from_m, road_map.segments[turn].length_m)
        parts = [lead, _piece(road_map, turn, from_m)]
        if turn.out_road in road_map.segments:
            parts.append(_piece(road_map, turn.out_road))
        candidates.append(np.concatenate(parts))
    return IntersectionCase(in_road.to_node, tuple(candidates), turns, turns.index(taken))


def polyline_dist_m(points_m: npt.ArrayLike, polyline_m: npt.ArrayLike) -> FloatArray:
    """(..., 2) points, (M, 2) polyline -> (...,) distance from each point to the polyline."""
    p = np.asarray(points_m, dtype=np.float64)
    line = np.asarray(polyline_m, dtype=np.float64)
    flat = p.reshape(-1, 2)
    if line.shape[0] == 1:
        return np.asarray(np.linalg.norm(flat - line[0], axis=1).reshape(p.shape[:-1]))
    a, v = line[:-1], np.diff(line, axis=0)  # (S, 2)
    length2 = np.maximum((v * v).sum(axis=1), 1e-12)
    t = np.clip(((flat[:, None, :] - a) * v).sum(axis=2) / length2, 0.0, 1.0)  # (P, S)
    foot = a + t[..., None] * v
    d = np.linalg.norm(flat[:, None, :] - foot, axis=2).min(axis=1)
    return np.asarray(d.reshape(p.shape[:-1]))


def direction_hits(
    case: IntersectionCase,
    pred_local_m: npt.ArrayLike,
    true_local_m: npt.ArrayLike,
    min_margin_m: float = DirectionConfig.min_margin_m,
) -> tuple[BoolArray, BoolArray]:
    """One case, (7, 2) predicted and true local points -> (hit (7,), scored (7,)).

    hit: the taken route is (one of) the closest to the predicted point; scored: the true
    point is closer to the taken route than to any other by >= min_margin_m.
    """
    pred = np.asarray(pred_local_m, dtype=np.float64)
    true = np.asarray(true_local_m, dtype=np.float64)
    d_pred = np.stack([polyline_dist_m(pred, c) for c in case.candidates])  # (C, 7)
    d_true = np.stack([polyline_dist_m(true, c) for c in case.candidates])
    others = np.delete(np.arange(len(case.candidates)), case.correct)
    hit = d_pred[case.correct] <= d_pred[others].min(axis=0)
    scored = d_true[case.correct] + min_margin_m <= d_true[others].min(axis=0)
    return hit, scored


def direction_accuracy(hits: npt.ArrayLike, scored: npt.ArrayLike) -> FloatArray:
    """(N, 7) hits and scored masks -> (7,) share of scored points that hit (NaN if none)."""
    h, s = np.asarray(hits, dtype=bool), np.asarray(scored, dtype=bool)
    n = s.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (h & s).sum(axis=0) / n, np.nan)


# --------------------------------------------------------------------------- one method's row


def _floats(a: npt.ArrayLike) -> list[float | None]:
    """JSON-safe list: NaN -> None."""
    return [None if not math.isfinite(float(v)) else round(float(v), 4) for v in np.ravel(a)]


def _num(v: float) -> float | None:
    return None if not math.isfinite(v) else round(v, 4)


@dataclass(frozen=True)
class SubsetMetrics:
    """One method on one subset of test frames (all, or at intersections)."""

    n: int
    speed_mae_mps: list[float | None]
    steer_mae_deg: list[float | None]
    ade_m: float | None
    fde_m: float | None
    min_ade_m: float | None = None


@dataclass(frozen=True)
class NavigationMetrics:
    """A method's row: all frames, the intersection subset, and direction accuracy there."""

    all: SubsetMetrics
    intersection: SubsetMetrics
    direction_acc: list[float | None]
    direction_scored: list[int] = field(default_factory=list)


def subset_metrics(
    pred_m: FloatArray,
    true_m: FloatArray,
    mask: BoolArray,
    hypotheses_m: FloatArray | None = None,
) -> SubsetMetrics:
    p, t = pred_m[mask], true_m[mask]
    speed, steer = command_mae(p, t)
    ade, fde = displacement_errors(p, t)
    mad = min_ade(hypotheses_m[mask], t) if hypotheses_m is not None else None
    return SubsetMetrics(
        n=int(mask.sum()),
        speed_mae_mps=_floats(speed),
        steer_mae_deg=_floats(steer),
        ade_m=_num(ade),
        fde_m=_num(fde),
        min_ade_m=None if mad is None else _num(mad),
    )


def navigation_metrics(
    pred_m: npt.ArrayLike,
    true_m: npt.ArrayLike,
    poses: npt.ArrayLike,
    cases: Sequence[IntersectionCase | None],
    hypotheses_m: npt.ArrayLike | None = None,
    min_margin_m: float = DirectionConfig.min_margin_m,
) -> NavigationMetrics:
    """Score one method on N test frames.

    pred_m, true_m (N, 7, 2) ego points; poses (N, 3) the true poses placing them on the map;
    cases (N,) the frame's IntersectionCase or None; hypotheses_m (N, K, 7, 2) for minADE.
    """
    p = np.asarray(pred_m, dtype=np.float64)
    t = np.asarray(true_m, dtype=np.float64)
    _check_traj(p, t)
    if len(cases) != p.shape[0]:
        raise ValueError(f"{len(cases)} cases for {p.shape[0]} frames")
    hyp = None if hypotheses_m is None else np.asarray(hypotheses_m, dtype=np.float64)
    at_node = np.array([c is not None for c in cases], dtype=bool)
    p_local, t_local = ego_to_local(p, poses), ego_to_local(t, poses)
    hits = np.zeros(p.shape[:2], dtype=bool)
    scored = np.zeros(p.shape[:2], dtype=bool)
    for i, case in enumerate(cases):
        if case is not None:
            hits[i], scored[i] = direction_hits(case, p_local[i], t_local[i], min_margin_m)
    everything = np.ones(p.shape[0], dtype=bool)
    return NavigationMetrics(
        all=subset_metrics(p, t, everything, hyp),
        intersection=subset_metrics(p, t, at_node, hyp),
        direction_acc=_floats(direction_accuracy(hits, scored)),
        direction_scored=[int(v) for v in scored.sum(axis=0)],
    )
