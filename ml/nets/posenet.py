"""Localization by regression: PoseNet (Kendall et al. 2015) and its learned loss weights
(Kendall & Cipolla 2017), reduced to the 3-DOF pose of a car on a 2-D map (paper § Localization
by Regression: "we keep exactly the same setting and evaluate only the pose components of
interest").

The net regresses the position in *normalised* map units (the output grid's centre at 0, its
half-extent at 1, `PoseNorm`) and the heading as a (cos, sin) vector; the quaternion of the
original becomes this 2-vector. Losses, per sample, with x the position and q the heading vector:

- 2015: ||x - x_hat||_2 + beta * ||q - q_hat||_2 (beta a hyperparameter; beta = 1 here in
  normalised units balances both terms for a town of a few hundred metres, i.e. ~beta x
  half-extent in metres);
- 2017: L_x * exp(-s_x) + s_x + L_q * exp(-s_q) + s_q with s = log sigma^2 learned per task
  (initialised to 0 and -3 as in the 2017 paper).

Shapes: input (N, 3, H, W); output (N, 4) with the named slices XY and HEADING.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ml.nets.blocks import Encoder, GlobalHead, StandardizeInput

XY = slice(0, 2)
HEADING = slice(2, 4)  # (cos, sin) of heading_rad, not normalised by the net
LOG_VAR_INIT = (0.0, -3.0)  # (s_x, s_q), Kendall & Cipolla 2017 § 3.3


@dataclass(frozen=True)
class PoseNetConfig:
    in_size_px: tuple[int, int] = (160, 90)
    width: int = 18  # wider than the localizer's encoder: it has no decoder (budget.py)
    depth: int = 1
    reduce_ch: int = 32
    hidden: int = 1024
    dropout: float = 0.3
    learn_weights: bool = False  # True: PoseNet 2017
    beta: float = 1.0  # the 2015 loss's orientation weight (normalised position units)
    standardize: bool = False  # per-image input standardisation (blocks.StandardizeInput)

    def __post_init__(self) -> None:
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("PoseNetConfig.dropout must be in [0, 1)")
        if self.beta <= 0:
            raise ValueError("PoseNetConfig.beta must be > 0")


@dataclass(frozen=True)
class PoseNorm:
    """Local metres <-> normalised units: xy_norm = (xy_m - centre_m) / half_extent_m."""

    centre_x_m: float
    centre_y_m: float
    half_extent_m: float

    def to_norm(self, xy_m: torch.Tensor) -> torch.Tensor:
        centre = xy_m.new_tensor((self.centre_x_m, self.centre_y_m))
        return (xy_m - centre) / self.half_extent_m

    def to_m(self, xy_norm: torch.Tensor) -> torch.Tensor:
        centre = xy_norm.new_tensor((self.centre_x_m, self.centre_y_m))
        return xy_norm * self.half_extent_m + centre


class PoseNet(nn.Module):
    """Frame -> (x, y) normalised and (cos, sin) of the heading; see the module docstring."""

    def __init__(self, config: PoseNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or PoseNetConfig()
        self.norm: nn.Module = StandardizeInput() if cfg.standardize else nn.Identity()
        self.encoder = Encoder(cfg.width, cfg.depth)
        feat_px = self.encoder.feature_size_px(cfg.in_size_px)
        self.head = GlobalHead(self.encoder.out_channels, feat_px, cfg.reduce_ch, cfg.hidden)
        self.fc = nn.Sequential(
            nn.Dropout(cfg.dropout), nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU()
        )
        self.out = nn.Linear(cfg.hidden, 4)
        # Learned homoscedastic weights live in the model so they are checkpointed with it.
        self.log_var = nn.Parameter(torch.tensor(LOG_VAR_INIT), requires_grad=cfg.learn_weights)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.out(self.fc(self.head(self.encoder(self.norm(x)))))
        return out

    def loss(
        self, pred: torch.Tensor, xy_norm: torch.Tensor, heading_rad: torch.Tensor
    ) -> torch.Tensor:
        """PoseNet 2015 or 2017 loss (module docstring); pred (N, 4), xy_norm (N, 2)."""
        q = torch.stack((torch.cos(heading_rad), torch.sin(heading_rad)), dim=1)
        loss_x = torch.linalg.vector_norm(pred[:, XY] - xy_norm, dim=1).mean()
        loss_q = torch.linalg.vector_norm(pred[:, HEADING] - q, dim=1).mean()
        if not self.config.learn_weights:
            loss: torch.Tensor = loss_x + self.config.beta * loss_q
            return loss
        s_x, s_q = self.log_var[0], self.log_var[1]
        learned: torch.Tensor = loss_x * torch.exp(-s_x) + s_x + loss_q * torch.exp(-s_q) + s_q
        return learned


def decode_pose(pred: torch.Tensor, norm: PoseNorm) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 4) net output -> (xy_m (N, 2), heading_rad (N,))."""
    heading = torch.atan2(pred[:, HEADING][:, 1], pred[:, HEADING][:, 0])
    return norm.to_m(pred[:, XY]), heading
