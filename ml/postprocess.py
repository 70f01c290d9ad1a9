"""From the localization net's output maps to poses, paper § Learning to Localize.

Decoding (Segmentation, Ours1, Ours2):

- ``decode_dot``: the dot map is thresholded and split into connected components; a component
  counts only when its area is 25-175 % of the perfect dot's (pi r^2; paper § Experiments). Its
  centre is the probability-weighted centroid. No valid component: no response. Several valid
  ones: the one with the largest probability mass (sum of its pixels' probabilities) wins, the
  "most confident" blob; a larger blob of equally sure pixels has the larger mass, so this is
  also the larger one when confidences are alike.
- ``decode_heading``: the orientation is "the vector connecting the center of the dot on the
  first map with the center of the half-dot on the second" (paper § Localization by
  Segmentation). The half-dot is the half of the disc towards the heading, so its centroid lies
  4 r / (3 pi) from the dot's centre; image rows go south, so the pixel vector is turned into
  metres through the grid's transform (``ml.roadmap.raster.AreaRaster``) before the angle.

Ours3 (``project_and_smooth``): every estimate replaced by its projection onto the closest map
segment (the paper's "we first project a location onto every segment, then replace it with its
projection on the closest segment"), then "time smoothing of the position by locally fitting
time polynomials" over the recent estimates of the same drive, causal (past and current frames
only), which also fills the frames without a dot: 100 % response.

The sequence filter on the road graph (Ours4) is in ``ml.postprocess_filter``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from ml.poly import fit_poly
from ml.roadmap.map import RoadMap
from ml.roadmap.project import MapProjector, ProjectConfig

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

# The half-disc's centroid lies this many radii from the disc's centre, towards the heading.
HALF_DOT_CENTROID_R = 4.0 / (3.0 * math.pi)


class PixelGrid(Protocol):
    """A map image's pixel <-> metre transform; ``ml.roadmap.raster.AreaRaster`` is one.

    Pixels are (col, row) with rows going south; metres are the local frame (x east, y north).
    """

    @property
    def px_per_m(self) -> float: ...

    def to_px(self, xy_m: npt.ArrayLike) -> FloatArray: ...

    def to_m(self, px: npt.ArrayLike) -> FloatArray: ...


# --------------------------------------------------------------------------- blobs


@dataclass(frozen=True)
class Blob:
    """One connected component of a thresholded probability map.

    col, row: probability-weighted centroid (px); area_px: pixel count; mass: sum of its
    probabilities; valid: its area is within the decoder's limits.
    """

    col: float
    row: float
    area_px: int
    mass: float
    valid: bool


def find_blobs(
    prob: npt.ArrayLike,
    perfect_area_px: float,
    threshold: float = 0.5,
    min_area_frac: float = 0.25,
    max_area_frac: float = 1.75,
) -> list[Blob]:
    """All components of prob (H, W) >= threshold, largest mass first, each marked valid when
    its area is within [min_area_frac, max_area_frac] x perfect_area_px (8-connectivity)."""
    p = np.asarray(prob, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"prob must be (H, W), got shape {p.shape}")
    if not (perfect_area_px > 0 and 0 <= min_area_frac <= max_area_frac):
        raise ValueError("perfect_area_px must be > 0 and 0 <= min_area_frac <= max_area_frac")
    mask = (p >= threshold).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return []
    flat = labels.ravel()
    weight = np.where(flat > 0, p.ravel(), 0.0)
    rows, cols = np.divmod(np.arange(flat.size), p.shape[1])
    mass = np.bincount(flat, weight, minlength=n)
    sum_col = np.bincount(flat, weight * cols, minlength=n)
    sum_row = np.bincount(flat, weight * rows, minlength=n)
    lo, hi = min_area_frac * perfect_area_px, max_area_frac * perfect_area_px
    blobs = []
    for k in range(1, n):
        area = int(stats[k, cv2.CC_STAT_AREA])
        m = float(mass[k])
        if m <= 0:  # threshold 0 with zero probabilities: no weight to place a centre
            continue
        blobs.append(
            Blob(
                col=float(sum_col[k] / m),
                row=float(sum_row[k] / m),
                area_px=area,
                mass=m,
                valid=lo <= area <= hi,
            )
        )
    blobs.sort(key=lambda b: (-b.mass, -b.area_px, b.row, b.col))
    return blobs


def decode_dot(
    prob: npt.ArrayLike,
    radius_px: float,
    threshold: float = 0.5,
    min_area_frac: float = 0.25,
    max_area_frac: float = 1.75,
) -> tuple[float, float] | None:
    """The dot's centre (col, row) in prob (H, W), or None (no response).

    Only components of 25-175 % of pi radius_px^2 count; of several, the largest probability
    mass wins (module docstring).
    """
    if radius_px <= 0:
        raise ValueError("radius_px must be > 0")
    blobs = find_blobs(prob, math.pi * radius_px**2, threshold, min_area_frac, max_area_frac)
    best = next((b for b in blobs if b.valid), None)
    return None if best is None else (best.col, best.row)


def _pixel_vector_heading_rad(
    from_px: tuple[float, float], to_px: tuple[float, float], grid: PixelGrid | None
) -> float:
    """Heading (rad CCW from x east) of the vector from_px -> to_px, in the map frame."""
    if grid is not None:
        a, b = grid.to_m(np.array(from_px)), grid.to_m(np.array(to_px))
        dx, dy = float(b[0] - a[0]), float(b[1] - a[1])
    else:
        # Rows go south: a step down the image is a step south (-y).
        dx, dy = to_px[0] - from_px[0], -(to_px[1] - from_px[1])
    return math.atan2(dy, dx)


def decode_heading(
    dot_prob: npt.ArrayLike,
    half_prob: npt.ArrayLike,
    radius_px: float,
    grid: PixelGrid | None = None,
    threshold: float = 0.5,
    min_area_frac: float = 0.25,
    max_area_frac: float = 1.75,
    dot_px: tuple[float, float] | None = None,
    min_offset_frac: float = 0.15,
) -> float | None:
    """Heading (rad CCW from x east) from the dot's centre to the half-dot's, or None.

    The half-dot's area limits are taken on the perfect half disc (pi r^2 / 2). Of several
    valid half-dots, the one whose centre is nearest the expected 4 r / (3 pi) from the dot
    wins: a half-dot far from the dot belongs to another hypothesis. None when there is no dot
    (pass ``dot_px`` to reuse one already decoded), no valid half-dot within 2 r of it, or the
    two centres are closer than min_offset_frac x r (the direction would be noise).
    """
    if dot_px is None:
        dot_px = decode_dot(dot_prob, radius_px, threshold, min_area_frac, max_area_frac)
    if dot_px is None:
        return None
    halves = find_blobs(
        half_prob, 0.5 * math.pi * radius_px**2, threshold, min_area_frac, max_area_frac
    )
    expected = HALF_DOT_CENTROID_R * radius_px
    best: tuple[float, Blob] | None = None
    for h in halves:
        dist = math.hypot(h.col - dot_px[0], h.row - dot_px[1])
        if not h.valid or dist > 2.0 * radius_px or dist < min_offset_frac * radius_px:
            continue
        score = abs(dist - expected)
        if best is None or score < best[0]:
            best = (score, h)
    if best is None:
        return None
    return _pixel_vector_heading_rad(dot_px, (best[1].col, best[1].row), grid)


# --------------------------------------------------------------------------- per frame


@dataclass(frozen=True)
class Estimate:
    """One frame's pose estimate in the local frame; heading_rad is NaN when not heading_valid,
    x_m and y_m NaN when not valid."""

    x_m: float
    y_m: float
    heading_rad: float
    valid: bool
    heading_valid: bool


@dataclass(frozen=True, eq=False)
class Estimates:
    """A sequence of estimates: xy_m (N, 2), heading_rad (N,), valid (N,), heading_valid (N,).

    NaN where not valid. ``segment`` (N,), when set, indexes the MapProjector.seg_ids of the
    map they were projected on (-1: none).
    """

    xy_m: FloatArray
    heading_rad: FloatArray
    valid: BoolArray
    heading_valid: BoolArray
    segment: IntArray | None = None

    def __post_init__(self) -> None:
        n = self.valid.shape[0]
        if self.xy_m.shape != (n, 2) or self.heading_rad.shape != (n,):
            raise ValueError("Estimates: xy_m must be (N, 2) and heading_rad (N,)")
        if self.heading_valid.shape != (n,) or (
            self.segment is not None and self.segment.shape != (n,)
        ):
            raise ValueError("Estimates: heading_valid and segment must be (N,)")

    def __len__(self) -> int:
        return int(self.valid.shape[0])

    def __getitem__(self, i: int) -> Estimate:
        return Estimate(
            float(self.xy_m[i, 0]),
            float(self.xy_m[i, 1]),
            float(self.heading_rad[i]),
            bool(self.valid[i]),
            bool(self.heading_valid[i]),
        )

    @classmethod
    def from_list(cls, estimates: list[Estimate]) -> Estimates:
        n = len(estimates)
        return cls(
            xy_m=np.array([[e.x_m, e.y_m] for e in estimates], dtype=np.float64).reshape(n, 2),
            heading_rad=np.array([e.heading_rad for e in estimates], dtype=np.float64),
            valid=np.array([e.valid for e in estimates], dtype=bool),
            heading_valid=np.array([e.heading_valid for e in estimates], dtype=bool),
        )

    @classmethod
    def from_arrays(
        cls,
        xy_m: npt.ArrayLike,
        heading_rad: npt.ArrayLike | None = None,
        valid: npt.ArrayLike | None = None,
    ) -> Estimates:
        """From regression outputs (always a response, as PoseNet's): NaN marks no response."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        n = xy.shape[0]
        h = np.full(n, np.nan) if heading_rad is None else np.asarray(heading_rad, np.float64)
        v = np.all(np.isfinite(xy), axis=1) if valid is None else np.asarray(valid, dtype=bool)
        hv = v & np.isfinite(h)
        return cls(np.where(v[:, None], xy, np.nan), np.where(hv, h, np.nan), v, hv, segment=None)


def decode_frame(
    dot_prob: npt.ArrayLike,
    half_prob: npt.ArrayLike | None,
    grid: PixelGrid,
    radius_px: float,
    threshold: float = 0.5,
    min_area_frac: float = 0.25,
    max_area_frac: float = 1.75,
) -> Estimate:
    """One frame's output maps (H, W) -> Estimate in the local frame (metres, radians).

    half_prob None (the Segmentation and Ours1 nets have no half-dot map): no heading.
    """
    dot = decode_dot(dot_prob, radius_px, threshold, min_area_frac, max_area_frac)
    if dot is None:
        return Estimate(math.nan, math.nan, math.nan, False, False)
    xy = grid.to_m(np.array(dot))
    heading = None
    if half_prob is not None:
        heading = decode_heading(
            dot_prob,
            half_prob,
            radius_px,
            grid,
            threshold,
            min_area_frac,
            max_area_frac,
            dot_px=dot,
        )
    return Estimate(
        float(xy[0]),
        float(xy[1]),
        math.nan if heading is None else heading,
        True,
        heading is not None,
    )


def decode_frames(
    dot_probs: npt.ArrayLike,
    half_probs: npt.ArrayLike | None,
    grid: PixelGrid,
    radius_px: float,
    threshold: float = 0.5,
    min_area_frac: float = 0.25,
    max_area_frac: float = 1.75,
) -> Estimates:
    """decode_frame over a sequence: dot_probs (N, H, W), half_probs (N, H, W) or None."""
    dots = np.asarray(dot_probs)
    halves = None if half_probs is None else np.asarray(half_probs)
    if dots.ndim != 3 or (halves is not None and halves.shape != dots.shape):
        raise ValueError("dot_probs must be (N, H, W) and half_probs the same shape")
    return Estimates.from_list(
        [
            decode_frame(
                dots[i],
                None if halves is None else halves[i],
                grid,
                radius_px,
                threshold,
                min_area_frac,
                max_area_frac,
            )
            for i in range(dots.shape[0])
        ]
    )


# --------------------------------------------------------------------------- Ours3


@dataclass(frozen=True)
class SmoothConfig:
    """Ours3: projection onto the map, then causal local time-polynomial smoothing.

    window_s: past estimates this recent are fitted (paper: "locally fitting time
    polynomials"); degree: of x(t), y(t), lowered when the window holds few points;
    min_points: a window with fewer responses is widened to the last min_points of them;
    max_extrapolate_s: a fit is evaluated at most this long after its newest point (during a
    gap the pose runs on that long, then holds); max_project_m: a response farther than this
    from every segment is an outlier and dropped; snap_heading: the heading is the segment's
    tangent even when the net gave one (the road's direction is exact where the net's is
    noisy; the net's still chooses the direction of travel among the segments);
    robust_*: Huber reweighting rounds, threshold (in robust stds) and the least std (m).

    Degree 1 over 4 s by default: a causal fit is read at its window's end, where a line's
    variance is about 4 / n of one point's and a parabola's 9 / n, so on noisy dots a
    parabola over a few seconds is worse than no smoothing (measured on the test curve:
    mean error after projection 3.5 m; line over 4 s 1.5 m, parabola 2.6 m). A line lags
    behind an acceleration of a m/s^2 by about a T^2 / 12 (1.3 m for 1 m/s^2 over 4 s).
    """

    window_s: float = 4.0
    degree: int = 1
    min_points: int = 3
    max_extrapolate_s: float = 2.0
    max_project_m: float = 30.0
    snap_heading: bool = True
    max_heading_diff_rad: float = math.radians(60.0)
    robust_rounds: int = 2
    robust_k: float = 2.0
    robust_min_scale_m: float = 2.0

    def __post_init__(self) -> None:
        if not (self.robust_rounds >= 0 and self.robust_k > 0 and self.robust_min_scale_m > 0):
            raise ValueError(f"invalid SmoothConfig robust settings {self}")
        if not (self.window_s > 0 and self.degree >= 0 and self.min_points >= 1):
            raise ValueError(f"invalid SmoothConfig {self}")
        if not (self.max_extrapolate_s >= 0 and self.max_project_m > 0):
            raise ValueError(f"invalid SmoothConfig {self}")
        if not 0 < self.max_heading_diff_rad <= math.pi:
            raise ValueError("SmoothConfig.max_heading_diff_rad must be in (0, pi]")


def _projector(road_map: RoadMap | MapProjector, config: SmoothConfig) -> MapProjector:
    if isinstance(road_map, MapProjector):
        return road_map
    return MapProjector.build(
        road_map,
        ProjectConfig(
            max_heading_diff_rad=config.max_heading_diff_rad, max_dist_m=config.max_project_m
        ),
    )


def project_onto_map(
    estimates: Estimates,
    road_map: RoadMap,
    projector: MapProjector,
    snap_heading: bool = True,
) -> Estimates:
    """Each valid estimate replaced by its foot on the closest segment (among those within
    the projector's heading limit of the estimate's heading, when it has one; the closest of
    all when none is). Heading: the segment's tangent when snap_heading or when the estimate
    had none. Estimates off the map (projector.config.max_dist_m) become invalid."""
    n = len(estimates)
    idx = np.flatnonzero(estimates.valid)
    xy = np.full((n, 2), np.nan)
    heading = np.full(n, np.nan)
    segment = np.full(n, -1, dtype=np.int64)
    if idx.size:
        pts = estimates.xy_m[idx]
        hv = estimates.heading_valid[idx]
        seg = np.full(idx.size, -1, dtype=np.int64)
        arc = np.full(idx.size, np.nan)
        with_h = np.flatnonzero(hv)
        if with_h.size:
            proj_h = projector.project(pts[with_h], estimates.heading_rad[idx[with_h]])
            seg[with_h], arc[with_h] = proj_h.segment, proj_h.arc_m
        # A heading that finds no segment within its limit is not trusted to veto the map:
        # those, and the estimates without a heading, take the closest segment of all. Only
        # they are projected again (one projector call per frame in a live request, not two).
        free_rows = np.flatnonzero(seg < 0)
        if free_rows.size:
            free = projector.project(pts[free_rows])
            seg[free_rows], arc[free_rows] = free.segment, free.arc_m
        ok = seg >= 0
        for j in np.flatnonzero(ok):
            s = road_map.segments[projector.seg_ids[int(seg[j])]]
            xy[idx[j]] = s.xy_m(float(arc[j]))
            t = s.tangent(float(arc[j]))
            heading[idx[j]] = math.atan2(float(t[1]), float(t[0]))
        segment[idx] = np.where(ok, seg, -1)
        if not snap_heading:
            keep = idx[hv & ok]
            heading[keep] = estimates.heading_rad[keep]
    valid = segment >= 0
    return Estimates(xy, heading, valid, valid.copy(), segment)


def _causal_fit(
    t_s: FloatArray,
    xy_m: FloatArray,
    t_query_s: float,
    degree: int,
    robust_rounds: int,
    robust_k: float,
    min_scale_m: float,
) -> tuple[FloatArray, FloatArray]:
    """Least-squares x(t), y(t) of the given degree (lowered to fit the points) evaluated at
    t_query_s: (position (2,), velocity (2,) in m/s).

    Huber reweighting (robust_rounds rounds): a net's misplaced dot is metres to hundreds of
    metres off, and one such point would drag a plain least-squares fit over its window.
    """
    deg = min(degree, np.unique(t_s).size - 1)
    if deg <= 0:
        return np.median(xy_m, axis=0), np.zeros(2)
    w = np.ones(t_s.size)
    poly = fit_poly(t_s, xy_m, deg, weights=w)
    for _ in range(robust_rounds):
        r = np.hypot(*(xy_m - poly(t_s)).T)
        scale = max(1.4826 * float(np.median(r)), min_scale_m)
        w = np.minimum(1.0, robust_k * scale / np.maximum(r, 1e-12))
        poly = fit_poly(t_s, xy_m, deg, weights=w)
    return poly(t_query_s), poly(t_query_s, derivative=1)


def project_and_smooth(
    t_s: npt.ArrayLike,
    estimates: Estimates,
    road_map: RoadMap,
    config: SmoothConfig | None = None,
    projector: MapProjector | None = None,
) -> Estimates:
    """Ours3 on one drive: project onto the map, smooth causally in time, fill the gaps.

    t_s (N,) sorted frame times of ONE drive (run it per drive). Each frame's pose is the
    polynomial fit over the projected responses of the last window_s (only past and current
    frames), evaluated at its time, then projected again (a fit across a bend cuts it), with
    the segment's tangent for heading, the direction chosen by the fit's velocity (or the
    net's heading while the car stands). Frames before the drive's first response take that
    first response, the one place the result looks ahead: without it those frames would have
    no answer at all. A drive with no response at all stays without one.
    """
    cfg = config or SmoothConfig()
    t = np.asarray(t_s, dtype=np.float64)
    if t.shape != (len(estimates),):
        raise ValueError("t_s must be (N,) like estimates")
    if t.size > 1 and np.any(np.diff(t) < 0):
        raise ValueError("t_s must be sorted (one drive)")
    proj = projector or _projector(road_map, cfg)
    on_map = project_onto_map(estimates, road_map, proj, cfg.snap_heading)
    resp = np.flatnonzero(on_map.valid)
    n = t.size
    out_xy = np.full((n, 2), np.nan)
    out_h = np.full(n, np.nan)
    if resp.size == 0:
        return Estimates(out_xy, out_h, np.zeros(n, bool), np.zeros(n, bool), np.full(n, -1))
    raw_h = np.where(estimates.heading_valid, estimates.heading_rad, np.nan)
    hint = np.full(n, np.nan)  # heading hint per frame for the final projection
    for i in range(n):
        last = int(np.searchsorted(t[resp], t[i], side="right"))  # responses at or before t_i
        if last == 0:
            j = resp[0]
            out_xy[i], hint[i] = on_map.xy_m[j], on_map.heading_rad[j]
            continue
        window = resp[:last]
        window = window[t[window] >= t[i] - cfg.window_s]
        if window.size < cfg.min_points:
            window = resp[max(last - cfg.min_points, 0) : last]
        t_eval = min(t[i], float(t[window[-1]]) + cfg.max_extrapolate_s)
        pos, vel = _causal_fit(
            t[window],
            on_map.xy_m[window],
            t_eval,
            cfg.degree,
            cfg.robust_rounds,
            cfg.robust_k,
            cfg.robust_min_scale_m,
        )
        out_xy[i] = pos
        speed = float(np.hypot(*vel))
        if speed > 0.5:  # moving: the fit's direction of travel picks the road's direction
            hint[i] = math.atan2(float(vel[1]), float(vel[0]))
        else:
            recent = window[np.isfinite(raw_h[window])]
            hint[i] = raw_h[recent[-1]] if recent.size else on_map.heading_rad[window[-1]]
    final = project_onto_map(
        Estimates(out_xy, hint, np.ones(n, bool), np.isfinite(hint)), road_map, proj, True
    )
    # A smoothed pose off the map (never closer than max_project_m: only on a sparse map)
    # keeps its unprojected value rather than losing the response.
    lost = ~final.valid
    xy = np.where(lost[:, None], out_xy, final.xy_m)
    heading = np.where(lost, hint, final.heading_rad)
    valid = np.all(np.isfinite(xy), axis=1)
    hv = valid & np.isfinite(heading)
    segment = final.segment if final.segment is not None else np.full(n, -1, dtype=np.int64)
    return Estimates(xy, np.where(hv, heading, np.nan), valid, hv, segment)
