"""Parameter and FLOP budgets of a net, so Table 1 compares methods at equal cost (issue 15:
the backbone's parameter and FLOP budgets stay within +-20 % across methods).

FLOPs are counted by `torch.utils.flop_counter.FlopCounterMode` on one forward pass of a
batch of one (it counts 2 per multiply-add of convolutions and matrix products; BatchNorm,
ReLU and pooling are not counted, and are small beside them).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode


@dataclass(frozen=True)
class NetBudget:
    params: int  # trainable parameters
    flops: int  # forward FLOPs for one input


def measure(model: nn.Module, in_size_px: tuple[int, int]) -> NetBudget:
    """Trainable parameters and forward FLOPs of `model` on one (3, H, W) input."""
    w, h = in_size_px
    params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model(torch.zeros(1, 3, h, w))
    finally:
        model.train(was_training)
    return NetBudget(params=params, flops=int(counter.get_total_flops()))


def spread(budgets: Mapping[str, NetBudget], reference: str) -> dict[str, tuple[float, float]]:
    """Each net's (params, flops) as ratios to the reference net's."""
    ref = budgets[reference]
    return {k: (b.params / ref.params, b.flops / ref.flops) for k, b in budgets.items()}


def within(budgets: Mapping[str, NetBudget], reference: str, tolerance: float = 0.2) -> bool:
    """True when every net's params and FLOPs are within +-tolerance of the reference's."""
    return all(
        abs(p - 1.0) <= tolerance and abs(f - 1.0) <= tolerance
        for p, f in spread(budgets, reference).values()
    )
