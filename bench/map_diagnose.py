"""What is wrong with the Chicago map, by kind and length (issue 18 item 1).

Scores a map of the mapconstruction.org Chicago benchmark with the project's scorer
(ml.roadmap.score, the truth cut to the roads the trips drive), cross-checks the figures with
../shared/tools/mapeval, classifies every failure (ml.roadmap.diagnose) and prints the table;
writes the scorer's plot of the whole area and of its worst 600 m window.

    # the map bench/map_chicago.py builds with proposed nodes (its --out folder):
    nice .venv/bin/python bench/map_chicago.py --nodes proposed --out /tmp/chi
    .venv/bin/python bench/map_diagnose.py --map /tmp/chi/map_proposed_rts_min3.geojson \\
        --out /tmp/chi/diagnose
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ml.roadmap.chicago import CHICAGO_CRS, extract_trips, write_truth_csv
from ml.roadmap.diagnose import TRUTH_CLASSES, diagnose, failure_table
from ml.roadmap.score import ScoreConfig, ScoreResult, densify_traces, score_map
from ml.roadmap.score_io import MetricFrame, read_graph_file, read_traces
from ml.roadmap.score_plot import MARK_STYLE, plot_score, score_figure

FloatArray = npt.NDArray[np.float64]
ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "mapconstruction"
MAPEVAL = ROOT.parent / "shared" / "tools" / "mapeval"
WINDOW_M = 600.0


def mapeval_figures(
    truth: tuple[Path, Path], cand: Path, trips: Path, out_json: Path
) -> dict[str, float] | None:
    """The reference scorer's GEO / TOPO F1 on the same inputs (None where it is absent)."""
    if not (MAPEVAL / "evaluate.py").is_file():
        return None
    subprocess.run(
        [sys.executable, "evaluate.py", "--gt", str(truth[0]), str(truth[1]), "--cand",
         str(cand), "--crs", CHICAGO_CRS, "--traces", str(trips), "--json", str(out_json)],
        cwd=MAPEVAL, check=True, capture_output=True,
    )  # fmt: skip
    r = json.loads(out_json.read_text())
    g, t = r["geo"]["one_to_one"], r["topo"]["pooled"]
    return {"geo_f1": g["f1"], "topo_f1": t["f1"], "geo_p": g["precision"], "geo_r": g["recall"],
            "topo_p": t["precision"], "topo_r": t["recall"]}  # fmt: skip


def worst_window(result: ScoreResult, window_m: float) -> tuple[float, float]:
    """Lower-left corner of the window_m square holding the most unmatched samples."""
    hit = np.zeros(len(result.truth_samples.xy_m), dtype=bool)
    hit[result.map_match[result.map_match >= 0]] = True
    bad = np.concatenate(
        (result.truth_samples.xy_m[~hit], result.map_samples.xy_m[result.map_match < 0])
    )
    if len(bad) == 0:
        lo = result.truth.xy_m.min(axis=0)
        return float(lo[0]), float(lo[1])
    cell = np.floor(bad / (window_m / 2)).astype(np.int64)  # half-window grid, 2x2 windows
    keys, count = np.unique(cell, axis=0, return_counts=True)
    best, best_n = keys[0], -1
    lookup = {tuple(k): int(c) for k, c in zip(keys.tolist(), count.tolist(), strict=True)}
    for k in keys.tolist():
        n = sum(lookup.get((k[0] + dx, k[1] + dy), 0) for dx in (0, 1) for dy in (0, 1))
        if n > best_n:
            best, best_n = np.array(k), n
    corner = best * (window_m / 2)
    return float(corner[0]), float(corner[1])


def trips_along(
    result: ScoreResult, truth_class: npt.NDArray[np.int64], kind: str, traces: list[FloatArray]
) -> list[tuple[float, int]]:
    """(length m, trips) per piece of one truth class: how often the traces drive a road the
    map lacks, as the median over its samples of the trips passing within 20 m."""
    gt = result.truth_samples
    idx = np.flatnonzero(truth_class == TRUTH_CLASSES.index(kind))
    if len(idx) == 0:
        return []
    pts, trip = [], []
    for k, tr in enumerate(traces):
        dense, _ = densify_traces([tr], 5.0, 500.0)
        pts.append(dense)
        trip.append(np.full(len(dense), k))
    tree = cKDTree(np.concatenate(pts))
    trip_of = np.concatenate(trip)
    n, label = connected_components(gt.links[idx][:, idx], directed=False)
    near = tree.query_ball_point(gt.xy_m[idx], 20.0)
    trips_near = np.array([len(set(trip_of[k].tolist())) for k in near], dtype=np.float64)
    out = []
    for c in range(n):
        members = label == c
        out.append((float(members.sum()) * 5.0, int(np.median(trips_near[members]))))
    return out


def save_window(
    result: ScoreResult,
    traces: list[FloatArray],
    marks: dict[str, FloatArray],
    title: str,
    corner: tuple[float, float],
    path: Path,
) -> Path:
    """The score figure cut to the WINDOW_M square at corner."""
    fig = score_figure(result, traces, title=f"{title} {WINDOW_M:g} m at {corner}", marks=marks)
    ax = fig.axes[0]
    ax.set_xlim(corner[0], corner[0] + WINDOW_M)
    ax.set_ylim(corner[1], corner[1] + WINDOW_M)
    fig.savefig(path, dpi=110, metadata={"Software": None})
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", type=Path, required=True, help="the map's centreline GeoJSON")
    ap.add_argument("--out", type=Path, default=None, help="plots and JSON here")
    ap.add_argument("--name", default="navloc proposed nodes", help="label of the map")
    ap.add_argument(
        "--window",
        type=float,
        nargs=2,
        action="append",
        default=[],
        metavar=("X0", "Y0"),
        help="also plot the 600 m window with this lower-left corner (scoring CRS metres)",
    )
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="map_diagnose_"))
    out.mkdir(parents=True, exist_ok=True)
    truth_csv = write_truth_csv(DATA / "maps_chicago.zip", out / "truth")
    trips_dir = extract_trips(DATA / "tracks_chicago.zip", out / "trips")
    config = ScoreConfig()
    t0 = time.time()
    truth_file = read_graph_file(list(truth_csv), "truth")
    map_file = read_graph_file([a.map], "map")
    frame = MetricFrame(CHICAGO_CRS, [truth_file, map_file])
    traces = read_traces(trips_dir, frame)
    result = score_map(
        frame.graph(truth_file, config.snap_m), frame.graph(map_file, config.snap_m), config, traces
    )
    took_s = time.time() - t0
    s = result.score
    g, t = s.geo, s.topo.pooled
    print(f"{a.name}: {a.map}")
    print(
        f"navloc map score: GEO P/R/F1 {g.precision:.3f}/{g.recall:.3f}/{g.f1:.3f}  "
        f"TOPO P/R/F1 {t.precision:.3f}/{t.recall:.3f}/{t.f1:.3f}  "
        f"[{s.map_km:.1f} km map vs {s.truth_km:.1f} km truth; {took_s:.0f} s]"
    )
    ref = mapeval_figures(truth_csv, a.map, trips_dir, out / "mapeval.json")
    if ref is not None:
        print(
            f"mapeval (reference):  GEO F1 {ref['geo_f1']:.3f} (ours {g.f1:.3f}, "
            f"diff {g.f1 - ref['geo_f1']:+.4f})  TOPO F1 {ref['topo_f1']:.3f} "
            f"(ours {t.f1:.3f}, diff {t.f1 - ref['topo_f1']:+.4f})"
        )
    diag = diagnose(result, config.step_m, config.geo_match_m)
    print()
    print(failure_table(diag))
    print()
    print("truth pieces the map lacks, by the trips that drive them (km, pieces):")
    evidence: dict[str, dict[str, list[float]]] = {}
    for kind in ("missed", "stops_short"):
        pieces = trips_along(result, diag.truth_class, kind, traces)
        bands = {"0 trips": (0, 0), "1-2 trips": (1, 2), "3-9 trips": (3, 9)}
        bands[">=10 trips"] = (10, 10**9)
        row: dict[str, list[float]] = {}
        for name, (lo, hi) in bands.items():
            sel = [m for m, n in pieces if lo <= n <= hi]
            row[name] = [sum(sel), len(sel)]
        evidence[kind] = row
        cells = ", ".join(f"{k}: {v[0] / 1000:.2f} km ({v[1]})" for k, v in row.items())
        print(f"  {kind}: {cells}")
    marks = {k: diag.junction_xy_m[k] for k in MARK_STYLE}
    whole = plot_score(result, out / "score.png", traces, title=a.name, marks=marks)
    x0, y0 = worst_window(result, WINDOW_M)
    worst = save_window(
        result, traces, marks, f"{a.name}, worst", (x0, y0), out / "score_worst.png"
    )
    for k, corner in enumerate(a.window):
        save_window(result, traces, marks, a.name, tuple(corner), out / f"score_window{k}.png")
    summary = {
        "map": str(a.map),
        "score": s.to_dict(),
        "mapeval": ref,
        "pieces": {
            f"{p.side}.{p.kind}": {
                "pieces": len(p.length_m),
                "km": round(float(p.length_m.sum()) / 1000, 3),
                "by_length": p.by_bin(diag.config.bins_m),
                "share": round(p.share, 4),
            }
            for p in diag.pieces
        },
        "junctions": diag.junctions,
        "lacking_by_trips": evidence,
        "short_dead_ends": diag.short_dead_ends,
        "worst_window_m": [x0, y0, WINDOW_M],
    }
    (out / "diagnosis.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"\nplots: {whole}, {worst}; figures: {out / 'diagnosis.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
