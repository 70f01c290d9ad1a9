"""Make a simulated world ready for the nets' benches (ml/sim/prepared.py).

    .venv/bin/navloc simulate --benchmark --out var/benchmark        # the drive world
    .venv/bin/python bench/prepare_world.py --world var/benchmark    # -> var/benchmark/prepared

With --follow it annotates each drive as soon as the simulator has finished it, so the two
overlap, and prepares the whole world once the simulator has written split.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ml.sim.prepared import PrepareConfig, annotate_world_drives, prepare_world


def _say(message: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} {message}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", type=Path, default=Path("var/benchmark"))
    parser.add_argument("--out", type=Path, default=None, help="default: WORLD/prepared")
    parser.add_argument("--follow", action="store_true", help="annotate while it simulates")
    args = parser.parse_args()
    out = args.out or args.world / "prepared"
    config = PrepareConfig()
    started = time.monotonic()
    while args.follow and not (args.world / "split.json").is_file():
        annotate_world_drives(args.world, out, config, _say)
        time.sleep(20)
    manifest = prepare_world(args.world, out, config, _say)
    _say(f"prepared {manifest} in {time.monotonic() - started:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
