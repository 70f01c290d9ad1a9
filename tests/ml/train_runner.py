"""`python -m ml.train` as a subprocess, or under torchrun with `nproc` processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from ml.train import TrainConfig

REPO = Path(__file__).resolve().parents[2]


def run_train(
    config: TrainConfig, out: Path, nproc: int | None, timeout_s: float
) -> subprocess.CompletedProcess[str]:
    """Train `config` into `out` (each rank's weights dumped), asserting it succeeded; one
    torch thread per process (two OpenMP threads per rank spin against each other on 2
    shared cores). `timeout_s` guards against a hung rendezvous; it is not a timing check."""
    config_path = out.parent / f"{out.name}.config.json"
    config_path.write_text(json.dumps(config.to_json()))
    launcher = [sys.executable, "-m", "ml.train"]
    if nproc is not None:
        launcher = [
            *(sys.executable, "-m", "torch.distributed.run", "--standalone"),
            *(f"--nproc_per_node={nproc}", "-m", "ml.train"),
        ]
    cmd = [*launcher, "--config", str(config_path), "--out", str(out), "--dump-rank-weights"]
    proc = subprocess.run(
        cmd,
        cwd=REPO,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return proc
