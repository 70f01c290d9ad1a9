"""Shared building blocks of the nets: conv-BN-ReLU, residual down blocks, upsampling blocks and
the small image encoder every localization method shares (so Table 1 compares heads and losses,
not backbones).

Every ReLU is its own `nn.ReLU` module, never `F.relu` and never reused: guided backpropagation
(`ml.augment`, captum) works by hooking each ReLU module's backward pass.

Shapes: images (N, 3, H, W) float; feature maps (N, C, H / 2^k, W / 2^k).
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn


def conv_out_px(size_px: int, stride: int) -> int:
    """Output length of a 'same'-padded conv with this stride (ceil division)."""
    return math.ceil(size_px / stride)


class ConvBNReLU(nn.Sequential):
    """k x k conv (no bias: BN has one) -> BatchNorm -> ReLU; 'same' padding."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1) -> None:
        super().__init__(
            nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(out_ch),
            nn.ReLU(),
        )


class ResBlock(nn.Module):
    """Two 3x3 conv-BN with an identity (or 1x1 projection) skip, ReLU after the sum."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(out_ch),
            nn.ReLU(),
            nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_ch),
        )
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.skip = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )
        self.act = nn.ReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.act(self.body(x) + self.skip(x))
        return out


class DownBlock(ResBlock):
    """A residual block that halves the resolution."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__(in_ch, out_ch, stride=2)


class UpBlock(nn.Module):
    """x2 bilinear upsampling then a 3x3 conv-BN-ReLU (no transposed conv: no checkerboard)."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)
        self.conv = ConvBNReLU(in_ch, out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.conv(self.up(x))
        return out


ENCODER_STRIDE = 16


class Encoder(nn.Module):
    """A small residual encoder: (N, 3, H, W) -> (N, 8 * width, ceil(H / 16), ceil(W / 16)).

    A 5x5 stride-2 stem and three stride-2 residual stages, each followed by `depth - 1` more
    residual blocks at its resolution. Sized for 160 x 90 frames on 2 CPU cores.
    """

    def __init__(self, width: int = 16, depth: int = 1) -> None:
        super().__init__()
        if width < 1 or depth < 1:
            raise ValueError("Encoder width and depth must be >= 1")
        chans = [width, 2 * width, 4 * width, 8 * width]
        layers: list[nn.Module] = [ConvBNReLU(3, chans[0], kernel=5, stride=2)]
        for c_in, c_out in itertools.pairwise(chans):
            layers.append(DownBlock(c_in, c_out))
            layers.extend(ResBlock(c_out, c_out) for _ in range(depth - 1))
        self.layers = nn.Sequential(*layers)
        self.out_channels = chans[-1]

    def feature_size_px(self, in_size_px: tuple[int, int]) -> tuple[int, int]:
        """(width, height) of the output feature map for an (width, height) input."""
        w, h = in_size_px
        for _ in range(4):
            w, h = conv_out_px(w, 2), conv_out_px(h, 2)
        return w, h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.layers(x)
        return out


class GlobalHead(nn.Module):
    """Encoder features -> a vector: 1x1 reduction, flatten, fully connected, ReLU.

    Flattening (not global pooling) keeps where in the image each feature sits: the skyline's
    layout is what tells places apart (paper § A Deeper Look).
    """

    def __init__(
        self, in_ch: int, feature_size_px: tuple[int, int], reduce_ch: int, out_dim: int
    ) -> None:
        super().__init__()
        w, h = feature_size_px
        self.reduce = ConvBNReLU(in_ch, reduce_ch, kernel=1)
        self.fc = nn.Linear(reduce_ch * w * h, out_dim)
        self.act = nn.ReLU()

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.act(self.fc(torch.flatten(self.reduce(feats), 1)))
        return out


class StandardizeInput(nn.Module):
    """Each image's channels to zero mean and unit std over its pixels: (N, 3, H, W) -> same.

    The global light of a frame (day, dusk, night: the test drives' hours differ from the
    training drives') then reaches the net only through the image's structure; no
    parameters, so the budgets do not change.
    """

    def __init__(self, eps: float = 1e-3) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean = x.mean(dim=(2, 3), keepdim=True)
        std = x.std(dim=(2, 3), keepdim=True)
        return (x - mean) / (std + self.eps)


def pooled_descriptor(feats: torch.Tensor, grid: tuple[int, int] = (4, 2)) -> torch.Tensor:
    """(N, C, h, w) features -> (N, C * gw * gh) L2-normalised descriptor.

    Average-pooled to a coarse (gw, gh) grid rather than to one cell, so the descriptor keeps
    the rough layout of the view (left buildings vs right buildings), which a single global
    average throws away.
    """
    gw, gh = grid
    pooled = nn.functional.adaptive_avg_pool2d(feats, (gh, gw))
    return nn.functional.normalize(torch.flatten(pooled, 1), dim=1)
