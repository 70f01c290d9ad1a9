"""The trajectory net (paper § Learning to Navigate) and the blocks its baselines share.

Three branches, fused: the current RGB frame, the stack of three grayscale frames of the last
2 s (motion), and the two 1 px = 1 m binary map crops (all roads; the route only), centred on
the car and rotated to its heading. The output is 7 ego-frame points (x forward, y left), one
per second; speed and steering per second follow from them through ml/trajectory.py.

Inputs of every navigation net (all uint8, normalised inside the net so a DataLoader worker
only copies bytes):

    rgb   (B, 3, H, W)       the current frame, e.g. 90 x 160
    gray  (B, 3, H', W')     past gray frames, oldest last, e.g. 54 x 96
    maps  (B, 2, S, S)       MAP_ALL, MAP_ROUTE channels, e.g. 128 x 128

Output of `TrajectoryNet.forward`: (traj_m (B, K, 7, 2), logits (B, K)). K = 1 is the paper's
net (logits all zero); K > 1 is the multi-modal head (beyond the paper, as openpilot's
planner): K trajectories with a confidence each, trained winner-takes-all.

Budgets: every method of the navigation table keeps its backbone (everything before the head)
within +-20 % of the others in parameters and FLOPs (`backbone_budget`), so Table 2 compares
formulations, not sizes; the widths below were set with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from ml.nets.budget import NetBudget
from ml.trajectory import TRAJ_STEPS

MAP_ALL = 0  # channel of the all-roads crop
MAP_ROUTE = 1  # channel of the route-only crop
MAP_CHANNELS = 2
GRAY_FRAMES = 3
RGB_HW_PX = (90, 160)
GRAY_HW_PX = (54, 96)
CROP_PX = 128
FUSED_DIM = 256
# The head predicts points in units of 10 m: targets reach ~100 m at 7 s, and unit-scale
# outputs keep the first steps of Adam from being dominated by the far points.
TRAJ_SCALE_M = 10.0


def unit(x: torch.Tensor) -> torch.Tensor:
    """uint8 image tensor -> float in [-0.5, 0.5]."""
    return x.float() / 255.0 - 0.5


class ConvBranch(nn.Module):
    """Stride-2 3 x 3 conv + BatchNorm + ReLU per width, pooled to pool_hw, to `out_dim`.

    The pooling keeps a coarse grid rather than one global average: where the road bends in
    the crop, and where the lane is in the frame, is the information.
    """

    def __init__(
        self,
        in_ch: int,
        widths: Sequence[int],
        out_dim: int,
        pool_hw: tuple[int, int],
        kernel: int = 3,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_ch
        for w in widths:
            layers += [
                nn.Conv2d(c, w, kernel, stride=2, padding=kernel // 2, bias=False),
                nn.BatchNorm2d(w),
                nn.ReLU(inplace=True),
            ]
            c = w
        self.convs = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(pool_hw)
        self.fc = nn.Sequential(nn.Linear(c * pool_hw[0] * pool_hw[1], out_dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) float -> (B, out_dim)."""
        return self.fc(torch.flatten(self.pool(self.convs(x)), 1))  # type: ignore[no-any-return]


@dataclass(frozen=True)
class BackboneSpec:
    """Widths per branch (None: branch absent) and the per-branch feature size."""

    rgb: tuple[int, ...] | None
    gray: tuple[int, ...] | None
    maps: tuple[int, ...] | None
    branch_dim: int = 128
    fused_dim: int = FUSED_DIM
    kernel: int = 3

    def __post_init__(self) -> None:
        if self.rgb is None and self.gray is None and self.maps is None:
            raise ValueError("BackboneSpec: at least one branch")
        if self.branch_dim < 1 or self.fused_dim < 1:
            raise ValueError("BackboneSpec: branch_dim and fused_dim must be >= 1")


class Backbone(nn.Module):
    """Branches over (rgb, gray, maps), concatenated and fused: -> (B, fused_dim)."""

    def __init__(self, spec: BackboneSpec) -> None:
        super().__init__()
        self.spec = spec
        dim = spec.branch_dim
        k = spec.kernel
        self.rgb = ConvBranch(3, spec.rgb, dim, (3, 5), k) if spec.rgb else None
        self.gray = ConvBranch(GRAY_FRAMES, spec.gray, dim, (3, 5), k) if spec.gray else None
        self.maps = ConvBranch(MAP_CHANNELS, spec.maps, dim, (4, 4), k) if spec.maps else None
        n = sum(b is not None for b in (self.rgb, self.gray, self.maps))
        self.fuse = nn.Sequential(nn.Linear(n * dim, spec.fused_dim), nn.ReLU())

    def forward(self, rgb: torch.Tensor, gray: torch.Tensor, maps: torch.Tensor) -> torch.Tensor:
        feats = []
        if self.rgb is not None:
            feats.append(self.rgb(unit(rgb)))
        if self.gray is not None:
            feats.append(self.gray(unit(gray)))
        if self.maps is not None:
            feats.append(self.maps(unit(maps)))
        return self.fuse(torch.cat(feats, dim=1))  # type: ignore[no-any-return]


# Three branches share the budget; without the map the two others widen to keep it.
OURS_SPEC = BackboneSpec(rgb=(16, 32, 48, 64), gray=(16, 32, 48, 64), maps=(16, 32, 48, 64))
OURS_NOMAP_SPEC = BackboneSpec(rgb=(22, 44, 60, 88), gray=(22, 44, 60, 88), maps=None)


class TrajectoryNet(nn.Module):
    """Backbone -> K trajectories of 7 ego points (+ a confidence logit each when K > 1)."""

    def __init__(self, spec: BackboneSpec = OURS_SPEC, modes: int = 1) -> None:
        super().__init__()
        if modes < 1:
            raise ValueError("modes must be >= 1")
        self.modes = modes
        self.backbone = Backbone(spec)
        self.head = nn.Linear(spec.fused_dim, modes * TRAJ_STEPS * 2 + (modes if modes > 1 else 0))

    def forward(
        self, rgb: torch.Tensor, gray: torch.Tensor, maps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> traj_m (B, K, 7, 2) ego metres, logits (B, K) (zeros when K = 1)."""
        out = self.head(self.backbone(rgb, gray, maps))
        b, k = out.shape[0], self.modes
        n_traj = k * TRAJ_STEPS * 2
        traj = out[:, :n_traj].reshape(b, k, TRAJ_STEPS, 2) * TRAJ_SCALE_M
        logits = out[:, n_traj:] if k > 1 else out.new_zeros(b, 1)
        return traj, logits


def mean_euclidean_loss(pred_m: torch.Tensor, true_m: torch.Tensor) -> torch.Tensor:
    """The paper's loss: mean over the N = 7 points (and the batch) of ||p_true - p_pred||.

    pred_m, true_m (..., N, 2) -> scalar.
    """
    dist: torch.Tensor = torch.linalg.vector_norm(pred_m - true_m, dim=-1)
    return dist.mean()


def winner_takes_all_loss(
    traj_m: torch.Tensor, logits: torch.Tensor, true_m: torch.Tensor, conf_weight: float = 1.0
) -> torch.Tensor:
    """Multi-modal loss: the paper's loss on the hypothesis closest to the truth (only it
    learns the trajectory, so the others stay free for other manoeuvres) + cross-entropy
    teaching the confidences which one that was.

    traj_m (B, K, N, 2), logits (B, K), true_m (B, N, 2) -> scalar. With K = 1 it is
    exactly `mean_euclidean_loss`.
    """
    point_dist: torch.Tensor = torch.linalg.vector_norm(traj_m - true_m[:, None], dim=-1)
    dist = point_dist.mean(dim=-1)  # (B, K)
    best = dist.argmin(dim=1)
    wta = dist.gather(1, best[:, None]).mean()
    if traj_m.shape[1] == 1:
        return wta
    conf: torch.Tensor = nn.functional.cross_entropy(logits, best)
    return wta + conf_weight * conf


def best_mode(traj_m: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """(B, K, N, 2), (B, K) -> the most confident hypothesis (B, N, 2)."""
    idx = logits.argmax(dim=1)
    return traj_m[torch.arange(traj_m.shape[0], device=traj_m.device), idx]


def example_inputs(
    batch: int = 1,
    rgb_hw_px: tuple[int, int] = RGB_HW_PX,
    gray_hw_px: tuple[int, int] = GRAY_HW_PX,
    crop_px: int = CROP_PX,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Zero uint8 inputs of the navigation nets' shapes (for budgets, export, smoke tests)."""
    return (
        torch.zeros(batch, 3, *rgb_hw_px, dtype=torch.uint8),
        torch.zeros(batch, GRAY_FRAMES, *gray_hw_px, dtype=torch.uint8),
        torch.zeros(batch, MAP_CHANNELS, crop_px, crop_px, dtype=torch.uint8),
    )


def backbone_budget(model: nn.Module, inputs: Sequence[torch.Tensor] | None = None) -> NetBudget:
    """Parameters and forward FLOPs (one example) of `model.backbone`.

    The three-input counterpart of ml.nets.budget.measure (same counting: a multiply-add is 2
    FLOPs; BatchNorm, ReLU and pooling are not counted), so ml.nets.budget.within applies.
    """
    backbone = model.backbone
    if not isinstance(backbone, nn.Module):
        raise TypeError("model has no .backbone module")
    args = tuple(inputs) if inputs is not None else example_inputs()
    params = sum(p.numel() for p in backbone.parameters() if p.requires_grad)
    was_training = backbone.training
    backbone.eval()
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            backbone(*args)
    finally:
        backbone.train(was_training)
    return NetBudget(params=params, flops=int(counter.get_total_flops()))
