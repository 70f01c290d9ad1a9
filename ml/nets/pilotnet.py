"""PilotNet-7: Bojarski et al.'s end-to-end steering net, made to output 7 seconds of commands.

Paper § Learning to Navigate, Experiments: the NVIDIA baseline "learns only from single
frames, as it was designed for", modified "to output steering commands for 7 time steps
instead of just one". Its shape is PilotNet's: three 5 x 5 stride-2 convolutions, two 3 x 3
ones, then fully connected layers narrowing to the output; the widths are scaled so that its
backbone matches the trajectory net's parameter and FLOP budget (ml/nets/navigator.py).

Every command net (this one and Hecker-7) takes the same (rgb, gray, maps) inputs as the
trajectory net, ignoring what it does not use, and outputs (speed_mps (B, 7), steering_rad
(B, 7)): the per-second commands of ml/trajectory.py, turned into positions by its inverse for
scoring. The raw head output is laid out as COMMANDS_SPEED, COMMANDS_STEER.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import nn

from ml.nets.navigator import unit
from ml.trajectory import TRAJ_STEPS

COMMANDS_SPEED = slice(0, TRAJ_STEPS)
COMMANDS_STEER = slice(TRAJ_STEPS, 2 * TRAJ_STEPS)
# Output units: 10 m/s and 0.5 rad. Steering here is the direction of each second's step in
# the ego frame at t (ml/trajectory.py), so a 90 degree turn reaches ~1.5 rad by 7 s.
SPEED_SCALE_MPS = 10.0
STEER_SCALE_RAD = 0.5


class CommandNet(nn.Module):
    """Backbone -> Linear -> (speed_mps (B, 7), steering_rad (B, 7))."""

    def __init__(self, backbone: nn.Module, feature_dim: int) -> None:
        super().__init__()
        self.backbone = backbone
        self.head = nn.Linear(feature_dim, 2 * TRAJ_STEPS)

    def forward(
        self, rgb: torch.Tensor, gray: torch.Tensor, maps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.head(self.backbone(rgb, gray, maps))
        return out[:, COMMANDS_SPEED] * SPEED_SCALE_MPS, out[:, COMMANDS_STEER] * STEER_SCALE_RAD


class PilotNetBackbone(nn.Module):
    """PilotNet's layers on the RGB frame only: (rgb, gray, maps) -> (B, fc[-1])."""

    def __init__(
        self,
        convs: Sequence[int] = (12, 24, 36, 48, 64),
        fc: Sequence[int] = (512, 128),
        pool_hw: tuple[int, int] = (3, 5),
    ) -> None:
        super().__init__()
        if len(convs) != 5:
            raise ValueError("PilotNet has five convolutions")
        layers: list[nn.Module] = []
        c = 3
        for i, w in enumerate(convs):
            # PilotNet: the first three 5 x 5 with stride 2, the last two 3 x 3 with stride 1.
            k, s = (5, 2) if i < 3 else (3, 1)
            layers += [nn.Conv2d(c, w, k, stride=s, padding=k // 2, bias=False)]
            layers += [nn.BatchNorm2d(w), nn.ReLU(inplace=True)]
            c = w
        # One more stride 2 than PilotNet's 66 x 200 input needed: our frames are 90 x 160
        # and the flattened grid must stay small for the fully connected layers.
        layers.append(nn.MaxPool2d(2))
        self.convs = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(pool_hw)
        dims = [c * pool_hw[0] * pool_hw[1], *fc]
        fcs: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            fcs += [nn.Linear(a, b), nn.ReLU()]
        self.fc = nn.Sequential(*fcs)
        self.out_dim = dims[-1]

    def forward(self, rgb: torch.Tensor, gray: torch.Tensor, maps: torch.Tensor) -> torch.Tensor:
        x = self.pool(self.convs(unit(rgb)))
        return self.fc(torch.flatten(x, 1))  # type: ignore[no-any-return]


def pilotnet7() -> CommandNet:
    backbone = PilotNetBackbone()
    return CommandNet(backbone, backbone.out_dim)
