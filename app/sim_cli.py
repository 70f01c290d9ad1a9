"""`navloc simulate`: write simulated phone drives (and their ground truth) to a directory.

Wire into the main CLI with `app.command("simulate")(simulate)` or `app.add_typer(sim_app)`.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from ml.sim.world import BENCHMARK, WorldConfig, simulate_world

sim_app = typer.Typer(help="Simulated drives on a real road network (issue 3).")
console = Console()


@sim_app.command("simulate")
def simulate(
    drives: Annotated[int, typer.Option(min=1, help="Number of drives.")] = 12,
    minutes: Annotated[float, typer.Option(min=0.05, help="Minutes of video per drive.")] = 10.0,
    seed: Annotated[int, typer.Option(help="Same seed, same drives (byte for byte).")] = 0,
    out: Annotated[Path, typer.Option(help="Output directory.")] = Path("var/sim"),
    benchmark: Annotated[
        bool,
        typer.Option(
            help="Fixed benchmark preset (20 x 10 min, seed 2026, 16/4 split); overrides the above."
        ),
    ] = False,
    width: Annotated[int, typer.Option(help="Frame width in pixels (even).")] = 320,
    height: Annotated[int, typer.Option(help="Frame height in pixels (even).")] = 180,
    town: Annotated[
        str,
        typer.Option(
            help="helsinki (5 km, real OSM), helsinki_large (20 km) or grid (procedural)."
        ),
    ] = "helsinki",
) -> None:
    """Simulate DRIVES phone drives of MINUTES each into OUT (uploads/ and truth/ apart)."""
    config = (
        replace(BENCHMARK, width_px=width, height_px=height)
        if benchmark
        else WorldConfig(
            drives=drives, minutes=minutes, seed=seed, width_px=width, height_px=height, town=town
        )
    )
    started = time.perf_counter()
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console) as progress:
        overall = progress.add_task("drives", total=config.drives)
        current = progress.add_task("frames", total=None)
        state = {"drive": -1}

        def on_progress(drive: int, done: int, total: int) -> None:
            if drive != state["drive"]:
                if state["drive"] >= 0:
                    progress.advance(overall)
                state["drive"] = drive
                progress.reset(current, total=total, description=f"drive_{drive:03d} frames")
            progress.update(current, completed=done)

        results = simulate_world(config, out, on_progress=on_progress)
        progress.update(overall, completed=config.drives)
    frames = sum(r.frame_count for r in results)
    wall_s = time.perf_counter() - started
    console.print(
        f"{len(results)} drives, {frames} frames in {wall_s:.1f} s "
        f"({frames / max(wall_s, 1e-9):.0f} frames/s) -> [bold]{out}[/] "
        "(uploads/, truth/, split.json)"
    )
