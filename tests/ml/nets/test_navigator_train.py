"""The navigator on a tiny prepared world: a short training beats "constant speed, straight
ahead" on the held-out drive, and kill -9 + resume gives the same weights as one run.

One torch thread, here and in the trainer subprocesses: on 2 shared cores two OpenMP threads
spin against each other (bench/localize.py measured a step ten times slower).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from ml.evaluate.navigate_run import evaluate_constant_velocity, evaluate_navigator
from ml.tasks.navigator import load_navigator
from ml.train import CHECKPOINT, TrainConfig, train

REPO = Path(__file__).resolve().parents[3]
pytestmark = pytest.mark.slow  # the tiny world is simulated and prepared first (minutes)


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _config(
    manifest: Path, steps: int, method: str = "ours", checkpoint_every: int = 0, stride: int = 1
) -> TrainConfig:
    return TrainConfig(
        task="navigator",
        task_options={"method": method, "manifest": str(manifest), "frame_stride": stride},
        steps=steps,
        batch_size=16,
        lr=1e-3,
        seed=3,
        checkpoint_every=checkpoint_every,
        log_every=0,
        device="cpu",
    )


def test_short_training_beats_constant_velocity(tiny_world: Path, tmp_path: Path) -> None:
    manifest = tiny_world / "manifest.json"
    run = tmp_path / "ours"
    train(_config(manifest, 150), run)
    ours = evaluate_navigator(run, None, tmp_path / "eval")
    cv = evaluate_constant_velocity(manifest, tmp_path / "cv")
    # The same held-out examples for both, and the drive has frames at intersections.
    assert ours["all"]["n"] == cv["all"]["n"] > 100
    assert ours["intersection"]["n"] > 0
    assert ours["all"]["ade_m"] < cv["all"]["ade_m"]
    assert ours["all"]["fde_m"] < cv["all"]["fde_m"]
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text()) == ours
    loaded = load_navigator(run)
    assert loaded.step == 150 and loaded.task.method == "ours"


def _run_train(config_path: Path, out: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "ml.train", "--config", str(config_path), "--out", str(out)],
        cwd=REPO,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


@pytest.mark.parametrize("method", ["ours_multimodal"])
def test_kill_9_and_resume_gives_the_same_weights(
    tiny_world: Path, tmp_path: Path, method: str
) -> None:
    steps = 8
    config = _config(tiny_world / "manifest.json", steps, method, checkpoint_every=2, stride=5)
    config_path = tmp_path / "config.json"
    config_path.write_text(json.dumps(config.to_json()))
    straight = tmp_path / "straight"
    train(config, straight)

    killed = tmp_path / "killed"
    proc = _run_train(config_path, killed)
    deadline = time.monotonic() + 300.0
    while not (killed / CHECKPOINT).exists():
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        assert time.monotonic() < deadline, "no first checkpoint within 300 s"
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    at_kill = torch.load(killed / CHECKPOINT, weights_only=True)["step"]
    assert 0 < at_kill < steps  # killed mid-run, else the resume below proves nothing

    resumed = _run_train(config_path, killed)
    _, err = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, err.decode()
    a = torch.load(straight / CHECKPOINT, weights_only=True)
    b = torch.load(killed / CHECKPOINT, weights_only=True)
    assert a["step"] == b["step"] == steps
    assert a["model"].keys() == b["model"].keys()
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
