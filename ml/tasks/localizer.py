"""The localization nets as one `ml.train` task (issue 15, paper § Learning to Localize).

    {"task": "localizer", "task_options": {"method": "ours2", "manifest": ".../manifest.json"}}

Methods (the rows of Table 1 that train a net):

- posenet15, posenet17: regression of (x, y) and the heading (`ml.nets.posenet`), the 2015
  beta-weighted loss or the 2017 learned log-variance weights;
- seg: the encoder-decoder painting the dot on the output grid (`ml.nets.localizer`);
- ours1: seg + saliency-informed occlusion (`ml.augment.Occluder`);
- ours2: ours1 + the half-dot map (orientation).

Ours3, Ours4 and the retrieval baseline train nothing of their own: they run on an ours2 (or
seg) checkpoint (`ml.postprocess`, `ml.postprocess_filter`, `ml.nets.retrieval`).

Training reads the manifest's *train* drives only; the map (default: map.json beside the
manifest) gives the output grid (`ml.data.localize.output_grid`) and PoseNet's normalisation.

Segmentation loss: per-pixel binary cross-entropy plus a soft dice term (dice_weight). The
dot covers about 4 % of a 128 x 128 grid, so BCE alone is first minimised by an empty map,
and an empty map is no response at all; the dice term rewards overlap with the dot directly
and gets the dot drawn within the first hundred steps, which a short CPU budget needs.

Saliency for ours1 / ours2 (the choice the issue leaves open): guided backprop of a trained
*segmentation* net, as in the paper, which looked at its base model's saliency. With
`saliency_from` (a checkpoint directory of a seg run: what the bench passes) that net is used;
without it, a short seg pre-training of `saliency_steps` steps on the same training drives,
seeded by data_seed, stands in. Either way the saliency is averaged per pixel over
`saliency_images` training frames spread evenly over the training set, and computed once, when
the dataset is built, under a forked RNG (the run's random stream is not disturbed, so kill -9
and resume still give the same weights).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields, replace
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import Dataset

from ml.augment import (
    Compose,
    JitterConfig,
    Occluder,
    OcclusionConfig,
    PhotometricJitter,
    saliency_distribution,
)
from ml.data.localize import (
    FrameAugment,
    LocalizeConfig,
    LocalizeDataset,
    normalize_rgb,
    output_grid,
)
from ml.data.record import DriveRecord, read_manifest
from ml.nets.budget import NetBudget, measure
from ml.nets.localizer import Localizer, LocalizerConfig
from ml.nets.posenet import PoseNet, PoseNetConfig, PoseNorm, decode_pose
from ml.roadmap.map import RoadMap
from ml.roadmap.mapjson import road_map_from_json
from ml.roadmap.raster import AreaRaster
from ml.train import CHECKPOINT, CONFIG, Batch, OptionValue, TrainConfig

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]

METHODS = ("posenet15", "posenet17", "seg", "ours1", "ours2")
SEG_METHODS = frozenset({"seg", "ours1", "ours2"})
OCCLUDED_METHODS = frozenset({"ours1", "ours2"})
SALIENCY_BATCH = 32


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class LocalizerTask:
    """One localization method's data, net and loss; every field is a task option."""

    method: str = "seg"
    manifest: str = ""  # path of the prepared data's manifest.json
    map_path: str = ""  # default: map.json beside the manifest
    rgb_width_px: int = 160
    rgb_height_px: int = 90
    out_width_px: int = 128
    out_height_px: int = 128
    width: int = 16  # the localizer's encoder width
    posenet_width: int = 18  # PoseNet's: wider, it has no decoder (ml/nets/budget.py)
    posenet_hidden: int = 1024  # its fully connected width (the budget's other knob)
    frame_stride: int = 1
    dot_radius_px: float = 15.0
    margin_m: float = 20.0
    dice_weight: float = 1.0
    occlusion_prob: float = 0.5
    jitter: float = 0.5  # photometric jitter strength, every method (ml.augment); 0: off
    standardize: bool = True  # per-image input standardisation, every method (nets.blocks)
    saliency_from: str = ""  # checkpoint dir of a seg run; "" -> a short pre-training
    saliency_steps: int = 100
    saliency_images: int = 256
    data_seed: int = 0

    def __post_init__(self) -> None:
        _check(self.method in METHODS, f"task_options.method: expected one of {METHODS}")
        _check(bool(self.manifest), "task_options.manifest: the path of a manifest.json")
        for name in (
            "rgb_width_px",
            "rgb_height_px",
            "out_width_px",
            "out_height_px",
            "width",
            "posenet_width",
            "posenet_hidden",
            "frame_stride",
            "saliency_images",
        ):
            value = getattr(self, name)
            _check(_is_int(value) and value >= 1, f"task_options.{name}: an integer >= 1")
        _check(
            _is_int(self.saliency_steps) and self.saliency_steps >= 0,
            "task_options.saliency_steps: an integer >= 0",
        )
        _check(_is_int(self.data_seed), "task_options.data_seed: an integer")
        _check(isinstance(self.standardize, bool), "task_options.standardize: true or false")
        for name in ("dot_radius_px", "margin_m", "dice_weight", "occlusion_prob", "jitter"):
            value = getattr(self, name)
            _check(
                isinstance(value, int | float) and math.isfinite(value) and value >= 0,
                f"task_options.{name}: a number >= 0",
            )
        _check(0 <= self.occlusion_prob <= 1, "task_options.occlusion_prob: in [0, 1]")
        _check(self.jitter <= 2, "task_options.jitter: in [0, 2]")
        # Validates the sizes (multiples of 16, ranges) with the nets' own messages.
        LocalizeConfig(self.rgb_size_px, self.out_size_px, float(self.dot_radius_px))
        self.localizer_config()

    @classmethod
    def from_options(cls, options: Mapping[str, OptionValue]) -> LocalizerTask:
        unknown = set(options) - {f.name for f in fields(cls)}
        _check(not unknown, f"unknown task_options for localizer: {sorted(unknown)}")
        return cls(**options)  # type: ignore[arg-type]  # values are checked in __post_init__

    # ---------------------------------------------------------------- configuration

    @property
    def rgb_size_px(self) -> tuple[int, int]:
        return self.rgb_width_px, self.rgb_height_px

    @property
    def out_size_px(self) -> tuple[int, int]:
        return self.out_width_px, self.out_height_px

    @property
    def is_seg(self) -> bool:
        return self.method in SEG_METHODS

    @property
    def out_maps(self) -> int:
        return 2 if self.method == "ours2" else 1

    def localize_config(self, frame_stride: int | None = None) -> LocalizeConfig:
        return LocalizeConfig(
            rgb_size_px=self.rgb_size_px,
            out_size_px=self.out_size_px,
            dot_radius_px=float(self.dot_radius_px),
            frame_stride=frame_stride or self.frame_stride,
            margin_m=float(self.margin_m),
        )

    def localizer_config(self, out_maps: int | None = None) -> LocalizerConfig:
        return LocalizerConfig(
            in_size_px=self.rgb_size_px,
            out_size_px=self.out_size_px,
            out_maps=out_maps or self.out_maps,
            width=self.width,
            standardize=self.standardize,
        )

    def posenet_config(self) -> PoseNetConfig:
        return PoseNetConfig(
            in_size_px=self.rgb_size_px,
            width=self.posenet_width,
            hidden=self.posenet_hidden,
            learn_weights=self.method == "posenet17",
            standardize=self.standardize,
        )

    # ---------------------------------------------------------------- data

    @property
    def manifest_path(self) -> Path:
        return Path(self.manifest)

    def records(self, split: str) -> list[DriveRecord]:
        return [r for r in read_manifest(self.manifest_path) if r.split == split]

    @cached_property
    def road_map(self) -> RoadMap:
        path = Path(self.map_path) if self.map_path else self.manifest_path.parent / "map.json"
        road_map, _ = road_map_from_json(json.loads(path.read_text()))
        return road_map

    @cached_property
    def grid(self) -> AreaRaster:
        return output_grid(self.road_map, self.out_size_px, float(self.margin_m))

    @cached_property
    def pose_norm(self) -> PoseNorm:
        return grid_pose_norm(self.grid)

    def dataset(self, split: str, frame_stride: int | None = None) -> LocalizeDataset:
        """Unaugmented examples of one split (evaluation, retrieval's index)."""
        return LocalizeDataset(
            self.records(split), self.grid, self.localize_config(frame_stride), seed=self.data_seed
        )

    # ---------------------------------------------------------------- ml.train Task

    def make_model(self) -> nn.Module:
        if self.is_seg:
            return Localizer(self.localizer_config())
        return PoseNet(self.posenet_config())

    def make_dataset(self) -> Dataset[Batch]:
        train = self.dataset("train")
        _check(len(train) > 0, f"{self.manifest}: the train drives have no labelled frames")
        steps: list[FrameAugment] = []
        if self.jitter > 0:
            steps.append(PhotometricJitter(JitterConfig(float(self.jitter))))
        if self.method in OCCLUDED_METHODS:
            distribution = self.occlusion_distribution(train)
            steps.append(Occluder(distribution, OcclusionConfig(float(self.occlusion_prob))))
        if not steps:
            return train
        return LocalizeDataset(
            self.records("train"),
            self.grid,
            self.localize_config(),
            augment=Compose(*steps),
            seed=self.data_seed,
        )

    def loss(self, model: nn.Module, batch: Batch) -> torch.Tensor:
        rgb, maps, pose = batch
        out = model(rgb)
        if self.is_seg:
            return seg_loss(out, maps[:, : self.out_maps], float(self.dice_weight))
        posenet = _bare(model)
        assert isinstance(posenet, PoseNet)
        xy_norm = self.pose_norm.to_norm(pose[:, :2])
        return posenet.loss(out, xy_norm, pose[:, 2])

    # ---------------------------------------------------------------- saliency (ours1)

    def occlusion_distribution(self, train: LocalizeDataset) -> FloatArray:
        """The per-pixel mean guided-backprop saliency over training frames (module
        docstring), (rgb_h, rgb_w), summing to 1."""
        with torch.random.fork_rng(devices=[]):
            if self.saliency_from:
                net, task, _ = load_localizer(Path(self.saliency_from))
                _check(
                    isinstance(net, Localizer) and task.rgb_size_px == self.rgb_size_px,
                    "task_options.saliency_from: a seg/ours checkpoint at the same rgb size",
                )
            else:
                net = self._pretrain_seg(train)
            n = min(self.saliency_images, len(train))
            idx = np.unique(np.linspace(0, len(train) - 1, n).round().astype(np.int64))
            return saliency_distribution(net, _image_batches(train, idx))

    def _pretrain_seg(self, train: LocalizeDataset) -> nn.Module:
        """A short seg training (saliency_steps steps of 16 frames), seeded by data_seed."""
        torch.manual_seed(self.data_seed)
        net = Localizer(self.localizer_config(out_maps=1))
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
        rng = np.random.default_rng([self.data_seed, 7])
        net.train()
        for _ in range(self.saliency_steps):
            examples = [train[int(i)] for i in rng.integers(0, len(train), 16)]
            rgb = torch.stack([e[0] for e in examples])
            maps = torch.stack([e[1] for e in examples])
            loss = seg_loss(net(rgb), maps[:, :1], float(self.dice_weight))
            opt.zero_grad(set_to_none=True)
            torch.autograd.backward(loss)
            opt.step()
        return net


def _image_batches(dataset: LocalizeDataset, idx: npt.NDArray[np.int64]) -> Iterator[torch.Tensor]:
    for start in range(0, idx.size, SALIENCY_BATCH):
        yield torch.stack([dataset[int(i)][0] for i in idx[start : start + SALIENCY_BATCH]])


def _bare(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, DistributedDataParallel) else model


def seg_loss(logits: torch.Tensor, target: torch.Tensor, dice_weight: float) -> torch.Tensor:
    """Per-pixel BCE + dice_weight x soft dice (module docstring); (N, C, H, W) both."""
    bce = nn.functional.binary_cross_entropy_with_logits(logits, target)
    if dice_weight == 0:
        return bce
    p = torch.sigmoid(logits)
    inter = (p * target).sum(dim=(2, 3))
    denom = p.sum(dim=(2, 3)) + target.sum(dim=(2, 3))
    dice = 1.0 - (2.0 * inter + 1.0) / (denom + 1.0)
    loss: torch.Tensor = bce + dice_weight * dice.mean()
    return loss


def grid_pose_norm(grid: AreaRaster) -> PoseNorm:
    """PoseNet's normalisation: the grid's centre at 0, half its larger side at 1."""
    w, h = grid.width_px, grid.height_px
    centre = grid.to_m(np.array([(w - 1) / 2.0, (h - 1) / 2.0]))
    return PoseNorm(float(centre[0]), float(centre[1]), max(w, h) / (2.0 * grid.px_per_m))


# -------------------------------------------------------------------- loading and inference


def load_localizer(
    checkpoint_dir: Path, device: torch.device | None = None
) -> tuple[nn.Module, LocalizerTask, AreaRaster]:
    """A trained localizer (eval mode), its task (sizes, method, data) and output grid."""
    checkpoint_dir = Path(checkpoint_dir)
    config = TrainConfig.load(checkpoint_dir / CONFIG)
    _check(config.task == "localizer", f"{checkpoint_dir}: not a localizer run")
    task = LocalizerTask.from_options(config.task_options)
    model = task.make_model()
    state = torch.load(checkpoint_dir / CHECKPOINT, map_location=device or "cpu", weights_only=True)
    model.load_state_dict(state["model"])
    model.to(device or torch.device("cpu")).eval()
    return model, task, task.grid


def _inputs(rgb_u8: npt.ArrayLike, size_px: tuple[int, int]) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, h, w) normalised at size_px (resized when needed)."""
    frames = np.asarray(rgb_u8, dtype=np.uint8)
    _check(frames.ndim == 4 and frames.shape[3] == 3, "rgb batch: expected (N, H, W, 3) uint8")
    if (frames.shape[2], frames.shape[1]) != size_px:
        frames = np.stack(
            [np.asarray(cv2.resize(f, size_px, interpolation=cv2.INTER_AREA)) for f in frames]
        )
    return torch.stack([normalize_rgb(f) for f in frames])


@torch.no_grad()
def predict(
    model: nn.Module, rgb_u8: npt.ArrayLike, batch_size: int = 64
) -> npt.NDArray[np.float32]:
    """(N, H, W, 3) uint8 frames -> (N, out_maps, out_h, out_w) float32 probabilities of a
    seg / ours net (channel 0 the dot, 1 the half-dot for ours2)."""
    _check(isinstance(model, Localizer), "predict: a seg / ours (Localizer) model")
    assert isinstance(model, Localizer)
    device = next(model.parameters()).device
    x = _inputs(rgb_u8, model.config.in_size_px)
    model.eval()
    outs = [
        torch.sigmoid(model(x[i : i + batch_size].to(device))).cpu()
        for i in range(0, x.shape[0], batch_size)
    ]
    h, w = model.config.out_size_px[1], model.config.out_size_px[0]
    if not outs:
        return np.zeros((0, model.config.out_maps, h, w), np.float32)
    return torch.cat(outs).numpy().astype(np.float32)


@torch.no_grad()
def predict_pose(
    model: nn.Module, rgb_u8: npt.ArrayLike, norm: PoseNorm, batch_size: int = 64
) -> tuple[FloatArray, FloatArray]:
    """(N, H, W, 3) uint8 frames -> a PoseNet's (xy_m (N, 2), heading_rad (N,))."""
    _check(isinstance(model, PoseNet), "predict_pose: a PoseNet model")
    assert isinstance(model, PoseNet)
    device = next(model.parameters()).device
    x = _inputs(rgb_u8, model.config.in_size_px)
    model.eval()
    outs = [model(x[i : i + batch_size].to(device)).cpu() for i in range(0, x.shape[0], batch_size)]
    pred = torch.cat(outs) if outs else torch.zeros(0, 4)
    xy, heading = decode_pose(pred.double(), norm)
    return xy.numpy(), heading.numpy()


def method_budgets(task: LocalizerTask) -> dict[str, NetBudget]:
    """Parameters and FLOPs of every method's net at this task's sizes (Table 1 is fair when
    they are within +-20 % of each other: `ml.nets.budget.within`)."""
    budgets = {}
    for method in METHODS:
        other = replace(task, method=method)
        budgets[method] = measure(other.make_model(), other.rgb_size_px)
    return budgets
