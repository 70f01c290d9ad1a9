"""Localization by segmentation (paper § Localization by Segmentation, § A Deeper Look).

An encoder-decoder from one RGB frame to logit maps on the *output grid*, the area's map
raster resampled to the net's output size (`ml.data.localize.output_grid`):

- channel DOT: a disc of fixed pixel radius centred on the car's position (the base method,
  "seg", and Ours1);
- channel HALF_DOT (Ours2): the half of that disc on the side the car faces; the heading is the
  vector from the dot's centre to the half-dot's.

The image -> map mapping is not spatially aligned (a pixel of the frame says nothing about
which map pixel it is), so the encoder's features go through a fully connected bottleneck and
are reshaped into a coarse map (1/16 of the output size), which three upsampling blocks bring to
half the output size; the logits are then upsampled bilinearly to the full size. That last step
has no convolution: at full size a conv layer would cost more CPU time than the whole encoder,
and a disc's outline is smooth enough to be drawn from half-resolution logits.

Shapes: input (N, 3, H, W) normalised RGB; output (N, out_maps, out_h, out_w) logits.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import nn

from ml.nets.blocks import (
    ENCODER_STRIDE,
    Encoder,
    GlobalHead,
    StandardizeInput,
    UpBlock,
    pooled_descriptor,
)

# Output layout: named slices of the channel axis.
DOT = slice(0, 1)
HALF_DOT = slice(1, 2)
UP_STEPS = 4  # the seed map doubles 4 times (3 conv blocks, 1 bilinear): sizes are x16


@dataclass(frozen=True)
class LocalizerConfig:
    in_size_px: tuple[int, int] = (160, 90)  # (width, height) of the RGB input
    out_size_px: tuple[int, int] = (128, 128)  # (width, height) of the output grid
    out_maps: int = 1  # 1: dot; 2: dot + half-dot (Ours2)
    width: int = 16  # encoder width (channels of its first stage)
    depth: int = 1
    reduce_ch: int = 32
    bottleneck: int = 512
    seed_ch: int = 64  # channels of the coarse map the FC layer paints
    decoder_ch: tuple[int, ...] = (32, 16, 8)
    standardize: bool = False  # per-image input standardisation (blocks.StandardizeInput)

    def __post_init__(self) -> None:
        if self.out_maps not in (1, 2):
            raise ValueError("LocalizerConfig.out_maps must be 1 (dot) or 2 (dot + half-dot)")
        if len(self.decoder_ch) != UP_STEPS - 1:
            raise ValueError(f"LocalizerConfig.decoder_ch needs {UP_STEPS - 1} entries")
        step = 2**UP_STEPS
        for n in self.out_size_px:
            if n < step or n % step:
                raise ValueError(f"LocalizerConfig.out_size_px: multiples of {step}, got {n}")

    @property
    def seed_size_px(self) -> tuple[int, int]:
        w, h = self.out_size_px
        return w // 2**UP_STEPS, h // 2**UP_STEPS


class Localizer(nn.Module):
    """Frame -> dot (and half-dot) logit maps; see the module docstring."""

    def __init__(self, config: LocalizerConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or LocalizerConfig()
        self.norm: nn.Module = StandardizeInput() if cfg.standardize else nn.Identity()
        self.encoder = Encoder(cfg.width, cfg.depth)
        feat_px = self.encoder.feature_size_px(cfg.in_size_px)
        self.head = GlobalHead(self.encoder.out_channels, feat_px, cfg.reduce_ch, cfg.bottleneck)
        sw, sh = cfg.seed_size_px
        self.seed = nn.Sequential(nn.Linear(cfg.bottleneck, cfg.seed_ch * sw * sh), nn.ReLU())
        chans = [cfg.seed_ch, *cfg.decoder_ch]
        self.decoder = nn.Sequential(
            *(UpBlock(c_in, c_out) for c_in, c_out in itertools.pairwise(chans))
        )
        self.out = nn.Conv2d(chans[-1], cfg.out_maps, 1)
        self.final_up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        sw, sh = self.config.seed_size_px
        feats = self.encoder(self.norm(x))
        coarse = self.seed(self.head(feats)).view(-1, self.config.seed_ch, sh, sw)
        out: torch.Tensor = self.final_up(self.out(self.decoder(coarse)))
        return out

    def descriptor(self, x: torch.Tensor) -> torch.Tensor:
        """(N, D) L2-normalised global descriptor from the encoder (the retrieval baseline)."""
        return pooled_descriptor(self.encoder(self.norm(x)))


assert ENCODER_STRIDE == 2**UP_STEPS  # the seed map is the encoder's stride below the output
