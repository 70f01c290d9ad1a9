"""`navloc simulate` as the operator runs it (the sub-app; app/cli.py wires it in)."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from app.sim_cli import sim_app


def test_simulate_command_writes_a_world(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    args = ["--drives", "1", "--minutes", "0.1", "--seed", "3", "--out", str(out)]
    result = CliRunner().invoke(sim_app, [*args, "--width", "160", "--height", "90"])
    assert result.exit_code == 0, result.output
    assert "1 drives, 180 frames" in result.output
    assert (out / "uploads" / "drive_000" / "video.mp4").stat().st_size > 10_000
    world = json.loads((out / "world.json").read_text())
    assert world["config"]["seed"] == 3
    assert json.loads((out / "split.json").read_text())["train"] == ["drive_000"]
