"""Incremental map builds against builds from scratch (issue 18 item 5).

    .venv/bin/python bench/map_incremental.py            # every data set, Chicago growth
    .venv/bin/python bench/map_incremental.py --only helsinki_1hz

Per data set of bench/map_real.py: the map of all trips but the last k (k = 5 % of them, at
least 2) is built from scratch; then the map of all trips twice, from scratch and as an update
of that one (build_area_map's `previous`). Reported: both builds' CPU time and their ratio,
GEO / TOPO F1 of the update against the scratch build (the target: GEO F1 >= 0.98), and, as
the yardstick of how much k trips move a map at all, the base map against the scratch build.
Chicago also grows: bases of 200, 400 and all but 20 trips, each updated with the next 20,
show whether the update's time follows the new data or all of it.

Writes bench/results/map_incremental.json and .md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import map_real as mr
from ml.roadmap.build import AreaDrive, AreaMapConfig, AreaMapResult, AreaNodes, build_area_map
from ml.roadmap.score import RoadGraph, ScoreConfig, score_map
from ml.roadmap.trace_folder import area_for_tracks

WORK = mr.CACHE / "incremental"
OUT = mr.RESULTS / "map_incremental"


def _lines(ds: mr.DataSet, out: Path) -> list[np.ndarray]:
    doc = json.loads((out / "map.geojson").read_text())
    return [
        np.stack(ds.to_xy(*np.asarray(f["geometry"]["coordinates"], dtype=float).T[:2]), axis=1)
        for f in doc["features"]
    ]


def _against(ds: mr.DataSet, truth: Path, cand: Path) -> dict[str, float]:
    cfg = ScoreConfig()
    s = score_map(
        RoadGraph.from_lines(_lines(ds, truth), cfg.snap_m),
        RoadGraph.from_lines(_lines(ds, cand), cfg.snap_m),
        cfg,
    ).score
    return {"geo_f1": round(s.geo.f1, 4), "topo_f1": round(s.topo.pooled.f1, 4)}


def _timed(fn: Any) -> float:
    cpu0 = time.process_time()
    fn()
    return round(time.process_time() - cpu0, 2)


def one(ds: mr.DataSet, n_base: int, n_new: int, tag: str) -> dict[str, Any]:
    """Base of the first n_base trips, updated with the next n_new, against scratch."""
    area = area_for_tracks(ds.tracks)
    drives = [AreaDrive(f"trip{i:05d}", t) for i, t in enumerate(ds.tracks)]
    base_drives, all_drives = drives[:n_base], drives[: n_base + n_new]
    nodes, conf = AreaNodes((), (), 1), AreaMapConfig()
    root = WORK / tag
    shutil.rmtree(root, ignore_errors=True)
    base_s = _timed(lambda: build_area_map(conf, base_drives, nodes, area, root / "base"))
    scratch_s = _timed(lambda: build_area_map(conf, all_drives, nodes, area, root / "scratch"))
    update_s = _timed(
        lambda: build_area_map(
            conf, all_drives, nodes, area, root / "update", previous=root / "base"
        )
    )
    stats = AreaMapResult.load(root / "update").stats["incremental"]
    return {
        "trips_base": n_base,
        "trips_new": n_new,
        "base_cpu_s": base_s,
        "scratch_cpu_s": scratch_s,
        "update_cpu_s": update_s,
        "update_over_scratch": round(update_s / scratch_s, 3),
        "update_vs_scratch": _against(ds, root / "scratch", root / "update"),
        "base_vs_scratch": _against(ds, root / "scratch", root / "base"),
        "update_vs_truth": mr.scored(ds, _lines(ds, root / "update"), ScoreConfig()),
        "scratch_vs_truth": mr.scored(ds, _lines(ds, root / "scratch"), ScoreConfig()),
        "update": stats,
    }


def markdown(doc: dict[str, Any]) -> str:
    rows = [
        "| data set | trips base + new | scratch CPU s | update CPU s | ratio | update vs "
        "scratch GEO / TOPO F1 | base vs scratch GEO / TOPO F1 | passes re-bucketed / kept | "
        "segments refitted |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in doc["runs"].items():
        u, b, inc = r["update_vs_scratch"], r["base_vs_scratch"], r["update"]
        rows.append(
            f"| {name} | {r['trips_base']} + {r['trips_new']} | {r['scratch_cpu_s']} | "
            f"{r['update_cpu_s']} | {r['update_over_scratch']} | {u['geo_f1']} / {u['topo_f1']} |"
            f" {b['geo_f1']} / {b['topo_f1']} | {inc['pieces_rebucketed']} / "
            f"{inc['pieces_kept']} | {inc['segments_refitted']} |"
        )
    head = [
        "# Incremental map builds against builds from scratch",
        "",
        f"`bench/map_incremental.py` at {doc['commit']}, {doc['date']}, {doc['machine']}. "
        "CPU time of the build call alone. Target: update vs scratch GEO F1 >= 0.98.",
        "",
    ]
    return "\n".join(head + rows) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="*", help="data sets (bench/map_real.py names)")
    parser.add_argument("--no-growth", action="store_true", help="skip Chicago's growth runs")
    args = parser.parse_args()
    console = Console()
    only = set(args.only) if args.only else None
    doc: dict[str, Any] = {
        "commit": mr._git("rev-parse", "--short", "HEAD"),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{mr.os.cpu_count()} CPUs",
        "runs": {},
    }
    for make in mr.data_sets(False, only):
        ds = make()
        n = len(ds.tracks)
        k = max(2, round(0.05 * n))
        console.print(f"{ds.name}: {n - k} trips, then {k} more")
        doc["runs"][ds.name] = one(ds, n - k, k, ds.name)
        console.print(doc["runs"][ds.name])
        if ds.name == "chicago" and not args.no_growth:
            for base in (200, 400, n - 20):
                tag = f"chicago_{base}+20"
                console.print(f"{tag}")
                doc["runs"][tag] = one(ds, base, 20, tag)
                console.print(doc["runs"][tag])
        OUT.with_suffix(".json").write_text(json.dumps(doc, indent=1, sort_keys=True))
        OUT.with_suffix(".md").write_text(markdown(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
