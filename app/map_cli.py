"""`navloc map ...`: road map tools for an admin (issue 18).

`navloc map build` builds an area map from a folder of GPS files (the product's build,
ml.roadmap.build.build_area_map, through ml.roadmap.trace_folder), with or without the
intersections; `navloc map score` checks a map against a truth graph (OSM, a survey, the
benchmark's ground truth) with the GEO / TOPO scores of ml.roadmap.score.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

map_app = typer.Typer(help="Road maps: build one from GPS files, score one against a truth graph.")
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


def _holds_other_files(folder: Path | None) -> bool:
    """A non-empty folder that is not an earlier build (those hold result.json)."""
    if folder is None or not folder.is_dir() or not any(folder.iterdir()):
        return False
    return not (folder / "result.json").is_file()


@map_app.command("build")
def build(
    traces: Annotated[
        Path,
        typer.Option(
            exists=True,
            help="Folder of GPS files (subfolders too), one trip each: GPX, NMEA, GPSLogger "
            "CSV, CSV, GeoJSON, geotagged JPEG or GoPro MP4; or x y t files with --format xyt.",
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            dir_okay=False,
            help="The map's GeoJSON: one LineString per road (a two-way road once, its "
            "directed segments named in the feature's 'roads').",
        ),
    ],
    nodes_path: Annotated[
        Path | None,
        typer.Option(
            "--nodes",
            exists=True,
            dir_okay=False,
            help="Intersections to build between: GeoJSON Points (WGS84) with an optional "
            "radius_m (default 25) and node_id. Without it the build proposes them.",
        ),
    ] = None,
    fmt: Annotated[
        str,
        typer.Option(
            "--format",
            help="Format of every file: auto (sniffed from content, MP4 by name), one of the "
            "upload formats, or xyt (mapconstruction 'x y t' trips; needs --crs).",
        ),
    ] = "auto",
    crs: Annotated[
        str | None,
        typer.Option(help="Projected CRS (metres) of x y t files, e.g. EPSG:32616."),
    ] = None,
    keep: Annotated[
        Path | None,
        typer.Option(
            file_okay=False,
            help="Keep the whole build here (map.json for the nets, map.png, result.json).",
        ),
    ] = None,
    skip_unreadable: Annotated[
        bool, typer.Option(help="Warn about files that are not GPS and build without them.")
    ] = False,
) -> None:
    """Build an area map from a folder of GPS files, with no intersection list needed."""
    from ml.roadmap.build import MAP_GEOJSON, AreaMapError, AreaMapResult
    from ml.roadmap.trace_folder import (
        TraceFolderError,
        area_for_tracks,
        build_folder_map,
        read_nodes_file,
        read_trace_folder,
    )

    option = {"traces": "--traces", "format": "--format", "crs": "--crs", "nodes": "--nodes"}
    # The build replaces its folder: never one that holds something other than a build.
    if _holds_other_files(keep):
        raise typer.BadParameter(
            f"{keep} holds files that are not a map build; the build would replace them. "
            "Pass a new or empty folder (or an earlier build's).",
            param_hint="--keep",
        )
    columns = (TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=False) as bar:
        reading = bar.add_task("reading traces", total=None)

        def on_file(done: int, total: int, name: str, problem: str | None) -> None:
            bar.update(reading, completed=done, total=total, description=f"reading {name}")
            if problem is not None:
                console.print(f"[yellow]skipped {name}: {problem}[/yellow]")

        try:
            files = read_trace_folder(traces, fmt, crs, skip_unreadable, on_file)
            area = area_for_tracks([f.track for f in files])
            given = read_nodes_file(nodes_path, area.frame) if nodes_path is not None else None
        except TraceFolderError as exc:
            raise typer.BadParameter(
                f"{exc.problem}. {exc.fix}", param_hint=option.get(exc.field, exc.field)
            ) from None
        bar.update(reading, description=f"read {len(files)} traces")
        building = bar.add_task("building", total=1.0)

        def on_progress(fraction: float, message: str) -> None:
            bar.update(building, completed=fraction, description=message)

        work = keep or Path(tempfile.mkdtemp(prefix="navloc_map_"))
        try:
            out_dir = build_folder_map(files, area, given, work, progress=on_progress)
        except AreaMapError as exc:
            console.print(f"[red]no map: {exc}[/red]")
            raise typer.Exit(1) from None
    result = AreaMapResult.load(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(out_dir / MAP_GEOJSON, out)
    if keep is None:
        shutil.rmtree(work, ignore_errors=True)
    st = result.stats
    source = "given" if result.node_source == "accepted" else "proposed"
    console.print(
        f"{len(files)} traces, {st['track_km']} km -> {st['nodes']} nodes ({source}), "
        f"{st['roads']} directed roads ({st['road_km']} km), {st['turns']} turns"
    )
    console.print(f"map: {out}" + (f"; build kept in {keep}" if keep is not None else ""))
