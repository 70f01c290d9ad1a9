"""Ours4 (beyond the paper): sequence localization on the road graph, a particle filter.

Each particle is a car on the map: (segment, distance s along it, speed). No GPS at test time;
the only observation is the localization net's output, per frame:

- motion: s += v dt (+ noise), v a random walk in [0, speed_max]; a particle that runs past its
  segment's end continues onto one of the segment's successors in the directed graph (the
  driven turns after a road, the out-road after a turn), chosen uniformly: the filter knows no
  route, and the observations sort the branches out;
- observation: the dot map read as a heatmap, through a matched filter (the mean probability
  over a dot-sized disc around each point: 1 at the centre of a perfect dot, falling to 0 two
  radii away), so a particle scores by how well a dot centred on it explains the map; and the
  half-dot map read just ahead of and behind the particle along its segment's direction (the
  half-dot lies towards the heading, paper § Localization by Segmentation): that tells the two
  directions of a road apart, which the dot alone cannot;
- a flat or empty heatmap (no peak above its median: an occluded view, no dot) carries no
  information: the particles only move, so the filter coasts through seconds of occlusion;
- recovery: the prior is a mixture, (1 - lost_prob) the tracked particles and lost_prob "the
  track is lost, the car may be anywhere on the map". The lost share's posterior is the
  heatmap over every map point (sampled every 1 m), so each informative frame a few particles
  are re-seeded there, at the heatmap's peaks, with that share's posterior mass
  (lost_prob x the mean likelihood over the map). One misplaced dot moves only a few per cent
  of the mass; frames that keep agreeing on a place the particles are not (a wrong branch)
  move it all there within a few frames;
- systematic resampling on every informative frame.

Output per frame: position, heading (the segment's tangent), segment, s_m and a confidence (the
weight within confidence_radius_m of the estimate). Deterministic for a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from ml.postprocess import Estimates, PixelGrid
from ml.roadmap.graph import SegmentId
from ml.roadmap.map import RoadMap, successors

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class FilterConfig:
    """RoadGraphFilter settings.

    speed_*: the speed state's prior (mean, std) and bound (m/s); speed_noise_mps: its random
    walk per sqrt(second); pos_noise_m: position jitter along the segment per sqrt(second);
    floor: the dot likelihood where the heatmap is 0 (a wrong dot must not wipe out the
    particles), power: sharpening of the matched filter's response; heading_kappa: weight of
    the half-dot's agreement (exp(kappa a), a in [-1, 1]); min_peak: a heatmap whose matched
    peak stands less than this above its median is no information; lost_prob: prior share of
    "the track is lost" per informative frame; reseed_frac: particles drawn from the heatmap
    each informative frame; confidence_radius_m: the radius whose weight is the confidence;
    map_step_m: spacing of the map points the re-seeds are drawn from.
    """

    n_particles: int = 1000
    speed_mean_mps: float = 8.0
    speed_std_mps: float = 5.0
    speed_max_mps: float = 30.0
    speed_noise_mps: float = 1.5
    pos_noise_m: float = 0.5
    floor: float = 0.02
    power: float = 2.0
    heading_kappa: float = 2.0
    min_peak: float = 0.2
    lost_prob: float = 0.05
    reseed_frac: float = 0.05
    confidence_radius_m: float = 10.0
    map_step_m: float = 1.0

    def __post_init__(self) -> None:
        if self.n_particles < 10:
            raise ValueError("FilterConfig.n_particles must be >= 10")
        if not (0 <= self.speed_mean_mps <= self.speed_max_mps and self.speed_std_mps >= 0):
            raise ValueError(f"invalid FilterConfig speeds {self}")
        if not (self.speed_noise_mps >= 0 and self.pos_noise_m >= 0):
            raise ValueError("FilterConfig noises must be >= 0")
        if not (0 < self.floor < 1 and self.power > 0 and self.heading_kappa >= 0):
            raise ValueError(f"invalid FilterConfig likelihood {self}")
        if not (0 <= self.min_peak < 1 and 0 <= self.lost_prob < 1):
            raise ValueError("FilterConfig.min_peak and lost_prob must be in [0, 1)")
        if not 0 <= self.reseed_frac < 1:
            raise ValueError("FilterConfig.reseed_frac must be in [0, 1)")
        if not (self.confidence_radius_m > 0 and self.map_step_m > 0):
            raise ValueError("FilterConfig.confidence_radius_m and map_step_m must be > 0")


@dataclass(frozen=True)
class FilterOutput:
    """One frame's estimate: local-frame pose, the segment it is on, s_m along it, confidence
    in [0, 1] (the particles' weight within confidence_radius_m of the pose)."""

    x_m: float
    y_m: float
    heading_rad: float
    segment: SegmentId
    s_m: float
    confidence: float
    informative: bool  # the frame's heatmap carried information


@dataclass(frozen=True, eq=False)
class FilterTrack:
    """A drive's outputs: xy_m (N, 2), heading_rad (N,), segment (N,) indexes seg_ids,
    s_m (N,), confidence (N,), informative (N,)."""

    seg_ids: tuple[SegmentId, ...]
    xy_m: FloatArray
    heading_rad: FloatArray
    segment: IntArray
    s_m: FloatArray
    confidence: FloatArray
    informative: npt.NDArray[np.bool_]

    def estimates(self) -> Estimates:
        """As Estimates (every frame answered: 100 % response)."""
        n = self.s_m.shape[0]
        return Estimates(
            self.xy_m.copy(),
            self.heading_rad.copy(),
            np.ones(n, dtype=bool),
            np.ones(n, dtype=bool),
            self.segment.copy(),
        )


@dataclass(frozen=True, eq=False)
class _MapTable:
    """The map sampled densely for vectorised particle poses: segment k's samples are rows
    offset[k] ... offset[k + 1] - 1, every step_m from s = 0 (the last one at its end)."""

    seg_ids: tuple[SegmentId, ...]
    length_m: FloatArray  # (S,)
    offset: IntArray  # (S + 1,)
    xy_m: FloatArray  # (T, 2)
    dir_xy: FloatArray  # (T, 2) unit tangents
    point_seg: IntArray  # (T,)
    point_s_m: FloatArray  # (T,)
    succ: IntArray  # (S, max successors), -1 padded
    n_succ: IntArray  # (S,)
    step_m: float

    @classmethod
    def build(cls, road_map: RoadMap, step_m: float) -> _MapTable:
        seg_ids = tuple(sorted(road_map.segments, key=str))
        index = {s: k for k, s in enumerate(seg_ids)}
        lengths, xy, tangent, segs, ss, offsets = [], [], [], [], [], [0]
        succ_lists = []
        for k, seg_id in enumerate(seg_ids):
            seg = road_map.segments[seg_id]
            n = max(math.ceil(seg.length_m / step_m), 1)
            d = np.minimum(np.arange(n + 1) * step_m, seg.length_m)
            lengths.append(seg.length_m)
            xy.append(seg.xy_m(d))
            tangent.append(seg.tangent(d))
            segs.append(np.full(d.size, k, dtype=np.int64))
            ss.append(d)
            offsets.append(offsets[-1] + d.size)
            succ_lists.append([index[q] for q in successors(seg_id, road_map.segments)])
        width = max((len(s) for s in succ_lists), default=0)
        succ = np.full((len(seg_ids), max(width, 1)), -1, dtype=np.int64)
        for k, s in enumerate(succ_lists):
            succ[k, : len(s)] = s
        return cls(
            seg_ids=seg_ids,
            length_m=np.array(lengths, dtype=np.float64),
            offset=np.array(offsets, dtype=np.int64),
            xy_m=np.concatenate(xy),
            dir_xy=np.concatenate(tangent),
            point_seg=np.concatenate(segs),
            point_s_m=np.concatenate(ss),
            succ=succ,
            n_succ=np.array([len(s) for s in succ_lists], dtype=np.int64),
            step_m=step_m,
        )

    def pose(self, seg: IntArray, s_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Positions (P, 2) and unit directions (P, 2) of particles, linear between samples."""
        u = s_m / self.step_m
        i0 = np.floor(u).astype(np.int64)
        last = self.offset[seg + 1] - self.offset[seg] - 1
        i0 = np.clip(i0, 0, np.maximum(last - 1, 0))
        a = self.offset[seg] + i0
        b = np.minimum(a + 1, self.offset[seg + 1] - 1)
        span = np.maximum(self.point_s_m[b] - self.point_s_m[a], 1e-9)
        f = np.clip((s_m - self.point_s_m[a]) / span, 0.0, 1.0)[:, None]
        xy = self.xy_m[a] * (1 - f) + self.xy_m[b] * f
        d = self.dir_xy[a] * (1 - f) + self.dir_xy[b] * f
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        return xy, d


def _bilinear(image: FloatArray, col: FloatArray, row: FloatArray) -> FloatArray:
    """image (H, W) at float pixel centres (col, row); 0 outside the image."""
    h, w = image.shape
    inside = (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1)
    c = np.clip(col, 0, w - 1)
    r = np.clip(row, 0, h - 1)
    c0 = np.minimum(np.floor(c).astype(np.int64), max(w - 2, 0))
    r0 = np.minimum(np.floor(r).astype(np.int64), max(h - 2, 0))
    c1, r1 = np.minimum(c0 + 1, w - 1), np.minimum(r0 + 1, h - 1)
    fc, fr = c - c0, r - r0
    top = image[r0, c0] * (1 - fc) + image[r0, c1] * fc
    bottom = image[r1, c0] * (1 - fc) + image[r1, c1] * fc
    return np.where(inside, top * (1 - fr) + bottom * fr, 0.0)


def _disc_kernel(radius_px: float) -> FloatArray:
    r = max(math.ceil(radius_px), 1)
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    k = (xx**2 + yy**2 <= radius_px**2).astype(np.float64)
    return np.asarray(k / k.sum(), dtype=np.float64)


def _systematic(weights: FloatArray, n: int, rng: np.random.Generator) -> IntArray:
    """n indices drawn by systematic resampling from normalised weights."""
    positions = (rng.random() + np.arange(n)) / n
    cum = np.cumsum(weights)
    cum[-1] = 1.0
    return np.searchsorted(cum, positions, side="left").astype(np.int64)


class RoadGraphFilter:
    """Particle filter on the road graph (module docstring); one instance per drive.

    grid: the net output maps' pixel <-> metre transform; radius_px: the dot's radius there.
    """

    def __init__(
        self,
        road_map: RoadMap,
        grid: PixelGrid,
        radius_px: float,
        config: FilterConfig | None = None,
        seed: int = 0,
    ) -> None:
        if not road_map.segments:
            raise ValueError("RoadGraphFilter needs a map with segments")
        if radius_px <= 0:
            raise ValueError("radius_px must be > 0")
        self.config = config or FilterConfig()
        self.grid = grid
        self.radius_px = float(radius_px)
        self.table = _MapTable.build(road_map, self.config.map_step_m)
        self._kernel = _disc_kernel(self.radius_px)
        self._seed = seed
        self.reset()

    @property
    def seg_ids(self) -> tuple[SegmentId, ...]:
        return self.table.seg_ids

    def reset(self) -> None:
        """Back to no particles: the next step initialises from its heatmap (or the map)."""
        self.rng = np.random.default_rng(self._seed)
        n = self.config.n_particles
        self.seg = np.zeros(n, dtype=np.int64)
        self.s_m = np.zeros(n)
        self.speed_mps = np.zeros(n)
        self.weight = np.full(n, 1.0 / n)
        self._t_s: float | None = None
        self._initialised = False

    # ------------------------------------------------------------------ observation

    def _heat(self, dot_prob: npt.ArrayLike) -> FloatArray | None:
        """Matched-filter response above its median, clipped to [0, 1]; None if flat."""
        p = np.asarray(dot_prob, dtype=np.float32)
        if p.ndim != 2:
            raise ValueError(f"dot_prob must be (H, W), got {p.shape}")
        corr = cv2.filter2D(p, cv2.CV_32F, self._kernel.astype(np.float32)).astype(np.float64)
        base = float(np.median(corr))
        if float(corr.max()) - base < self.config.min_peak:
            return None
        return np.clip(corr - base, 0.0, 1.0)

    def _likelihood(
        self,
        xy_m: FloatArray,
        dir_xy: FloatArray,
        heat: FloatArray,
        half: FloatArray | None,
    ) -> FloatArray:
        cfg = self.config
        px = self.grid.to_px(xy_m)
        value = _bilinear(heat, px[:, 0], px[:, 1])
        lik = cfg.floor + (1.0 - cfg.floor) * value**cfg.power
        if half is not None and cfg.heading_kappa > 0:
            # Half the radius ahead and behind along the particle's direction, in pixels
            # (rows go south: the y step flips sign through the grid).
            ahead = self.grid.to_px(xy_m + dir_xy * (0.5 * self.radius_px / self.grid.px_per_m))
            behind = self.grid.to_px(xy_m - dir_xy * (0.5 * self.radius_px / self.grid.px_per_m))
            agree = _bilinear(half, ahead[:, 0], ahead[:, 1]) - _bilinear(
                half, behind[:, 0], behind[:, 1]
            )
            lik = lik * np.exp(cfg.heading_kappa * np.clip(agree, -1.0, 1.0))
        return np.asarray(lik, dtype=np.float64)

    def _half(self, half_prob: npt.ArrayLike | None) -> FloatArray | None:
        if half_prob is None:
            return None
        h = np.asarray(half_prob, dtype=np.float32)
        # A blur of a third of the radius: one noisy pixel does not decide the direction.
        k = max(round(self.radius_px / 3.0) * 2 + 1, 3)
        return cv2.blur(h, (k, k)).astype(np.float64)

    # ------------------------------------------------------------------ motion

    def _move(self, dt_s: float) -> None:
        cfg, rng, tab = self.config, self.rng, self.table
        n = self.seg.size
        if dt_s > 0:
            self.speed_mps = np.clip(
                self.speed_mps + rng.normal(0.0, cfg.speed_noise_mps * math.sqrt(dt_s), n),
                0.0,
                cfg.speed_max_mps,
            )
            step = self.speed_mps * dt_s + rng.normal(0.0, cfg.pos_noise_m * math.sqrt(dt_s), n)
            self.s_m = np.maximum(self.s_m + step, 0.0)
        # Past a segment's end: onto a successor, as often as needed (short turn segments).
        for _ in range(64):
            over = np.flatnonzero(self.s_m > tab.length_m[self.seg])
            if over.size == 0:
                break
            seg = self.seg[over]
            count = tab.n_succ[seg]
            dead = count == 0
            # A dead end (the map's edge) holds the particle there; observations elsewhere
            # take its weight away.
            self.s_m[over[dead]] = tab.length_m[seg[dead]]
            go = over[~dead]
            if go.size == 0:
                break
            seg_go = self.seg[go]
            pick = (rng.random(go.size) * tab.n_succ[seg_go]).astype(np.int64)
            pick = np.minimum(pick, tab.n_succ[seg_go] - 1)
            self.s_m[go] -= tab.length_m[seg_go]
            self.seg[go] = tab.succ[seg_go, pick]

    # ------------------------------------------------------------------ sampling

    def _draw_map_points(self, weights: FloatArray | None, n: int) -> None:
        """Particles 0 ... n - 1 replaced by map points drawn by weights (uniform: None)."""
        tab, cfg = self.table, self.config
        m = tab.point_seg.size
        if weights is None:
            idx = self.rng.integers(0, m, n)
        else:
            idx = _systematic(weights / weights.sum(), n, self.rng)
            idx = idx[self.rng.permutation(n)]
        self.seg[:n] = tab.point_seg[idx]
        # Jitter within one map step so re-seeds are not stacked on the samples.
        jitter = self.rng.uniform(-0.5, 0.5, n) * tab.step_m
        self.s_m[:n] = np.clip(tab.point_s_m[idx] + jitter, 0.0, tab.length_m[self.seg[:n]])
        self.speed_mps[:n] = np.clip(
            self.rng.normal(cfg.speed_mean_mps, cfg.speed_std_mps, n), 0.0, cfg.speed_max_mps
        )

    def _update(self, heat: FloatArray, half: FloatArray | None, init: bool) -> None:
        cfg, tab = self.config, self.table
        n = self.seg.size
        map_lik = self._likelihood(tab.xy_m, tab.dir_xy, heat, half)
        if init:
            self._draw_map_points(map_lik, n)
            self.weight = np.full(n, 1.0 / n)
            return
        xy, d = tab.pose(self.seg, self.s_m)
        post = self.weight * self._likelihood(xy, d, heat, half)
        tracked_mass = (1.0 - cfg.lost_prob) * float(post.sum())
        lost_mass = cfg.lost_prob * float(map_lik.mean())
        n_seed = round(cfg.reseed_frac * n) if cfg.lost_prob > 0 else 0
        keep = _systematic(post / post.sum(), n - n_seed, self.rng)
        self.seg = np.concatenate((np.zeros(n_seed, np.int64), self.seg[keep]))
        self.s_m = np.concatenate((np.zeros(n_seed), self.s_m[keep]))
        self.speed_mps = np.concatenate((np.zeros(n_seed), self.speed_mps[keep]))
        w = np.full(n, tracked_mass / max(n - n_seed, 1))
        if n_seed:
            self._draw_map_points(map_lik, n_seed)
            w[:n_seed] = lost_mass / n_seed
        self.weight = w / w.sum()

    # ------------------------------------------------------------------ estimate

    def _estimate(self, informative: bool) -> FilterOutput:
        tab, r = self.table, self.config.confidence_radius_m
        xy, _ = tab.pose(self.seg, self.s_m)
        # The mode, not the mean: after a junction the cloud may sit on two branches, and
        # their mean would be off the road. Cells of r; the best 3 x 3 block of them.
        cell = np.floor(xy / r).astype(np.int64)
        keys, inv = np.unique(cell, axis=0, return_inverse=True)
        inv = inv.ravel()
        mass = np.bincount(inv, self.weight, minlength=keys.shape[0])
        lookup = {(int(k[0]), int(k[1])): float(m) for k, m in zip(keys, mass, strict=True)}
        block = [
            sum(
                lookup.get((int(k[0]) + a, int(k[1]) + b), 0.0)
                for a in (-1, 0, 1)
                for b in (-1, 0, 1)
            )
            for k in keys
        ]
        centre = keys[int(np.argmax(block))]
        near = np.all(np.abs(cell - centre) <= 1, axis=1)
        w = self.weight * near
        mean = (w[:, None] * xy).sum(axis=0) / w.sum()
        close = np.hypot(*(xy - mean).T) <= r
        # The segment holding most of the weight near the mode, and the mean s on it.
        seg_mass = np.bincount(self.seg[close], self.weight[close], minlength=tab.length_m.size)
        k = int(np.argmax(seg_mass))
        on = close & (self.seg == k)
        s = float(np.average(self.s_m[on], weights=self.weight[on]))
        pos, d = tab.pose(np.array([k]), np.array([s]))
        return FilterOutput(
            x_m=float(pos[0, 0]),
            y_m=float(pos[0, 1]),
            heading_rad=math.atan2(float(d[0, 1]), float(d[0, 0])),
            segment=tab.seg_ids[k],
            s_m=s,
            confidence=float(np.clip(self.weight[close].sum(), 0.0, 1.0)),
            informative=informative,
        )

    # ------------------------------------------------------------------ public

    def step(
        self, t_s: float, dot_prob: npt.ArrayLike, half_prob: npt.ArrayLike | None = None
    ) -> FilterOutput:
        """Advance to t_s (non-decreasing) with this frame's dot map (H, W) in [0, 1] and,
        for nets that have one, its half-dot map; -> this frame's estimate."""
        first = self._t_s is None
        if self._t_s is not None and t_s < self._t_s:
            raise ValueError(f"t_s went back: {t_s} < {self._t_s}")
        heat = self._heat(dot_prob)
        half = self._half(half_prob) if heat is not None else None
        if first:
            if heat is None:
                self._draw_map_points(None, self.seg.size)
            else:
                self._update(heat, half, init=True)
            self._initialised = heat is not None
        else:
            self._move(t_s - float(self._t_s))  # type: ignore[arg-type]
            if heat is not None:
                # Before any information the particles are spread over the map; the first
                # informative frame starts them from its heatmap.
                self._update(heat, half, init=not self._initialised)
                self._initialised = True
        self._t_s = float(t_s)
        return self._estimate(heat is not None)


def run_filter(
    road_map: RoadMap,
    grid: PixelGrid,
    t_s: npt.ArrayLike,
    dot_probs: npt.ArrayLike,
    half_probs: npt.ArrayLike | None,
    radius_px: float,
    config: FilterConfig | None = None,
    seed: int = 0,
) -> FilterTrack:
    """The filter over one drive: t_s (N,) sorted, dot_probs (N, H, W), half_probs (N, H, W)
    or None -> FilterTrack."""
    t = np.asarray(t_s, dtype=np.float64)
    dots = np.asarray(dot_probs)
    halves = None if half_probs is None else np.asarray(half_probs)
    if dots.ndim != 3 or dots.shape[0] != t.size:
        raise ValueError("dot_probs must be (N, H, W) with N = len(t_s)")
    if halves is not None and halves.shape != dots.shape:
        raise ValueError("half_probs must have dot_probs' shape")
    filt = RoadGraphFilter(road_map, grid, radius_px, config, seed)
    outs = [
        filt.step(float(t[i]), dots[i], None if halves is None else halves[i])
        for i in range(t.size)
    ]
    index = {s: k for k, s in enumerate(filt.seg_ids)}
    n = t.size
    return FilterTrack(
        seg_ids=filt.seg_ids,
        xy_m=np.array([[o.x_m, o.y_m] for o in outs], dtype=np.float64).reshape(n, 2),
        heading_rad=np.array([o.heading_rad for o in outs], dtype=np.float64),
        segment=np.array([index[o.segment] for o in outs], dtype=np.int64),
        s_m=np.array([o.s_m for o in outs], dtype=np.float64),
        confidence=np.array([o.confidence for o in outs], dtype=np.float64),
        informative=np.array([o.informative for o in outs], dtype=bool),
    )
