"""Analytical road map on real traces: the mapconstruction.org Chicago benchmark (issue 6).

Builds the map from the 889 UIC shuttle trips of ../shared/data/mapconstruction and scores its
centreline GeoJSON with ../shared/tools/mapeval (GEO / TOPO, run from its folder) against the
OpenStreetMap ground truth shipped with the benchmark, cut to the roads the trips drive.

    .venv/bin/python bench/map_chicago.py                          # truth nodes, RTS smoothing
    .venv/bin/python bench/map_chicago.py --nodes truth proposed --smooth rts linear

Steps: every trip read by ml.roadmap.chicago.read_xyt (x y t lines, UTM 16N), projected
into one LocalFrame, densified to ~1 m (``--smooth rts``: ml.annotate's RTS smoother on the
~3 s fixes, or ``linear``: straight lines between fixes), nodes, ml.roadmap.align.build_map,
ml.roadmap.export.centreline_geojson, mapeval.

Nodes (``--nodes``): ``truth`` = junctions (degree >= 3) of the ground truth cut to the driven
roads, the "centre and radius" an admin would give (paper § Analytical Map Representation),
each a ``--radius-m`` disc; ``proposed`` = ml.roadmap.proposals.propose_nodes on the tracks.

Rare roads (issue 18): the build keeps roads driven once or twice when ml.roadmap.evidence
finds them consistent (off the confirmed roads for ``--off-share`` of their length, or the
other direction of one), not by a traversal count; ``--min-traversals 3 --off-share -1`` is
the pre-issue-18 map. ``--branch`` adds nodes where rare roads leave confirmed ones.

Published figures: Ahmed et al. (GeoInformatica 2015) score the benchmark's algorithms on
Chicago with their own path-based / graph-sampling distances; no table of those figures ships
in shared/data or tools/mapeval, so none is printed (and those metrics are not mapeval's).
"""

from __future__ import annotations

import argparse
import itertools
import json
import pickle
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pyproj import Transformer

from ml.annotate import AnnotateConfig, smooth_track
from ml.clean import CleanConfig, split_at_long_steps
from ml.geo import LocalFrame
from ml.roadmap.align import build_map, join_stats
from ml.roadmap.chicago import CHICAGO_CRS, extract_trips, read_trips, write_truth_csv
from ml.roadmap.evidence import BranchConfig, EvidenceConfig, drop_strays
from ml.roadmap.export import centreline_geojson
from ml.roadmap.fit import MapBuildConfig, drop_rare
from ml.roadmap.graph import Intersection, NodeIndex
from ml.roadmap.map import RoadMap
from ml.track import Track

FloatArray = npt.NDArray[np.float64]
ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "mapconstruction"
MAPEVAL = ROOT.parent / "shared" / "tools" / "mapeval"
# The shuttle fixes are ~3 s apart with gaps up to 29 s (measured); the phone default of 5 s
# would cut every trip into ~10 pieces and drop the ends of each at the node rims.
MAX_GAP_S = 30.0
# Consecutive fixes farther apart are a gap the smoother would draw through a block: the
# distance between consecutive Chicago fixes is 24 / 29 / 33 / 44 m at its median / p90 / p99 /
# p99.9 (the shuttles' ~3 s spacing), so 50 m is past every ordinary step (--smooth rts-split).
MAX_BRIDGE_M = 50.0
# Straight lines across a longer stretch cut corners by tens of metres: end the piece there.
MAX_LINEAR_STEP_M = 150.0


# --------------------------------------------------------------------------- tracks


def resample_arc_m(xy_m: FloatArray, step_m: float) -> FloatArray:
    """(N, 2) polyline -> points every step_m of arc length (ends kept); repeats dropped."""
    seg = np.hypot(*np.diff(xy_m, axis=0).T)
    keep = np.concatenate(([True], seg > 1e-6))
    xy = xy_m[keep]
    s = np.concatenate(([0.0], np.cumsum(seg[seg > 1e-6])))
    if s[-1] <= 0.0:
        return xy[:1]
    q = np.linspace(0.0, s[-1], max(int(np.ceil(s[-1] / step_m)), 1) + 1)
    return np.stack([np.interp(q, s, xy[:, c]) for c in range(2)], axis=1)


def linear_pieces_m(track: Track, frame: LocalFrame, step_m: float) -> list[FloatArray]:
    """Fixes joined by straight lines, cut where fixes are too far apart in time or space."""
    x, y = frame.to_local(track.lat_deg, track.lon_deg)
    xy = np.stack((x, y), axis=1)
    jump = np.hypot(*np.diff(xy, axis=0).T)
    cut = np.flatnonzero((np.diff(track.t_s) > MAX_GAP_S) | (jump > MAX_LINEAR_STEP_M)) + 1
    return [resample_arc_m(p, step_m) for p in np.split(xy, cut) if p.shape[0] >= 2]


def rts_pieces_m(track: Track, frame: LocalFrame, step_m: float) -> list[FloatArray]:
    """The annotation's RTS smoother (gap limit raised to MAX_GAP_S), resampled by arc length."""
    config = AnnotateConfig(clean=replace(CleanConfig(), max_gap_s=MAX_GAP_S))
    pieces = []
    for seg in smooth_track(track, config, frame).segments:
        # 0.2 s is ~2 m at shuttle speed; the arc resampling then spaces them step_m apart.
        xy = seg.position_at(np.arange(seg.t_start_s, seg.t_end_s, 0.2))
        if xy.shape[0] >= 2:
            pieces.append(resample_arc_m(xy, step_m))
    return pieces


def rts_split_pieces_m(track: Track, frame: LocalFrame, step_m: float) -> list[FloatArray]:
    """rts_pieces_m on the pieces between fixes more than MAX_BRIDGE_M apart: such a gap is
    left unjoined, not smoothed through the block (ml.clean.split_at_long_steps)."""
    out: list[FloatArray] = []
    for piece in split_at_long_steps(track, frame, MAX_BRIDGE_M):
        if len(piece) >= CleanConfig().min_segment_fixes:
            out.extend(rts_pieces_m(piece, frame, step_m))
    return out


def dense_tracks_m(
    trips: list[Track], frame: LocalFrame, smooth: str, step_m: float
) -> list[FloatArray]:
    densify = {"rts": rts_pieces_m, "rts-split": rts_split_pieces_m}.get(smooth, linear_pieces_m)
    out: list[FloatArray] = []
    for track in trips:
        out.extend(p for p in densify(track, frame, step_m) if p.shape[0] >= 2)
    return out


def cached(folder: Path | None, name: str, make: Callable[[], Any]) -> Any:
    """make(), pickled under folder/name and read from there next time (no folder: make()).
    The proposals take minutes on the shared 2 cores; the build and its judging, measured
    here, do not reuse anything."""
    if folder is None:
        return make()
    path = folder / name
    if path.is_file():
        return pickle.loads(path.read_bytes())
    value = make()
    folder.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(value))
    return value


# --------------------------------------------------------------------------- nodes


def _mapeval() -> Any:
    """The scorer's module, for its ground-truth cut only (it is a tool, not project code)."""
    if str(MAPEVAL) not in sys.path:
        sys.path.insert(0, str(MAPEVAL))
    import evaluate  # type: ignore[import-not-found]

    return evaluate


def truth_nodes(
    frame: LocalFrame, gt: tuple[Path, Path], trips_dir: Path, radius_m: float
) -> list[Intersection]:
    """Junctions of the driven ground truth: degree >= 3 after mapeval's cut to the traces.

    The full OSM graph's junctions include every cross street and parking aisle the shuttles
    pass; a disc there splits a road for nothing, so only junctions of driven roads are used.
    """
    ev = _mapeval()
    p = ev.DEFAULTS
    graph = ev.load_csv_graph(str(gt[0]), str(gt[1]), p["snap"])
    cut, _ = ev.restrict_to_traces(
        graph, ev.load_traces(str(trips_dir)), p["step"], p["cover_dist"], p["cover_frac"],
        p["cover_max_gap"], p["cover_angle"], p["cover_mode"],
    )  # fmt: skip
    degree = np.bincount(cut.edges.ravel(), minlength=len(cut.xy))
    xy_utm = cut.xy[degree >= 3]
    lon, lat = Transformer.from_crs(CHICAGO_CRS, "EPSG:4326", always_xy=True).transform(
        xy_utm[:, 0], xy_utm[:, 1]
    )
    x, y = frame.to_local(lat, lon)
    return [
        Intersection(f"osm{i}", float(a), float(b), radius_m)
        for i, (a, b) in enumerate(zip(x, y, strict=True))
    ]


def proposed_nodes(tracks_xy_m: list[FloatArray]) -> list[Intersection]:
    # Lazy: written alongside this bench (issue 6); --nodes truth runs without it.
    from ml.roadmap.proposals import ProposalConfig, propose_nodes

    return list(propose_nodes(tracks_xy_m, ProposalConfig()))


def frequent_roads(road_map: RoadMap, min_traversals: int) -> RoadMap:
    """The map without segments driven fewer than min_traversals times, nor turns onto them.

    889 trips of noisy fixes include one-off detours and excursions of a few passes; each is
    a "road" to the segmentation. Issue 6 asks >= 3 traversals per segment for a fit. The
    build does the same with MapBuildConfig.min_traversals (before the refit); filtering one
    build here scores several thresholds without rebuilding.
    """
    kept = drop_rare(road_map.segments, min_traversals)
    return RoadMap(road_map.nodes, kept, road_map.sample_step_m)


def consistent_roads(road_map: RoadMap, evidence: EvidenceConfig) -> RoadMap:
    """The map without the rare roads ml.roadmap.evidence calls stray traces (the build does
    the same before its refit; filtering one unfiltered build scores several settings)."""
    return RoadMap(road_map.nodes, drop_strays(road_map.segments, evidence), road_map.sample_step_m)


# --------------------------------------------------------------------------- scoring


def score(cand: Path, gt: tuple[Path, Path], trips_dir: Path, out_json: Path) -> dict[str, Any]:
    """mapeval, run from its folder as its README says: CSV truth + GeoJSON candidate, UTM 16N."""
    subprocess.run(
        [sys.executable, "evaluate.py", "--gt", str(gt[0]), str(gt[1]), "--cand", str(cand),
         "--crs", CHICAGO_CRS, "--traces", str(trips_dir), "--json", str(out_json)],
        cwd=MAPEVAL, check=True, capture_output=True,
    )  # fmt: skip
    result: dict[str, Any] = json.loads(out_json.read_text())
    return result


def report_line(label: str, r: dict[str, Any]) -> str:
    g, t, d = r["geo"]["one_to_one"], r["topo"]["pooled"], r["dist"]
    return (
        f"{label:<22} GEO P/R/F1 {g['precision']:.3f}/{g['recall']:.3f}/{g['f1']:.3f}"
        f"  TOPO P/R/F1 {t['precision']:.3f}/{t['recall']:.3f}/{t['f1']:.3f}"
        f"  map->truth mean {d['cand_to_gt']['mean']} m (p95 {d['cand_to_gt']['p95']})"
        f"  truth->map mean {d['gt_to_cand']['mean']} m"
        f"  [{r['candidate']['km']} km map vs {r['gt']['km']} km truth]"
    )


# --------------------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", nargs="+", choices=("truth", "proposed"), default=["truth"])
    ap.add_argument("--smooth", nargs="+", choices=("rts", "rts-split", "linear"), default=["rts"])
    # 25 m: best GEO/TOPO F1 of 15/20/25/30 m on the first 100 trips (the fixes scatter
    # +-20 m, and a pass that cuts a corner outside a smaller disc skips the node).
    ap.add_argument("--radius-m", type=float, default=25.0, help="disc radius of truth nodes")
    ap.add_argument("--step-m", type=float, default=1.0, help="densified track spacing")
    ap.add_argument("--trips", type=int, default=0, help="use only the first N trips (0: all)")
    ap.add_argument(
        "--min-traversals", type=int, nargs="+", default=[1], help="drop rarer segments"
    )
    # Issue 18: roads driven once or twice are judged by ml.roadmap.evidence; -1: no judging
    # (every segment driven >= --min-traversals times is kept, as before issue 18).
    ap.add_argument(
        "--off-share",
        type=float,
        nargs="+",
        default=[EvidenceConfig().min_off_share],
        help="keep a rare road with at least this share off other roads (-1: keep all)",
    )
    ap.add_argument(
        "--branch", action="store_true", help="nodes where rare roads leave confirmed ones"
    )
    ap.add_argument(
        "--keep-full", action="store_true", help="pickle the unjudged map for map_evidence.py"
    )
    ap.add_argument("--out", type=Path, default=None, help="keep maps and scores here")
    ap.add_argument(
        "--cache", type=Path, default=None, help="reuse densified tracks and proposed nodes"
    )
    a = ap.parse_args()
    a.out = out = a.out or Path(tempfile.mkdtemp(prefix="map_chicago_"))
    out.mkdir(parents=True, exist_ok=True)
    trips = [t for _, t in read_trips(DATA / "tracks_chicago.zip")]
    trips = trips[: a.trips] if a.trips else trips
    trips_dir = extract_trips(DATA / "tracks_chicago.zip", out / "trips")
    if a.trips:  # the scorer cuts the truth to the trips used
        for extra in sorted(trips_dir.glob("trip_*.txt"))[a.trips :]:
            extra.unlink()
    gt = write_truth_csv(DATA / "maps_chicago.zip", out / "truth")
    frame = LocalFrame.for_points(
        np.concatenate([t.lat_deg for t in trips]), np.concatenate([t.lon_deg for t in trips])
    )
    print(f"{len(trips)} trips, {sum(len(t) for t in trips)} fixes; frame {frame.to_dict()}")
    print("published figures (Ahmed et al. 2015): not available offline; ours only")
    for smooth in a.smooth:
        t0 = time.time()
        tracks = cached(a.cache, f"tracks_{smooth}_{a.step_m:g}m_{len(trips)}.pkl",
                        lambda s=smooth: dense_tracks_m(trips, frame, s, a.step_m))  # fmt: skip
        km = sum(float(np.sum(np.hypot(*np.diff(p, axis=0).T))) for p in tracks) / 1000
        took_s = time.time() - t0
        print(f"[{smooth}] {len(tracks)} pieces, {km:.0f} km at {a.step_m} m ({took_s:.0f} s)")
        for kind in a.nodes:
            run(kind, smooth, tracks, frame, gt, trips_dir, a)
    print(f"maps and scores in {out}")
    return 0


def run(
    kind: str,
    smooth: str,
    tracks: list[FloatArray],
    frame: LocalFrame,
    gt: tuple[Path, Path],
    trips_dir: Path,
    args: argparse.Namespace,
) -> None:
    t0 = time.time()
    raw = (
        truth_nodes(frame, gt, trips_dir, args.radius_m)
        if kind == "truth"
        else cached(args.cache, f"nodes_{smooth}_{args.step_m:g}m_{len(tracks)}.pkl",
                    lambda: proposed_nodes(tracks))
    )  # fmt: skip
    nodes = NodeIndex.build(raw)
    t_nodes = time.time() - t0
    try:
        # One build without judging; each --off-share judges it afterwards.
        unjudged = MapBuildConfig(
            evidence=EvidenceConfig(min_off_share=0.0),
            branch=BranchConfig() if args.branch else None,
        )
        full = build_map(tracks, nodes, unjudged)
    except ValueError as exc:  # a fit the build cannot make: report it, run the rest
        print(f"{kind}/{smooth}: build_map FAILED with {len(nodes.nodes)} nodes: {exc}")
        return
    t_build = time.time() - t0 - t_nodes
    radii = nodes.radii_m
    print(
        f"{kind}/{smooth}: {len(raw)} nodes -> {len(nodes.nodes)} merged (radius median "
        f"{np.median(radii):.0f} m, max {radii.max():.0f} m); nodes {t_nodes:.0f} s, "
        f"build {t_build:.0f} s; {len(full.nodes.nodes) - len(nodes.nodes)} branch nodes"
    )
    if args.keep_full:
        (args.out / f"full_{kind}_{smooth}.pkl").write_bytes(pickle.dumps((full, tracks)))
    for k, share in itertools.product(args.min_traversals, args.off_share):
        road_map = frequent_roads(full, k)
        if share >= 0:
            road_map = consistent_roads(road_map, EvidenceConfig(min_off_share=share))
        label = f"{kind}/{smooth}/>={k}/off{share:g}"
        name = f"{kind}_{smooth}_min{k}" + (f"_off{share:g}" if share >= 0 else "")
        cand = args.out / f"map_{name}.geojson"
        # The unmerged discs: lines end at each junction's centre, not a merged disc's middle.
        cand.write_text(json.dumps(centreline_geojson(road_map, frame, junctions=raw)))
        r = score(cand, gt, trips_dir, args.out / f"score_{name}.json")
        js = join_stats(road_map.segments)
        print(
            f"{label}: {len(road_map.roads())} roads, {len(road_map.turns())} turns; join gap "
            f"max {js.max_gap_m:.3f} m, kink max {js.max_kink_deg:.2f} deg"
        )
        print(report_line(label, r))


if __name__ == "__main__":
    raise SystemExit(main())
