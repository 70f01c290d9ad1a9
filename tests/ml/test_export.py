"""ONNX export: onnxruntime reproduces torch within 1e-4 on the real nets (issue 17)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from ml.export import (
    LOCALIZER_INPUTS,
    LOCALIZER_OUTPUTS,
    NAVIGATOR_INPUTS,
    NAVIGATOR_OUTPUTS,
    ExportError,
    export_checked,
    max_abs_diff,
)
from ml.infer import OnnxForward, TorchForward
from ml.nets.localizer import Localizer, LocalizerConfig
from ml.nets.navigator import OURS_SPEC, TrajectoryNet, example_inputs


def _trained_a_little(model: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> None:
    """Two optimiser steps, so BatchNorm statistics and weights are not their initial values
    (a parity test on untouched weights could miss an export that drops running stats)."""
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    model.train()
    for _ in range(2):
        out = model(*inputs)
        loss = (out[0] if isinstance(out, tuple) else out).float().pow(2).mean()
        opt.zero_grad()
        torch.autograd.backward(loss)
        opt.step()
    model.eval()


def test_localizer_onnx_matches_torch(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = Localizer(LocalizerConfig(out_maps=2))
    x = torch.randn(2, 3, 90, 160)
    _trained_a_little(model, (x,))
    path = tmp_path / "loc.onnx"
    diff = export_checked(model, (x,), LOCALIZER_INPUTS, LOCALIZER_OUTPUTS, path)
    assert diff <= 1e-4
    # Other inputs and another batch size than the export's example.
    other = (torch.randn(3, 3, 90, 160) * 2.0,)
    assert max_abs_diff(model, path, other) <= 1e-4
    onnx_out = OnnxForward(path)(other[0].numpy())[0]
    torch_out = TorchForward(model)(other[0].numpy())[0]
    assert onnx_out.shape == (3, 2, 128, 128)
    assert float(np.max(np.abs(onnx_out - torch_out))) <= 1e-4


def test_navigator_onnx_matches_torch(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = TrajectoryNet(OURS_SPEC, modes=3)
    gen = torch.Generator().manual_seed(1)
    rgb, gray, maps = (
        torch.randint(0, 256, t.shape, generator=gen, dtype=torch.uint8)
        for t in example_inputs(batch=2)
    )
    _trained_a_little(model, (rgb, gray, maps))
    path = tmp_path / "nav.onnx"
    diff = export_checked(model, (rgb, gray, maps), NAVIGATOR_INPUTS, NAVIGATOR_OUTPUTS, path)
    assert diff <= 1e-4
    traj, logits = OnnxForward(path)(rgb.numpy(), gray.numpy(), maps.numpy())
    assert traj.shape == (2, 3, 7, 2) and logits.shape == (2, 3)


def test_parity_failure_removes_the_file(tmp_path: Path) -> None:
    """A tolerance no float export meets (negative) must raise and leave no file behind."""
    model = torch.nn.Sequential(torch.nn.Linear(4, 2))
    path = tmp_path / "bad.onnx"
    with pytest.raises(ExportError):
        export_checked(model, (torch.randn(1, 4),), ("x",), ("y",), path, tol=-1.0)
    assert not path.exists()
