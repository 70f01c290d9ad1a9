"""Maps from GPS on every data set (issue 18 item 4 and "Show"): data sets x builders.

    .venv/bin/python bench/map_real.py            # the full table (see below for its time)
    .venv/bin/python bench/map_real.py --quick    # fewer trips, Chicago's first 150 trips
    make bench-map-real

Data sets (each with truth and traces; nothing here is fitted on any truth):

- ``helsinki_1hz`` / ``helsinki_0.2hz``: the drive world's default town (ml.sim.town, the real
  Helsinki crop the builder was developed on), truth its centrelines; trips between random
  places on them (ml.sim.graph_traces), with the drive world's phone GPS error model;
- ``grid_1hz`` / ``grid_0.2hz``: a procedural town (ml.sim.procedural, seed 11, 6 x 5 blocks)
  whose streets the builder never saw, simulated the same way;
- ``berlin_1hz`` / ``berlin_0.1hz``: the mapconstruction Berlin OSM truth (no traces ship with
  it) cut to a 2 km square at its centre, trips simulated on its graph, fixes 1 s / 10 s apart;
- ``chicago``: the mapconstruction Chicago shuttle trips (real GPS, ~3 s) and OSM truth.

Builders: ``navloc_proposed`` (the product's build_area_map with no nodes: it proposes them),
``navloc_given`` (the truth's junctions, degree >= 3 of the driven truth, as 25 m discs: the
admin's list; for Chicago as bench/map_chicago.py gives them) and ``skeleton`` (the density
skeleton floor, ml.roadmap.skeleton). Every map is scored with ml.roadmap.score (the
benchmark's GEO / TOPO, in agreement with ../shared/tools/mapeval) against the truth cut to the
roads the traces drive, in the data set's metric frame. Build time is the builder's call alone
(reading files and scoring are not counted), on whatever else the machine runs.

Writes bench/results/map_real.json (per data set and builder: geo_f1, topo_f1, their P and R,
build_s) and bench/results/map_real.md. Simulated traces are cached under var/map_real/.
Time: 12-27 min wall on the 2 shared cores under the other sessions' load (about 15 min at
11:11 UTC on 2026-12-22), of which the builds took 261 CPU s (Chicago's two navloc builds 192
of them); --quick is a few minutes. ``--source events`` measures the branch-and-merge
proposer instead of the default skeleton one.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import platform
import shutil
import subprocess
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pyproj import Transformer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from ml.roadmap.build import AreaMapConfig
from ml.roadmap.chicago import CHICAGO_CRS, read_trips
from ml.roadmap.graph import Intersection
from ml.roadmap.proposals import PROPOSAL_SOURCES, ProposalConfig
from ml.roadmap.score import RoadGraph, ScoreConfig, driven_truth, score_map
from ml.roadmap.score_io import read_mapconstruction
from ml.roadmap.skeleton import skeleton_lines_m
from ml.roadmap.trace_folder import (
    DEFAULT_NODE_RADIUS_M,
    TraceFile,
    area_for_tracks,
    build_folder_map,
)
from ml.sim import graph_traces
from ml.sim.graph_traces import TraceSimConfig, driven_edges, simulate_graph_traces
from ml.sim.procedural import GridConfig, procedural_town
from ml.sim.town import Town, centreline_roads, load_town
from ml.track import Track

FloatArray = npt.NDArray[np.float64]
ToXY = Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]  # lon, lat -> metres

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "mapconstruction"
CACHE = ROOT / "var" / "map_real"
RESULTS = ROOT / "bench" / "results"
BERLIN_CRS = "EPSG:32633"
BERLIN_BOX_M = 2000.0  # side of the square of Berlin's truth the trips drive
GRID = GridConfig(blocks_x=6, blocks_y=5, seed=11)
SEED = 2026
BUILDERS = ("navloc_proposed", "navloc_given", "skeleton")

# ../shared/tools/mapeval/README.md, "Peer figures on Chicago" (that scorer, default flags).
CHICAGO_PEERS: dict[str, dict[str, float | None]] = {
    "kharita_offline": dict(
        geo_p=0.786, geo_r=0.808, geo_f1=0.797, topo_p=0.700, topo_r=0.658, topo_f1=0.678,
        build_s=31.0,
    ),
    "biagioni_eriksson_kde": dict(
        geo_p=0.947, geo_r=0.464, geo_f1=0.622, topo_p=0.923, topo_r=0.526, topo_f1=0.670,
        build_s=None,
    ),
    "density_skeleton_mapeval": dict(
        geo_p=0.903, geo_r=0.480, geo_f1=0.627, topo_p=0.865, topo_r=0.545, topo_f1=0.669,
        build_s=2.0,
    ),
    "kharita_online": dict(
        geo_p=0.349, geo_r=0.943, geo_f1=0.509, topo_p=0.232, topo_r=0.887, topo_f1=0.367,
        build_s=188.0,
    ),
}  # fmt: skip


@dataclass
class DataSet:
    """One benchmark: truth and traces in one metric frame, and the traces as uploads."""

    name: str
    truth: RoadGraph  # metric frame, cut to the driven roads
    tracks: list[Track]  # what the builders read (WGS84)
    traces_xy_m: list[FloatArray]  # the same fixes in the metric frame
    to_xy: ToXY  # lon, lat -> metric frame
    to_lonlat: ToXY  # metric frame -> lon, lat
    about: dict[str, Any]


# --------------------------------------------------------------------------- data sets


def _cached(name: str, key: Any, make: Callable[[], Any]) -> Any:
    """make() pickled under var/map_real/, reused while key (its inputs) is the same."""
    digest = hashlib.sha256(repr(key).encode()).hexdigest()[:12]
    path = CACHE / "traces" / f"{name}-{digest}.pkl"
    if path.is_file():
        return pickle.loads(path.read_bytes())
    value = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".part")
    tmp.write_bytes(pickle.dumps(value))
    tmp.replace(path)
    return value


def simulated(
    name: str, truth: RoadGraph, to_lonlat: ToXY, to_xy: ToXY, config: TraceSimConfig
) -> DataSet:
    # The simulator's source is part of the key: a change to it simulates afresh.
    source = Path(graph_traces.__file__).read_bytes()
    key = (truth.xy_m.tobytes(), truth.edges.tobytes(), asdict(config), source)
    traces = _cached(name, key, lambda: _simulate(truth, config))
    tracks = [t.track(to_lonlat) for t in traces]
    fixes = sum(len(t.t_s) for t in traces)
    about = {
        "traces": "simulated (ml.sim.graph_traces, phone GPS error model)",
        "trips": len(traces),
        "fixes": fixes,
        "rate_hz": config.rate_hz,
        "driven_km": round(sum(t.route_m for t in traces) / 1000, 1),
    }
    driven = driven_edges(truth, traces)
    about["truth_km"] = round(driven.length_m / 1000, 2)
    about["truth_cut"] = "the edges the simulated routes ran along"
    return DataSet(name, driven, tracks, [t.xy_m for t in traces], to_xy, to_lonlat, about)


def _simulate(truth: RoadGraph, config: TraceSimConfig) -> list[Any]:
    return simulate_graph_traces(truth, config)


def town_truth(town: Town) -> RoadGraph:
    return RoadGraph.from_lines(centreline_roads(town), ScoreConfig().snap_m)


def berlin_truth() -> RoadGraph:
    """Berlin's OSM truth, the BERLIN_BOX_M square around its vertices' median, largest part."""
    out = CACHE / "berlin"
    out.mkdir(parents=True, exist_ok=True)
    names = ("berlin_large_vertices_osm.txt", "berlin_large_edges_osm.txt")
    with zipfile.ZipFile(DATA / "maps_berlin.zip") as zf:
        for n in names:
            (out / n).write_bytes(zf.read(f"maps_berlin/{n}"))
    g = read_mapconstruction(out / names[0], out / names[1], "truth")
    assert g.vertices is not None and g.edges is not None
    full = RoadGraph.from_edges(g.vertices, g.edges, ScoreConfig().snap_m)
    centre = np.median(full.xy_m, axis=0)
    inside = np.all(np.abs(full.xy_m - centre) <= BERLIN_BOX_M / 2, axis=1)
    return full.subgraph(inside[full.edges].all(axis=1))


def _utm(crs: str) -> tuple[ToXY, ToXY]:
    fwd = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    inv = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)

    def to_xy(lon: FloatArray, lat: FloatArray) -> tuple[FloatArray, FloatArray]:
        x, y = fwd.transform(lon, lat)
        return np.asarray(x), np.asarray(y)

    def to_lonlat(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        lon, lat = inv.transform(x, y)
        return np.asarray(lon), np.asarray(lat)

    return to_xy, to_lonlat


def chicago(quick: bool) -> DataSet:
    trips = [t for _, t in read_trips(DATA / "tracks_chicago.zip")]
    trips = trips[:150] if quick else trips
    to_xy, to_lonlat = _utm(CHICAGO_CRS)
    xy = [np.stack(to_xy(t.lon_deg, t.lat_deg), axis=1) for t in trips]
    with zipfile.ZipFile(DATA / "maps_chicago.zip") as zf:
        out = CACHE / "chicago"
        out.mkdir(parents=True, exist_ok=True)
        for n in ("chicago_vertices_osm.txt", "chicago_edges_osm.txt"):
            (out / n).write_bytes(zf.read(n))
    g = read_mapconstruction(
        out / "chicago_vertices_osm.txt", out / "chicago_edges_osm.txt", "truth"
    )
    assert g.vertices is not None and g.edges is not None
    full = RoadGraph.from_edges(g.vertices, g.edges, ScoreConfig().snap_m)
    # The benchmark's cut (mapeval --traces): the OSM roads the trips drive, map-matched.
    truth = driven_truth(full, xy, ScoreConfig())
    about = {
        "traces": "real: UIC campus shuttles (mapconstruction.org)",
        "trips": len(trips),
        "fixes": sum(len(t) for t in trips),
        "rate_hz": round(1 / float(np.median(np.concatenate([np.diff(t.t_s) for t in trips]))), 3),
        "truth_km": round(truth.length_m / 1000, 2),
        "truth_cut": "OSM edges the trips drive (the benchmark's map-matched cut)",
    }
    return DataSet("chicago", truth, trips, xy, to_xy, to_lonlat, about)


def data_sets(quick: bool, only: set[str] | None) -> list[Callable[[], DataSet]]:
    """Makers, so that a data set is only loaded when it is run."""
    trips = 20 if quick else 80
    berlin_trips = 30 if quick else 100

    def helsinki(rate_hz: float) -> DataSet:
        town = load_town()
        cfg = TraceSimConfig(trips=trips, rate_hz=rate_hz, seed=SEED)
        ds = simulated(f"helsinki_{rate_hz:g}hz", town_truth(town), town.to_lonlat, town.to_xy, cfg)
        return ds

    def grid(rate_hz: float) -> DataSet:
        town = procedural_town(GRID, CACHE / "grid_town")
        cfg = TraceSimConfig(trips=trips, rate_hz=rate_hz, seed=SEED)
        return simulated(f"grid_{rate_hz:g}hz", town_truth(town), town.to_lonlat, town.to_xy, cfg)

    def berlin(rate_hz: float) -> DataSet:
        to_xy, to_lonlat = _utm(BERLIN_CRS)
        cfg = TraceSimConfig(trips=berlin_trips, rate_hz=rate_hz, seed=SEED, min_trip_m=500.0)
        return simulated(f"berlin_{rate_hz:g}hz", berlin_truth(), to_lonlat, to_xy, cfg)

    # Chicago first: the headline, and the longest build; a run cut short still has it.
    makers: dict[str, Callable[[], DataSet]] = {
        "chicago": lambda: chicago(quick),
        "helsinki_1hz": lambda: helsinki(1.0),
        "helsinki_0.2hz": lambda: helsinki(0.2),
        "grid_1hz": lambda: grid(1.0),
        "grid_0.2hz": lambda: grid(0.2),
        "berlin_1hz": lambda: berlin(1.0),
        "berlin_0.1hz": lambda: berlin(0.1),
    }
    return [m for n, m in makers.items() if only is None or n in only]


# --------------------------------------------------------------------------- builders


def truth_junctions(ds: DataSet, config: ScoreConfig) -> list[Intersection]:
    """The admin's list: degree >= 3 vertices of the truth the traces drive, as
    DEFAULT_NODE_RADIUS_M discs in the build's area frame (one rule on every data set)."""
    cut = ds.truth
    degree = np.bincount(cut.edges.ravel(), minlength=len(cut.xy_m))
    xy = cut.xy_m[degree >= 3]
    lon, lat = ds.to_lonlat(xy[:, 0], xy[:, 1])
    x, y = area_for_tracks(ds.tracks).frame.to_local(lat, lon)
    return [
        Intersection(f"t{i}", float(a), float(b), DEFAULT_NODE_RADIUS_M)
        for i, (a, b) in enumerate(zip(x, y, strict=True))
    ]


def navloc(
    ds: DataSet, given: list[Intersection] | None, work: Path, conf: AreaMapConfig
) -> list[FloatArray]:
    """The product's build on the data set's tracks; its map.geojson lines in the metric frame."""
    files = [TraceFile(f"trip{i:05d}", t) for i, t in enumerate(ds.tracks)]
    area = area_for_tracks(ds.tracks)
    if work.exists():
        shutil.rmtree(work)  # build_area_map reuses a finished build: time a fresh one
    out = build_folder_map(files, area, given, work, conf)
    doc = json.loads((out / "map.geojson").read_text())
    lines = []
    for f in doc["features"]:
        c = np.asarray(f["geometry"]["coordinates"], dtype=np.float64)
        lines.append(np.stack(ds.to_xy(c[:, 0], c[:, 1]), axis=1))
    return lines


def skeleton(ds: DataSet) -> list[FloatArray]:
    return skeleton_lines_m(ds.traces_xy_m)


# --------------------------------------------------------------------------- scoring


def scored(ds: DataSet, lines: list[FloatArray], config: ScoreConfig) -> dict[str, float]:
    cand = RoadGraph.from_lines(lines, config.snap_m)
    s = score_map(ds.truth, cand, config).score  # ds.truth is already cut to the driven roads
    g, t = s.geo, s.topo.pooled
    return {
        "geo_p": round(g.precision, 4),
        "geo_r": round(g.recall, 4),
        "geo_f1": round(g.f1, 4),
        "topo_p": round(t.precision, 4),
        "topo_r": round(t.recall, 4),
        "topo_f1": round(t.f1, 4),
        "map_km": round(s.map_km, 3),
        "truth_km": round(s.truth_km, 3),
    }


def run_builder(
    ds: DataSet, builder: str, config: ScoreConfig, conf: AreaMapConfig, console: Console
) -> dict[str, Any]:
    work = CACHE / "builds" / f"{ds.name}_{builder}"
    given = truth_junctions(ds, config) if builder == "navloc_given" else None
    # Wall time on a shared machine counts the neighbours' load; the process's CPU time beside
    # it is what the build itself spent (all its threads).
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
        lines = skeleton(ds) if builder == "skeleton" else navloc(ds, given, work, conf)
    except ValueError as exc:  # a build that fails is a row of the table, not a crash
        console.print(f"[red]{ds.name} / {builder}: FAILED: {exc}[/red]")
        # No map scores as an empty one: nothing drawn, nothing found.
        zero = dict.fromkeys(("geo_p", "geo_r", "geo_f1", "topo_p", "topo_r", "topo_f1"), 0.0)
        return {**zero, "build_s": None, "build_cpu_s": None, "failed": str(exc)}
    build_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
    return {
        **scored(ds, lines, config),
        "build_s": round(build_s, 2),
        "build_cpu_s": round(cpu_s, 2),
        "lines": len(lines),
    }


# --------------------------------------------------------------------------- report

# Issue 18's targets for navloc with proposed nodes: (GEO F1, TOPO F1, build s or None).
TARGETS: dict[str, tuple[float, float, float | None]] = {
    "chicago": (0.85, 0.75, 30.0),
    "helsinki_1hz": (0.95, 0.90, None),
    "grid_1hz": (0.95, 0.90, None),
    "helsinki_0.2hz": (0.90, 0.80, None),
    "grid_0.2hz": (0.90, 0.80, None),
}


def verdicts(datasets: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per data set: navloc_proposed against its target and against the skeleton floor."""
    out: dict[str, dict[str, Any]] = {}
    for name, ds in datasets.items():
        b = ds["builders"]
        ours, floor = b.get("navloc_proposed"), b.get("skeleton")
        if ours is None:
            continue
        v: dict[str, Any] = {}
        if floor is not None:
            v["above_floor"] = bool(
                ours["geo_f1"] >= floor["geo_f1"] and ours["topo_f1"] >= floor["topo_f1"]
            )
        if name in TARGETS:
            geo, topo, secs = TARGETS[name]
            met = ours["geo_f1"] >= geo and ours["topo_f1"] >= topo
            if secs is not None:
                # CPU seconds: the machine these run on is shared, its wall clock is not ours.
                cpu = ours["build_cpu_s"]
                met = met and cpu is not None and cpu <= secs
            v["target"] = f"GEO >= {geo}, TOPO >= {topo}" + (
                f", build <= {secs:g} CPU s" if secs else ""
            )
            v["target_met"] = bool(met)
        out[name] = v
    return out


def _git(*args: str) -> str:
    done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False)
    return done.stdout.strip()


def _cell(v: Any, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def markdown(doc: dict[str, Any]) -> str:
    meta = doc["meta"]
    dirty = " + uncommitted ml/roadmap edits" if meta["roadmap_dirty"] else ""
    partial = "" if meta.get("complete") else " **Run not finished: data sets missing.**"
    head = "| data set | traces | builder | GEO P | GEO R | GEO F1 | TOPO P | TOPO R | TOPO F1 |"
    out = [
        "# Maps from GPS: data sets x builders (bench/map_real.py)",
        "",
        f"Builder at `{meta['commit']}`{dirty}, "
        f"{meta['date']}, `{meta['command']}`, {meta['machine']}. Scored with ml.roadmap.score "
        "(GEO one-to-one 5 m samples within 15 m; TOPO "
        f"{meta['topo_seeds']} seeds, 300 m, 15 m), truth cut to the driven roads. build_s: "
        "the builder's call only (wall clock on a shared machine; the process's CPU seconds in "
        f"brackets).{partial}",
        "",
        head + " build s (CPU s) | map km / truth km |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, ds in doc["datasets"].items():
        a = ds["about"]
        traces = f"{a['trips']} trips, {a['fixes']} fixes, {a['rate_hz']:g} Hz"
        for b, r in ds["builders"].items():
            if "failed" in r:
                out.append(
                    f"| {name} | {traces} | {b} | no map: {r['failed'][:70]} | | 0 | | | 0 | | |"
                )
                continue
            out.append(
                f"| {name} | {traces} | {b} | {_cell(r['geo_p'])} | {_cell(r['geo_r'])} | "
                f"**{_cell(r['geo_f1'])}** | {_cell(r['topo_p'])} | {_cell(r['topo_r'])} | "
                f"**{_cell(r['topo_f1'])}** | {_cell(r['build_s'], 1)} "
                f"({_cell(r['build_cpu_s'], 1)}) | "
                f"{r['map_km']:.1f} / {r['truth_km']:.1f} |"
            )
        if name == "chicago":
            for peer, r in doc["peers"]["chicago"].items():
                out.append(
                    f"| chicago | (peer, mapeval README) | {peer} | {_cell(r['geo_p'])} | "
                    f"{_cell(r['geo_r'])} | {_cell(r['geo_f1'])} | {_cell(r['topo_p'])} | "
                    f"{_cell(r['topo_r'])} | {_cell(r['topo_f1'])} | {_cell(r['build_s'], 0)} | |"
                )
    out += ["", "navloc with proposed nodes against issue 18's targets and the skeleton floor:", ""]
    for name, v in doc["verdicts"].items():
        parts = []
        if "target" in v:
            parts.append(f"target {v['target']}: {'met' if v['target_met'] else 'NOT met'}")
        if "above_floor" in v:
            parts.append("above the skeleton" if v["above_floor"] else "BELOW the skeleton")
        out.append(f"- `{name}`: " + "; ".join(parts))
    out += ["", "Data sets:", ""]
    for name, ds in doc["datasets"].items():
        out.append(f"- `{name}`: " + ", ".join(f"{k} {v}" for k, v in ds["about"].items()))
    return "\n".join(out) + "\n"


def write(doc: dict[str, Any], out: Path, complete: bool) -> None:
    doc["meta"]["complete"] = complete
    doc["verdicts"] = verdicts(doc["datasets"])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    out.with_suffix(".md").write_text(markdown(doc))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer trips, Chicago's first 150")
    ap.add_argument("--only", nargs="+", default=None, help="data sets to run (default all)")
    ap.add_argument("--builders", nargs="+", choices=BUILDERS, default=list(BUILDERS))
    ap.add_argument("--out", type=Path, default=RESULTS / "map_real.json")
    ap.add_argument(
        "--source",
        choices=PROPOSAL_SOURCES,
        default=ProposalConfig().source,
        help="where navloc_proposed's nodes come from (ProposalConfig.source)",
    )
    a = ap.parse_args()
    conf = AreaMapConfig(proposal=ProposalConfig(source=a.source))
    config = ScoreConfig(topo_seeds=300 if a.quick else 1000)
    console = Console()
    doc: dict[str, Any] = {
        "meta": {
            "commit": _git("rev-parse", "--short", "HEAD"),
            "roadmap_dirty": bool(_git("status", "--porcelain", "--", "ml/roadmap")),
            "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "command": "bench/map_real.py" + (" --quick" if a.quick else ""),
            "proposal_source": a.source,
            "machine": f"{platform.machine()}, {len(os.sched_getaffinity(0))} cores",
            "topo_seeds": config.topo_seeds,
            "seed": SEED,
        },
        "datasets": {},
        "peers": {"chicago": CHICAGO_PEERS},
    }
    makers = data_sets(a.quick, set(a.only) if a.only else None)
    columns = (TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console) as bar:
        task = bar.add_task("data sets", total=len(makers) * len(a.builders))
        for make in makers:
            bar.update(task, description="preparing a data set")
            ds = make()
            row: dict[str, Any] = {"about": ds.about, "builders": {}}
            for builder in a.builders:
                bar.update(task, description=f"{ds.name}: {builder}")
                r = run_builder(ds, builder, config, conf, console)
                row["builders"][builder] = r
                if "failed" not in r:
                    console.print(
                        f"{ds.name:<15} {builder:<16} GEO {r['geo_p']:.3f}/{r['geo_r']:.3f}/"
                        f"{r['geo_f1']:.3f}  TOPO {r['topo_p']:.3f}/{r['topo_r']:.3f}/"
                        f"{r['topo_f1']:.3f}  build {r['build_s']:.1f} s "
                        f"({r['build_cpu_s']:.1f} CPU s)"
                    )
                bar.advance(task)
            doc["datasets"][ds.name] = row
            # Written after every data set: a run cut short still leaves what it measured.
            write(doc, a.out, complete=False)
    write(doc, a.out, complete=True)
    console.print(f"wrote {a.out} and {a.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
