"""ONNX export of a trained net and its parity check against torch (issue 17).

The export uses torch's TorchScript-based exporter (`dynamo=False`): the torch.export-based
one needs onnxscript, which navloc does not depend on, and the nets here are plain
feed-forward graphs that trace exactly. The batch axis is dynamic, so a phone can run one
frame and a bench a batch. Written to a temp name and renamed (DESIGN.md, convention 2).

Input layouts (what `ml.infer` feeds): the localizer takes `rgb` (N, 3, H, W) float32
normalised (ml.data.localize.normalize_rgb) and returns `logits` (N, C, h, w); the navigator
takes `rgb`, `gray`, `maps` uint8 and returns `traj_m` (N, K, 7, 2) and `logits` (N, K).
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

LOCALIZER_INPUTS = ("rgb",)
LOCALIZER_OUTPUTS = ("logits",)
NAVIGATOR_INPUTS = ("rgb", "gray", "maps")
NAVIGATOR_OUTPUTS = ("traj_m", "logits")
OPSET = 17
PARITY_TOL = 1e-4  # max abs difference onnxruntime vs torch the export must meet


class ExportError(RuntimeError):
    """The exported model does not reproduce torch's outputs within PARITY_TOL."""


class _PoolAsMatmul(nn.Module):
    """AdaptiveAvgPool2d for one fixed input size, as two averaging matrices.

    The TorchScript exporter refuses adaptive pooling whose output size does not divide the
    input's (the navigator pools 4 x 6 features to 3 x 5); the same region means (PyTorch's
    windows: floor(i in / out) to ceil((i + 1) in / out)) as matrix products export anywhere.
    """

    def __init__(self, in_hw: tuple[int, int], out_hw: tuple[int, int]) -> None:
        super().__init__()
        self.register_buffer("rows", _averaging(in_hw[0], out_hw[0]))
        self.register_buffer("cols", _averaging(in_hw[1], out_hw[1]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows: torch.Tensor = self.rows  # type: ignore[assignment]
        cols: torch.Tensor = self.cols  # type: ignore[assignment]
        return torch.matmul(torch.matmul(rows, x), cols.transpose(0, 1))


def _averaging(n_in: int, n_out: int) -> torch.Tensor:
    m = torch.zeros(n_out, n_in)
    for i in range(n_out):
        a, b = (i * n_in) // n_out, math.ceil((i + 1) * n_in / n_out)
        m[i, a:b] = 1.0 / (b - a)
    return m


def exportable(model: nn.Module, example_inputs: Sequence[torch.Tensor]) -> nn.Module:
    """A copy of model (eval mode) with every adaptive average pool fixed to the input size
    it sees on example_inputs (_PoolAsMatmul); the same function for those input sizes."""
    model = copy.deepcopy(model).eval()
    sizes: dict[str, tuple[int, int]] = {}
    hooks = []
    for name, module in model.named_modules():
        if isinstance(module, nn.AdaptiveAvgPool2d):

            def record(mod: nn.Module, args: tuple[torch.Tensor, ...], key: str = name) -> None:
                sizes[key] = (int(args[0].shape[-2]), int(args[0].shape[-1]))

            hooks.append(module.register_forward_pre_hook(record))
    with torch.inference_mode():
        model(*example_inputs)
    for hook in hooks:
        hook.remove()
    for name, in_hw in sizes.items():
        parent_name, _, attr = name.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        pool = getattr(parent, attr)
        out = pool.output_size
        out_hw = (out, out) if isinstance(out, int) else (int(out[0]), int(out[1]))
        setattr(parent, attr, _PoolAsMatmul(in_hw, out_hw))
    return model


def export_onnx(
    model: nn.Module,
    example_inputs: Sequence[torch.Tensor],
    input_names: Sequence[str],
    output_names: Sequence[str],
    path: Path,
) -> Path:
    """Export `model` (in eval mode; its spatial input sizes fixed to the example's, the
    batch axis dynamic) to `path`; returns path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = exportable(model, example_inputs)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    axes = {name: {0: "batch"} for name in (*input_names, *output_names)}
    try:
        with warnings.catch_warnings():
            # The legacy exporter's deprecation notice: chosen on purpose (module docstring).
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(
                model,
                tuple(example_inputs),
                str(tmp),
                input_names=list(input_names),
                output_names=list(output_names),
                dynamic_axes=axes,
                opset_version=OPSET,
                dynamo=False,
            )
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def max_abs_diff(model: nn.Module, path: Path, inputs: Sequence[torch.Tensor]) -> float:
    """Largest |onnxruntime - torch| over every output on the same inputs."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    got = session.run(None, {n: x.cpu().numpy() for n, x in zip(names, inputs, strict=True)})
    with torch.inference_mode():
        out = model.eval()(*inputs)
    want = out if isinstance(out, tuple | list) else (out,)
    if len(want) != len(got):
        raise ExportError(f"onnx gives {len(got)} outputs, torch {len(want)}")
    return max(
        float(np.max(np.abs(np.asarray(g, np.float64) - w.detach().cpu().double().numpy())))
        for g, w in zip(got, want, strict=True)
    )


def export_checked(
    model: nn.Module,
    example_inputs: Sequence[torch.Tensor],
    input_names: Sequence[str],
    output_names: Sequence[str],
    path: Path,
    tol: float = PARITY_TOL,
) -> float:
    """Export, then check parity on the example inputs; the max abs difference, or
    ExportError (and no file) when it exceeds tol."""
    export_onnx(model, example_inputs, input_names, output_names, path)
    diff = max_abs_diff(model, path, example_inputs)
    if not diff <= tol:
        Path(path).unlink(missing_ok=True)
        raise ExportError(f"onnxruntime differs from torch by {diff:.3g} > {tol:g}")
    return diff
