"""The localizer and the navigator under torchrun: two real DDP processes (gloo on CPU) on the
tiny prepared world keep identical weights, and their checkpoint resumes on one process.

tests/ml/test_train_ddp.py holds the loop's DDP contract on its toy task; this holds it on the
two nets that the train.localizer and train.navigator jobs run, with their own data sharding.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import torch

from ml.train import CHECKPOINT, TrainConfig, make_model, make_task
from tests.ml.nets.localizer_setup import TINY_SIZES
from tests.ml.train_runner import run_train

pytestmark = pytest.mark.slow  # the tiny world is simulated and prepared first (minutes)
RUN_TIMEOUT_S = 600  # a guard against a hung rendezvous, not a timing assertion
STEPS = 3


def _config(task: str, manifest: Path, steps: int = STEPS) -> TrainConfig:
    options: dict[str, str | int | float | bool] = {"manifest": str(manifest)}
    if task == "localizer":
        options |= {"method": "ours2", **TINY_SIZES}
    else:
        options |= {"method": "ours", "frame_stride": 5}
    return TrainConfig(
        task=task, task_options=options, steps=steps, batch_size=4, lr=1e-3, seed=5, log_every=1
    )


def _run(config: TrainConfig, out: Path, nproc: int | None) -> subprocess.CompletedProcess[str]:
    return run_train(config, out, nproc, RUN_TIMEOUT_S)


def _load(path: Path) -> dict[str, torch.Tensor]:
    state: dict[str, torch.Tensor] = torch.load(path, weights_only=True)
    return state


@pytest.mark.parametrize("task", ["localizer", "navigator"])
def test_two_ranks_train_one_model_that_resumes_on_one_process(
    tiny_world: Path, tmp_path: Path, task: str
) -> None:
    config = _config(task, tiny_world / "manifest.json")
    out = tmp_path / "ddp"
    proc = _run(config, out, nproc=2)
    rank0, rank1 = _load(out / "rank-0.weights.pt"), _load(out / "rank-1.weights.pt")
    assert rank0.keys() == rank1.keys()
    model = make_model(config, make_task(config))
    initial = model.state_dict()
    # Parameters: DDP averaged every step's gradients, so both ranks hold the same. Batch
    # norm's running statistics are buffers: DDP gives every forward rank 0's, and each rank
    # then updates them on its own shard, so only rank 0's (the checkpoint's) are the model's.
    parameters = [name for name, _ in model.named_parameters()]
    for name in parameters:
        assert torch.equal(rank0[name], rank1[name]), name
    assert any(not torch.equal(rank0[n], initial[n]) for n in parameters), "no weight moved"
    saved = torch.load(out / CHECKPOINT, weights_only=True)
    assert saved["step"] == STEPS
    assert all(torch.equal(saved["model"][k], v) for k, v in rank0.items())
    assert f"step {STEPS} loss" in proc.stderr

    # The same run goes on where a machine with one process picks it up.
    more = _run(_config(task, tiny_world / "manifest.json", steps=STEPS + 2), out, nproc=None)
    assert "resuming 2-process training on 1 processes" in more.stderr
    assert torch.load(out / CHECKPOINT, weights_only=True)["step"] == STEPS + 2
