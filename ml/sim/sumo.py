"""Locate and run Eclipse SUMO (the `eclipse-sumo` wheel ships netconvert and sumo)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path


class SumoUnavailableError(RuntimeError):
    """SUMO binaries are not installed; `pip install eclipse-sumo`."""


def sumo_home() -> Path | None:
    env = os.environ.get("SUMO_HOME")
    if env and (Path(env) / "bin").is_dir():
        return Path(env)
    try:
        import sumo
    except ImportError:
        return None
    return Path(sumo.__file__).parent


def sumo_binary(name: str) -> str:
    """Full path of a SUMO tool; the wheel's bin dir first, then the venv's scripts, then PATH."""
    home = sumo_home()
    candidates = []
    if home is not None:
        candidates.append(home / "bin" / name)
    candidates.append(Path(sys.executable).parent / name)
    for path in candidates:
        if path.is_file() and os.access(path, os.X_OK):
            return str(path)
    found = shutil.which(name)
    if found is None:
        raise SumoUnavailableError(f"SUMO tool {name!r} not found; pip install eclipse-sumo")
    return found


def run_sumo_tool(name: str, args: list[str], cwd: Path | None = None) -> None:
    """Run a SUMO tool and raise with its stderr tail when it fails."""
    env = dict(os.environ)
    home = sumo_home()
    if home is not None:
        env.setdefault("SUMO_HOME", str(home))
    proj_data = _proj_data_dir()
    if proj_data:
        # SUMO's bundled PROJ looks for proj.db; pyproj ships one.
        env.setdefault("PROJ_DATA", proj_data)
    proc = subprocess.run(
        [sumo_binary(name), *args], cwd=cwd, env=env, capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{name} failed ({proc.returncode}): {proc.stderr[-2000:]}")


def _proj_data_dir() -> str | None:
    try:
        import pyproj
    except ImportError:
        return None
    return str(pyproj.datadir.get_data_dir())
