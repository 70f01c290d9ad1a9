"""kill -9 and resume: a `python -m ml.train` localizer run killed with SIGKILL after its first
checkpoint, then rerun, ends with the same weights as an uninterrupted run (issue 15).

Ours1, so the saliency pre-training and the per-example occlusion are on the path too: both
must come out the same in the resumed process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from ml.train import TrainConfig
from tests.ml.nets.localizer_setup import TINY_SIZES

REPO = Path(__file__).resolve().parents[3]
STEPS = 40
# Guards against a hung process, not timing assertions.
RUN_TIMEOUT_S = 300
POLL_S = 0.02


def _config(manifest: Path) -> TrainConfig:
    return TrainConfig(
        task="localizer",
        task_options={
            "method": "ours1",
            "manifest": str(manifest),
            **TINY_SIZES,
            "saliency_steps": 3,
            "saliency_images": 8,
        },
        steps=STEPS,
        batch_size=8,
        checkpoint_every=2,
        log_every=0,
        device="cpu",
    )


def _command(config: TrainConfig, out: Path) -> list[str]:
    path = out.parent / f"{out.name}.config.json"
    path.write_text(json.dumps(config.to_json()))
    return [sys.executable, "-m", "ml.train", "--config", str(path), "--out", str(out)]


def _env() -> dict[str, str]:
    # One thread: deterministic and, on a shared 2-core machine, not slowed by contention.
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _run(config: TrainConfig, out: Path) -> None:
    proc = subprocess.run(
        _command(config, out),
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _kill_after_first_checkpoint(config: TrainConfig, out: Path) -> int:
    """Start a run, SIGKILL it once checkpoint.pt exists; -> the step it had saved."""
    proc = subprocess.Popen(
        _command(config, out),
        cwd=REPO,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + RUN_TIMEOUT_S
    try:
        while not (out / "checkpoint.pt").exists():
            assert proc.poll() is None, "the run ended before its first checkpoint"
            assert time.monotonic() < deadline, "no checkpoint in time"
            time.sleep(POLL_S)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=RUN_TIMEOUT_S)
    assert proc.returncode == -signal.SIGKILL
    step: int = torch.load(out / "checkpoint.pt", weights_only=True)["step"]
    return step


def test_kill_9_and_resume_equals_an_uninterrupted_run(tiny_world: Path, tmp_path: Path) -> None:
    config = _config(tiny_world / "manifest.json")
    killed = tmp_path / "killed"
    saved = _kill_after_first_checkpoint(config, killed)
    assert 0 < saved < STEPS  # otherwise nothing was interrupted
    _run(config, killed)
    whole = tmp_path / "whole"
    _run(config, whole)
    a = torch.load(killed / "checkpoint.pt", weights_only=True)
    b = torch.load(whole / "checkpoint.pt", weights_only=True)
    assert a["step"] == b["step"] == STEPS
    assert a["model"].keys() == b["model"].keys()
    different = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
    assert not different
