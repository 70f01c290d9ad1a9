"""Training and test examples for the localization nets (issue 15, paper § Learning to Localize).

One example per labelled frame: the RGB frame, the pose from the drive's best labels, and the
segmentation targets drawn on the *output grid*.

The output grid is the area's map raster resampled to the net's output size
(`output_grid`): the box `ml.roadmap.raster.area_raster` would cover (every segment sample and
node disc, plus `margin_m`) is centred in an out_w x out_h image at one scale, the largest at
which the whole box fits, px_per_m = min(out_w / box_w_m, out_h / box_h_m). It is an
`AreaRaster` (x0_m, y0_m at the centre of pixel (row 0, col 0), rows going south), so the
decoder (`ml.postprocess`) turns pixels into metres with its `to_m`; its image is the all-roads
layer drawn at that scale (for plots). The dot keeps the paper's size in pixels (15 px radius),
so its size in metres is dot_radius_px / px_per_m.

Targets, (2, out_h, out_w) float32 in {0, 1}: channel 0 the disc of dot_radius_px around the
car's position; channel 1 the half of it on the heading's side (Ours2: the decoder's heading is
the vector from the dot's centre to the half-dot's).

Only frames whose labelled state is valid (`state_valid`, finite pose) are examples.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import Dataset

from ml.data.frames import FrameStore
from ml.roadmap.map import RoadMap
from ml.roadmap.raster import AreaRaster, area_raster, draw_segments

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]
IntArray = npt.NDArray[np.int64]
LocalizeExample = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
# An augmentation of one uint8 (H, W, 3) frame, random through the generator it is given.
FrameAugment = Callable[[U8Array, np.random.Generator], U8Array]

# Fixed input normalisation (no dataset statistics to carry around): [0, 255] -> about [-2, 2].
RGB_MEAN = 127.5
RGB_STD = 64.0


class LocalizeSource(Protocol):
    """What the dataset reads from a drive; `ml.data.record.DriveRecord` is one."""

    @property
    def drive_id(self) -> str: ...

    def frames(self, rgb_size_px: tuple[int, int] | None = None) -> FrameStore: ...

    def labels(self) -> dict[str, npt.NDArray[np.generic]]: ...


@dataclass(frozen=True)
class LocalizeConfig:
    rgb_size_px: tuple[int, int] = (160, 90)  # (width, height) of the net's input
    out_size_px: tuple[int, int] = (128, 128)  # (width, height) of the output grid
    dot_radius_px: float = 15.0  # the paper's perfect dot
    frame_stride: int = 1  # every k-th frame of a drive (consecutive frames look alike)
    margin_m: float = 20.0  # around the map's samples and node discs on the output grid

    def __post_init__(self) -> None:
        for w, h in (self.rgb_size_px, self.out_size_px):
            if not (8 <= w <= 4096 and 8 <= h <= 4096):
                raise ValueError(f"LocalizeConfig: size {w}x{h} out of range [8, 4096]")
        if not (math.isfinite(self.dot_radius_px) and self.dot_radius_px >= 1.0):
            raise ValueError("LocalizeConfig.dot_radius_px must be >= 1")
        if self.frame_stride < 1:
            raise ValueError("LocalizeConfig.frame_stride must be >= 1")
        if not self.margin_m >= 0:
            raise ValueError("LocalizeConfig.margin_m must be >= 0")


def output_grid(road_map: RoadMap, out_size_px: tuple[int, int], margin_m: float) -> AreaRaster:
    """The net's output grid for this map (module docstring): an AreaRaster of out_size_px."""
    full = area_raster(road_map, px_per_m=1.0, margin_m=margin_m)
    out_w, out_h = out_size_px
    # The 1 m raster's pixels span [x0 - 0.5, x0 + W - 0.5] (pixel centres at whole metres).
    px_per_m = min(out_w / full.width_px, out_h / full.height_px)
    centre_x = full.x0_m + (full.width_px - 1) / 2.0
    centre_y = full.y0_m - (full.height_px - 1) / 2.0
    x0 = centre_x - out_w / (2.0 * px_per_m) + 0.5 / px_per_m
    y0 = centre_y + out_h / (2.0 * px_per_m) - 0.5 / px_per_m
    blank = AreaRaster(np.zeros((out_h, out_w), dtype=np.uint8), x0, y0, px_per_m)
    # Roads at least a pixel wide, so the layer shows them at any scale.
    return draw_segments(blank, road_map, sorted(road_map.segments, key=str), 1.0 / px_per_m)


def dot_maps(
    grid: AreaRaster, x_m: float, y_m: float, heading_rad: float, radius_px: float
) -> npt.NDArray[np.float32]:
    """(2, H, W) float32: the dot around (x_m, y_m) and its half towards heading_rad.

    A pixel belongs to the dot when its centre is within radius_px of the position's
    (sub-pixel) location, and to the half-dot when it also lies on the heading's side of the
    line through that location across the heading. Image rows go south, so the heading
    (cos, sin) in metres is (cos, -sin) in (col, row).
    """
    col_c, row_c = grid.to_px((x_m, y_m))
    rows, cols = np.mgrid[0 : grid.height_px, 0 : grid.width_px].astype(np.float64)
    dc, dr = cols - col_c, rows - row_c
    dot = dc * dc + dr * dr <= radius_px * radius_px
    ahead = dc * math.cos(heading_rad) - dr * math.sin(heading_rad) >= 0.0
    return np.stack((dot, dot & ahead)).astype(np.float32)


def normalize_rgb(rgb: U8Array) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32, (value - RGB_MEAN) / RGB_STD."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float()
    return (x - RGB_MEAN) / RGB_STD


def _open_store(source: LocalizeSource, size_px: tuple[int, int]) -> tuple[FrameStore, bool]:
    """The drive's frames at size_px, or at its stored size to be resized (flag True)."""
    try:
        return source.frames(size_px), False
    except KeyError:
        return source.frames(None), True


@dataclass(frozen=True)
class _Drive:
    source: LocalizeSource
    frame_idx: IntArray  # examples' frame indices in the drive


class LocalizeDataset(Dataset[LocalizeExample]):
    """Examples from drives: (rgb (3, H, W) float32, maps (2, h, w) float32, pose (3,) float32).

    pose = (x_m, y_m, heading_rad) in the area's local frame. `augment` (training only, e.g.
    `ml.augment.Occluder`) changes the uint8 frame before normalisation, with a generator
    seeded by (seed, epoch, index): deterministic, and different every epoch once the trainer
    calls `set_epoch`. Per example, `drive_of`, `frame_of`, `t_s` and `pose` say where it came
    from. Frame stores open lazily, in the process that reads them (DataLoader workers).
    """

    def __init__(
        self,
        records: Sequence[LocalizeSource],
        grid: AreaRaster,
        config: LocalizeConfig | None = None,
        augment: FrameAugment | None = None,
        seed: int = 0,
    ) -> None:
        self.config = cfg = config or LocalizeConfig()
        if (grid.width_px, grid.height_px) != cfg.out_size_px:
            raise ValueError(
                f"grid {grid.width_px}x{grid.height_px} != out_size_px {cfg.out_size_px}"
            )
        self.grid, self.augment, self.seed, self.epoch = grid, augment, seed, 0
        drives, poses, times, owner = [], [], [], []
        for k, source in enumerate(records):
            labels = source.labels()
            pose = np.stack(
                [np.asarray(labels[n], np.float64) for n in ("x_m", "y_m", "heading_rad")], 1
            )
            n = pose.shape[0]
            keep = np.asarray(labels["state_valid"], bool) & np.all(np.isfinite(pose), axis=1)
            keep &= np.arange(n) % cfg.frame_stride == 0
            idx = np.flatnonzero(keep).astype(np.int64)
            drives.append(_Drive(source, idx))
            poses.append(pose[idx])
            times.append(np.asarray(labels["t_s"], np.float64)[idx])
            owner.append(np.full(idx.size, k, dtype=np.int64))
        self._drives = drives
        self.pose: FloatArray = np.concatenate(poses) if poses else np.zeros((0, 3))
        self.t_s: FloatArray = np.concatenate(times) if times else np.zeros(0)
        self.drive_of: IntArray = np.concatenate(owner) if owner else np.zeros(0, np.int64)
        self.frame_of: IntArray = (
            np.concatenate([d.frame_idx for d in drives]) if drives else np.zeros(0, np.int64)
        )
        self.drive_ids = [str(r.drive_id) for r in records]
        self._stores: dict[int, tuple[FrameStore, bool]] = {}

    def __len__(self) -> int:
        return int(self.pose.shape[0])

    def __getstate__(self) -> dict[str, Any]:
        # Memmaps do not travel to DataLoader workers: each opens its own.
        state = self.__dict__.copy()
        state["_stores"] = {}
        return state

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def rgb(self, i: int) -> U8Array:
        """Example i's frame, uint8 (H, W, 3) at rgb_size_px, before any augmentation."""
        k = int(self.drive_of[i])
        if k not in self._stores:
            self._stores[k] = _open_store(self._drives[k].source, self.config.rgb_size_px)
        store, resize = self._stores[k]
        rgb: U8Array = np.asarray(store[int(self.frame_of[i])][0], dtype=np.uint8)
        if resize:
            rgb = np.asarray(
                cv2.resize(rgb, self.config.rgb_size_px, interpolation=cv2.INTER_AREA), np.uint8
            )
        return rgb

    def targets(self, i: int) -> npt.NDArray[np.float32]:
        x_m, y_m, heading_rad = self.pose[i]
        return dot_maps(self.grid, x_m, y_m, heading_rad, self.config.dot_radius_px)

    def __getitem__(self, i: int) -> LocalizeExample:
        rgb = self.rgb(i)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, int(i)])
            rgb = self.augment(rgb, rng)
        return (
            normalize_rgb(rgb),
            torch.from_numpy(self.targets(i)),
            torch.from_numpy(self.pose[i].astype(np.float32)),
        )
