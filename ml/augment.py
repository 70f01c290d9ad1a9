"""Saliency-informed occlusion (paper § A Deeper Look into the Segmentation Model; Ours1).

The paper looked at what the segmentation net attends to with guided backpropagation
(Springenberg et al. 2015) and found the skyline, mostly in the centre of the image; a tall
vehicle in front hides exactly that and the dot fades. The augmentation makes the net learn
from the rest of the view too:

1. guided-backprop saliency of a trained segmentation net on training images (captum's
   `GuidedBackprop`, which hooks every `nn.ReLU` module), |gradient| summed over the colour
   channels, of the dot map's total probability (what makes the dot);
2. averaged per pixel over the training set and normalised into an empirical distribution over
   pixel positions (`saliency_distribution`);
3. per training image (`Occluder`), a box centre is drawn from that distribution and a box of
   random size is painted in one random gray level, like a vehicle filling part of the view.

Deterministic: the saliency pass is a pure function of the net and the images, and the
occluder draws from the generator it is given (the dataset seeds it per example and epoch).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from captum.attr import GuidedBackprop
from torch import nn

from ml.nets.localizer import DOT

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]


class DotMass(nn.Module):
    """(N, 3, H, W) -> (N,): the total probability of the net's dot map, the scalar whose
    input gradient is the saliency."""

    def __init__(self, localizer: nn.Module) -> None:
        super().__init__()
        self.localizer = localizer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        logits: torch.Tensor = self.localizer(x)
        return torch.sigmoid(logits[:, DOT]).sum(dim=(1, 2, 3))


def guided_saliency(localizer: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """(N, 3, H, W) normalised frames -> (N, H, W) guided-backprop saliency (>= 0).

    The net is put in eval mode (BatchNorm's running statistics, no dropout) and left as it
    was found.
    """
    was_training = localizer.training
    localizer.eval()
    try:
        attr = GuidedBackprop(DotMass(localizer)).attribute(images.detach().clone())
    finally:
        localizer.train(was_training)
    saliency: torch.Tensor = attr.detach().abs().sum(dim=1)
    return saliency


def saliency_distribution(
    localizer: nn.Module, batches: Iterable[torch.Tensor], device: torch.device | None = None
) -> FloatArray:
    """The mean per-pixel saliency over every image of `batches`, normalised to sum to 1.

    batches: (B, 3, H, W) normalised frames (e.g. a training set's, a fixed sample of it).
    """
    device = device or torch.device("cpu")
    total: torch.Tensor | None = None
    count = 0
    for images in batches:
        sal = guided_saliency(localizer, images.to(device)).to(torch.float64).sum(dim=0)
        total = sal if total is None else total + sal
        count += images.shape[0]
    if total is None or count == 0:
        raise ValueError("saliency_distribution needs at least one image")
    mean = (total / count).cpu().numpy()
    mass = float(mean.sum())
    if not (math.isfinite(mass) and mass > 0):
        # A net with no gradient anywhere (untrained, dead ReLUs): no place is preferred.
        return np.full(mean.shape, 1.0 / mean.size)
    out: FloatArray = mean / mass
    return out


def save_distribution(path: Path, distribution: FloatArray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.npy")
    np.save(tmp, distribution)
    tmp.replace(path)
    return path


def load_distribution(path: Path) -> FloatArray:
    dist: FloatArray = np.load(path).astype(np.float64)
    if dist.ndim != 2 or np.any(dist < 0) or not math.isclose(float(dist.sum()), 1.0):
        raise ValueError(f"{path}: not a (H, W) probability distribution")
    return dist


@dataclass(frozen=True)
class OcclusionConfig:
    """prob: share of training images occluded (the paper occludes each; keeping some clean
    keeps the net's accuracy on the unoccluded views that most test frames are); box sides
    are uniform in [min_frac, max_frac] of the image's width and height; the gray level is
    uniform in [0, 255]."""

    prob: float = 0.5
    min_frac: float = 0.1
    max_frac: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError("OcclusionConfig.prob must be in [0, 1]")
        if not 0.0 < self.min_frac <= self.max_frac <= 1.0:
            raise ValueError("OcclusionConfig: need 0 < min_frac <= max_frac <= 1")


class Occluder:
    """Paints one gray box centred on a pixel drawn from the saliency distribution."""

    def __init__(self, distribution: FloatArray, config: OcclusionConfig | None = None) -> None:
        if distribution.ndim != 2:
            raise ValueError("Occluder: the distribution must be (H, W)")
        self.config = config or OcclusionConfig()
        self.shape = distribution.shape
        cdf = np.cumsum(distribution.ravel(), dtype=np.float64)
        self._cdf = cdf / cdf[-1]

    def sample_centre(self, rng: np.random.Generator) -> tuple[int, int]:
        """(row, col) drawn from the distribution."""
        flat = int(np.searchsorted(self._cdf, rng.random(), side="right"))
        row, col = divmod(min(flat, self._cdf.size - 1), self.shape[1])
        return row, col

    def __call__(self, rgb: U8Array, rng: np.random.Generator) -> U8Array:
        """A copy of the (H, W, 3) frame, occluded with probability config.prob."""
        if rgb.shape[:2] != self.shape:
            raise ValueError(f"frame {rgb.shape[:2]} != saliency grid {self.shape}")
        cfg = self.config
        if rng.random() >= cfg.prob:
            return rgb
        h, w = self.shape
        row, col = self.sample_centre(rng)
        box_h = max(1, round(h * rng.uniform(cfg.min_frac, cfg.max_frac)))
        box_w = max(1, round(w * rng.uniform(cfg.min_frac, cfg.max_frac)))
        gray = int(rng.integers(0, 256))
        r0, c0 = max(0, row - box_h // 2), max(0, col - box_w // 2)
        out = rgb.copy()
        out[r0 : r0 + box_h, c0 : c0 + box_w] = gray
        return out


@dataclass(frozen=True)
class JitterConfig:
    """Photometric jitter of a training frame, strength s: brightness gain exp(U(-s, s)),
    per-channel gains exp(U(-s/3, s/3)), gamma exp(U(-s/2, s/2)) and contrast
    exp(U(-s/2, s/2)) about the frame's mean. 0 switches it off."""

    strength: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.strength) and 0.0 <= self.strength <= 2.0):
            raise ValueError("JitterConfig.strength must be in [0, 2]")


class PhotometricJitter:
    """Random light of a training frame, for every method alike (issue 15, not in the paper).

    The test drives are at other hours (dawn, dusk, night) than the training drives (day,
    ml/sim/world.py), and a net trained on daylight colours alone learns them as part of the
    place: measured on the tiny world, a seg net placed its training drives within 9 m on
    average but the dusk test drive no better than the mean position. Varying brightness,
    colour balance, gamma and contrast in training makes the light a nuisance, not a cue.
    """

    def __init__(self, config: JitterConfig | None = None) -> None:
        self.config = config or JitterConfig()

    def __call__(self, rgb: U8Array, rng: np.random.Generator) -> U8Array:
        s = self.config.strength
        if s == 0:
            return rgb
        gain = math.exp(rng.uniform(-s, s)) * np.exp(rng.uniform(-s / 3, s / 3, 3))
        gamma = math.exp(rng.uniform(-s / 2, s / 2))
        contrast = math.exp(rng.uniform(-s / 2, s / 2))
        x = (rgb.astype(np.float32) / 255.0) ** gamma * gain.astype(np.float32)
        mean = float(x.mean())
        x = mean + contrast * (x - mean)
        return np.asarray(np.clip(x * 255.0 + 0.5, 0, 255), dtype=np.uint8)


class Compose:
    """Frame augmentations applied in order, drawing from one generator (deterministic)."""

    def __init__(self, *steps: Callable[[U8Array, np.random.Generator], U8Array]) -> None:
        self.steps = steps

    def __call__(self, rgb: U8Array, rng: np.random.Generator) -> U8Array:
        for step in self.steps:
            rgb = step(rgb, rng)
        return rgb
