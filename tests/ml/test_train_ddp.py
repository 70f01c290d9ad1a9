"""ml.train: two real DDP processes under torchrun (gloo on CPU), checkpoints and resume."""

import dataclasses
import json
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from ml.train import TrainConfig, make_model, make_task, train
from tests.ml.train_runner import run_train

# A guard against a hung rendezvous, not a timing assertion.
RUN_TIMEOUT_S = 120

State = dict[str, torch.Tensor]


def _config(**overrides: object) -> TrainConfig:
    base: dict[str, object] = {"steps": 6, "batch_size": 16, "lr": 0.01, "log_every": 1}
    return TrainConfig.from_json({**base, **overrides})


def _run(config: TrainConfig, out: Path, nproc: int | None) -> subprocess.CompletedProcess[str]:
    """`python -m ml.train`, or under torchrun with `nproc` processes when given."""
    return run_train(config, out, nproc, RUN_TIMEOUT_S)


def _load(path: Path) -> State:
    state: State = torch.load(path, weights_only=True)
    return state


def _checkpoint(out: Path) -> dict[str, object]:
    data: dict[str, object] = torch.load(out / "checkpoint.pt", weights_only=True)
    return data


def _equal(a: State, b: State) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _initial(config: TrainConfig) -> State:
    return make_model(config, make_task(config)).state_dict()


@pytest.fixture(scope="module")
def straight_ddp_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """6 steps on 2 ranks in one go: checked itself, and the reference for resume."""
    out = tmp_path_factory.mktemp("ddp") / "straight"
    _run(_config(), out, nproc=2)
    return out


def test_two_ranks_hold_identical_changed_weights(straight_ddp_run: Path) -> None:
    config, out = _config(), straight_ddp_run
    rank0, rank1 = _load(out / "rank-0.weights.pt"), _load(out / "rank-1.weights.pt")
    assert _equal(rank0, rank1)
    assert not any(torch.equal(rank0[k], v) for k, v in _initial(config).items())
    saved = _checkpoint(out)
    assert saved["step"] == 6
    assert _equal(saved["model"], rank0)  # type: ignore[arg-type]
    assert TrainConfig.load(out / "config.json") == config


def test_ddp_resume_continues_from_the_saved_step(tmp_path: Path, straight_ddp_run: Path) -> None:
    resumed, straight = tmp_path / "resumed", straight_ddp_run
    _run(_config(steps=3), resumed, nproc=2)
    assert _checkpoint(resumed)["step"] == 3
    proc = _run(_config(steps=6), resumed, nproc=2)
    assert "resuming from step 3" in proc.stderr
    assert "step 4 loss" in proc.stderr
    assert "step 3 loss" not in proc.stderr
    assert _checkpoint(resumed)["step"] == 6
    # Same data order and optimizer state after the restart: 3 + 3 steps are 6 steps.
    assert _equal(_load(resumed / "rank-0.weights.pt"), _load(straight / "rank-0.weights.pt"))
    assert _equal(_load(resumed / "rank-1.weights.pt"), _load(resumed / "rank-0.weights.pt"))


def test_ddp_checkpoint_resumes_on_one_process(tmp_path: Path, straight_ddp_run: Path) -> None:
    out = tmp_path / "smaller-machine"
    shutil.copytree(straight_ddp_run, out)
    proc = _run(_config(steps=8), out, nproc=None)
    assert "resuming 2-process training on 1 processes" in proc.stderr
    assert _checkpoint(out)["step"] == 8


def test_single_process_without_torchrun(tmp_path: Path) -> None:
    config = _config(steps=4)
    out = tmp_path / "single"
    proc = _run(config, out, nproc=None)
    assert json.loads(proc.stdout.splitlines()[-1])["steps"] == 4
    assert _checkpoint(out)["step"] == 4
    weights = _load(out / "rank-0.weights.pt")
    assert not (out / "rank-1.weights.pt").exists()
    assert not any(torch.equal(weights[k], v) for k, v in _initial(config).items())


def test_in_process_resume_matches_a_straight_run(tmp_path: Path) -> None:
    # 96 samples / 16 = 6 steps per epoch: the resume at 5 crosses into the second epoch.
    for steps in (2, 5, 8):
        train(_config(steps=steps, task_options={"samples": 96}), tmp_path / "resumed")
    train(_config(steps=8, task_options={"samples": 96}), tmp_path / "straight")
    resumed, straight = _checkpoint(tmp_path / "resumed"), _checkpoint(tmp_path / "straight")
    assert resumed["step"] == straight["step"] == 8
    assert _equal(resumed["model"], straight["model"])  # type: ignore[arg-type]


def test_finished_run_is_a_no_op(tmp_path: Path) -> None:
    config = _config(steps=2)
    train(config, tmp_path)
    before = (tmp_path / "checkpoint.pt").stat().st_mtime_ns
    train(config, tmp_path)
    assert (tmp_path / "checkpoint.pt").stat().st_mtime_ns == before


def test_resume_refuses_a_different_config(tmp_path: Path) -> None:
    train(_config(steps=2), tmp_path)
    with pytest.raises(ValueError, match="lr"):
        train(_config(steps=4, lr=0.5), tmp_path)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"steps": 0}, "steps"),
        ({"batch_size": 2.5}, "batch_size"),
        ({"lr": float("nan")}, "lr"),
        ({"task": "nope"}, "task"),
        ({"optimizer": "lbfgs"}, "optimizer"),
        ({"task_options": {"hidden": [1]}}, "task_options.hidden"),
        ({"stpes": 3}, "unknown config keys"),
    ],
)
def test_config_validates_itself(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _config(**overrides)


def test_config_is_frozen_and_round_trips() -> None:
    config = _config(task_options={"hidden": 8})
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.steps = 1  # type: ignore[misc]
    with pytest.raises(TypeError):
        config.task_options["hidden"] = 9  # type: ignore[index]
    assert TrainConfig.from_json(json.loads(json.dumps(config.to_json()))) == config


def test_bad_task_options_and_oversized_batch_fail_early(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown task_options"):
        make_task(_config(task_options={"hiden": 8}))
    with pytest.raises(ValueError, match="exceeds"):
        train(_config(batch_size=64, task_options={"samples": 32}), tmp_path)
