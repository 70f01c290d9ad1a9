"""`navloc map ...`: road map tools for an admin (issue 18).

`navloc map score` checks a map against a truth graph (OSM, a survey, the benchmark's ground
truth) with the GEO / TOPO scores of ml.roadmap.score.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

map_app = typer.Typer(help="Road maps: score a map against a truth graph.")
console = Console()


def _truth_paths(paths: list[Path]) -> list[Path]:
    """One mapconstruction vertices file stands for the pair: its edges file is beside it."""
    if len(paths) == 1 and "vertices" in paths[0].name and paths[0].suffix != ".geojson":
        edges = paths[0].with_name(paths[0].name.replace("vertices", "edges"))
        if edges.is_file():
            return [paths[0], edges]
    return paths


@map_app.command("score")
def score(
    truth: Annotated[
        list[Path],
        typer.Option(
            exists=True,
            dir_okay=False,
            help="Truth graph: a GeoJSON of LineStrings, or mapconstruction CSV given as "
            "--truth VERTICES --truth EDGES (or only VERTICES when EDGES is beside it, named "
            "with 'edges' for 'vertices').",
        ),
    ],
    map_path: Annotated[
        Path,
        typer.Option(
            "--map",
            exists=True,
            dir_okay=False,
            help="The map: its GeoJSON export, or the map version's map.json.",
        ),
    ],
    crs: Annotated[
        str | None,
        typer.Option(
            help="Projected CRS (metres) to score in, e.g. EPSG:32616; needed with CSV truth "
            "or x y t traces, whose metres name no CRS. Default: a local frame around the map."
        ),
    ] = None,
    traces: Annotated[
        Path | None,
        typer.Option(
            exists=True,
            help="Cut the truth to the roads these traces drive: a folder (or file) of GPS "
            "files, or of mapconstruction 'x y t' .txt trips in --crs.",
        ),
    ] = None,
    plot: Annotated[
        Path | None, typer.Option(help="Write a PNG of truth, map and unmatched samples here.")
    ] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Write every figure as JSON here.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the TOPO start points.")] = 0,
) -> None:
    """Score a map against a truth graph: GEO and TOPO precision / recall / F1."""
    from ml.roadmap.score import ScoreConfig, ScoreInputError, score_map
    from ml.roadmap.score_io import MetricFrame, read_graph_file, read_traces
    from ml.roadmap.score_plot import plot_score

    config = ScoreConfig(seed=seed)
    try:
        truth_file = read_graph_file(_truth_paths(truth), "truth")
        map_file = read_graph_file([map_path], "map")
        frame = MetricFrame(crs, [truth_file, map_file])
        trace_xy = read_traces(traces, frame) if traces is not None else None
        result = score_map(
            frame.graph(truth_file, config.snap_m),
            frame.graph(map_file, config.snap_m),
            config,
            trace_xy,
        )
    except ScoreInputError as exc:
        option = {"truth": "--truth", "map": "--map", "crs": "--crs", "traces": "--traces"}
        raise typer.BadParameter(
            f"{exc.problem}. {exc.fix}", param_hint=option.get(exc.field, exc.field)
        ) from None
    s = result.score
    g, t = s.geo, s.topo.pooled
    console.print(f"scored in {frame.describe()}")
    console.print(f"truth {s.truth_km:.3f} km, map {s.map_km:.3f} km")
    console.print(f"GEO  precision {g.precision:.3f}  recall {g.recall:.3f}  F1 {g.f1:.3f}")
    console.print(f"TOPO precision {t.precision:.3f}  recall {t.recall:.3f}  F1 {t.f1:.3f}")
    if json_out is not None:
        json_out.write_text(json.dumps(s.to_dict(), indent=1) + "\n")
    if plot is not None:
        plot_score(result, plot, trace_xy or (), title=map_path.name)
        console.print(f"plot: {plot}")
