"""Analytical road map on the drive world: built from the drives' GPS vs the true centrelines.

Prints one table: the gap and kink at segment joins after each fitting stage (paper's initial
fit, paper's neighbour refit, pinned joins), GEO / TOPO / distance (../shared/tools/mapeval, run
from its folder) against two truths (see main), the directed roads' distance to the lane
driven, and a row for the same pipeline on the true poses (the floor GPS cannot beat); then
projection accuracy of the true poses onto the map.

    .venv/bin/python bench/map_world.py --world /tmp/aw            # an existing world
    .venv/bin/python bench/map_world.py --simulate 3 --minutes 4   # simulate one first
    .venv/bin/python bench/map_world.py --gps-only 20 --minutes 10 --seed 2026 --world /tmp/mw
                                             # issue 6's world; cached in --world after one run

Nodes are the world's true nodes; each radius is the extent of the SUMO junction's paved shape
+ 5 m for the GPS error (clipped to 10...25 m): the "centre and radius" an admin would give
(paper § Analytical Map Representation).
"""

from __future__ import annotations

import argparse
import csv
import json
import pickle
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

# The cached worlds are pickles of bench.map_world.World, also when other benches made them.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ml.annotate import AnnotateConfig, smooth_track
from ml.geo import LocalFrame
from ml.gps import parse_gps
from ml.roadmap.align import build_map, join_stats, pin_joins
from ml.roadmap.export import centreline_geojson
from ml.roadmap.fit import MapBuildConfig, bucket_tracks, fit_initial, refit_with_neighbours
from ml.roadmap.graph import Intersection, NodeIndex, RoadId
from ml.roadmap.map import RoadMap
from ml.roadmap.project import MapProjector

FloatArray = npt.NDArray[np.float64]
MAPEVAL = Path(__file__).resolve().parents[2] / "shared" / "tools" / "mapeval"
SAMPLE_DT_S = 0.1  # smoothed tracks are sampled densely: ~1 m apart at town speeds
# Smoothed GPS is ~2-3 m off the lane (sigma 4 m fixes); a smaller disc is missed by passes
# through it and the two roads either side fuse into one false road.
MIN_RADIUS_M = 10.0
MIN_TRAVERSALS = 3  # issue 6's targets hold for segments driven at least this often
GPS_MARGIN_M = 5.0  # added to the paved extent, for the same reason


@dataclass(frozen=True)
class World:
    frame: LocalFrame
    nodes: list[Intersection]
    gps_tracks_m: list[FloatArray]  # smoothed GPS, local frame
    true_xy_m: list[FloatArray]  # true poses (video frames), local frame
    true_heading_rad: list[FloatArray]
    centreline: Path


def _node_radii_m(world: Path) -> dict[str, float]:
    from ml.sim.world import make_town

    cfg = json.loads((world / "world.json").read_text())["config"]
    town = make_town(cfg["town"], cfg["seed"], world / "truth" / "town")
    radii = {}
    for node, centre in town.junctions_m.items():
        shape = town.junction_shapes_m.get(node)
        extent = (
            float(np.max(np.linalg.norm(shape - np.asarray(centre), axis=1)))
            if shape is not None and len(shape)
            else 8.0
        )
        radii[node] = float(np.clip(extent + GPS_MARGIN_M, MIN_RADIUS_M, 25.0))
    return radii


def load_world(world: Path) -> World:
    nodes_doc = json.loads((world / "truth" / "town" / "nodes.geojson").read_text())
    lonlat = np.array([f["geometry"]["coordinates"] for f in nodes_doc["features"]])
    frame = LocalFrame(float(lonlat[:, 1].mean()), float(lonlat[:, 0].mean()))
    nx, ny = frame.to_local(lonlat[:, 1], lonlat[:, 0])
    radii = _node_radii_m(world)
    nodes = [
        Intersection(
            f["properties"]["node"], float(x), float(y), radii.get(f["properties"]["node"], 8.0)
        )
        for f, x, y in zip(nodes_doc["features"], nx, ny, strict=True)
    ]
    config = AnnotateConfig()
    gps, true_xy, true_h = [], [], []
    for drive in sorted((world / "uploads").glob("drive_*")):
        meta = json.loads((drive / "metadata.json").read_text())
        smoothed = smooth_track(parse_gps((drive / meta["gps_file"]).read_bytes()), config, frame)
        for seg in smoothed.segments:
            t = np.arange(seg.t_start_s, seg.t_end_s, SAMPLE_DT_S)
            gps.append(seg.position_at(t))
        with (world / "truth" / drive.name / "poses.csv").open() as f:
            rows = list(csv.DictReader(f))
        lat = np.array([float(r["lat_deg"]) for r in rows])
        lon = np.array([float(r["lon_deg"]) for r in rows])
        x, y = frame.to_local(lat, lon)
        true_xy.append(np.stack((x, y), axis=1))
        true_h.append(np.array([float(r["heading_rad"]) for r in rows]))
    return World(
        frame, nodes, gps, true_xy, true_h, world / "truth" / "town" / "centreline.geojson"
    )


def connected_truth(world_dir: Path, out: Path) -> Path:
    """Truth centrelines from roads.json: every physical road once, carried to its node centres.

    Two departures from the shipped centreline.geojson, both found here: (1) it keeps one
    line per node pair, which drops a second, parallel road between the same two nodes
    (this town has two: 575 m and 326 m); (2) its SUMO edge shapes stop at the junction
    borders, so no two lines share a vertex, the truth graph is cut at every junction and
    TOPO's along-graph reach from a seed ends at the next junction. Reverse directions of one
    road (midpoints within 20 m) are kept once, as ml.sim.town.centreline_roads intends.
    """
    from ml.sim.world import make_town

    town_dir = world_dir / "truth" / "town"
    cfg_path = world_dir / "world.json"
    cfg = json.loads(cfg_path.read_text())["config"] if cfg_path.exists() else {}
    town = make_town(cfg.get("town", "helsinki"), cfg.get("seed", 0), town_dir)
    roads = json.loads((town_dir / "roads.json").read_text())["roads"]
    kept: list[tuple[frozenset[str], FloatArray]] = []
    feats = []
    for r in roads:
        shape = np.asarray(r["shape_m"], dtype=np.float64)
        mid = shape[len(shape) // 2]
        key = frozenset((r["from_node"], r["to_node"]))
        if any(k == key and float(np.hypot(*(m - mid))) < 20.0 for k, m in kept):
            continue
        kept.append((key, mid))
        a, b = town.junctions_m[r["from_node"]], town.junctions_m[r["to_node"]]
        line = np.vstack((a, shape, b))
        lon, lat = town.to_lonlat(line[:, 0], line[:, 1])
        coords = [[round(float(x), 7), round(float(y), 7)] for x, y in zip(lon, lat, strict=True)]
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords},
                      "properties": {}})  # fmt: skip
    out.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    return out


def score(
    cand: Path, truth: Path, traces: list[FloatArray] | None, frame: LocalFrame
) -> dict[str, float]:
    """mapeval GEO / TOPO, run from its folder as its README says (UTM 35N, Helsinki).

    traces None: the truth is taken as given (already cut to the driven roads).
    """
    from pyproj import Transformer

    utm = Transformer.from_crs("EPSG:4326", "EPSG:32635", always_xy=True)
    with tempfile.TemporaryDirectory() as tmp:
        trips = Path(tmp) / "trips"
        trips.mkdir()
        for i, tr in enumerate(traces or []):
            lat, lon = frame.to_wgs84(tr[::10, 0], tr[::10, 1])
            ux, uy = utm.transform(lon, lat)
            np.savetxt(trips / f"trip_{i}.txt", np.column_stack((ux, uy, np.arange(ux.size))))
        out = Path(tmp) / "r.json"
        cut = ["--traces", str(trips)] if traces else []
        subprocess.run(
            [sys.executable, "evaluate.py", "--gt", str(truth), "--cand", str(cand),
             "--crs", "EPSG:32635", *cut, "--json", str(out)],
            cwd=MAPEVAL, check=True, capture_output=True,
        )  # fmt: skip
        r = json.loads(out.read_text())
    g, t = r["geo"]["one_to_one"], r["topo"]["pooled"]
    return {
        "geo_p": g["precision"], "geo_r": g["recall"], "geo_f1": g["f1"],
        "topo_p": t["precision"], "topo_r": t["recall"], "topo_f1": t["f1"],
        "cand_to_gt_mean_m": r["dist"]["cand_to_gt"]["mean"],
        "cand_to_gt_p95_m": r["dist"]["cand_to_gt"].get("p95", float("nan")),
    }  # fmt: skip


def lane_distance_m(road_map: RoadMap, world: World, min_traversals: int = 1) -> FloatArray:
    """Distance of every 1 m sample of every road segment driven >= min_traversals times to
    the lane the car drove there.

    The truth of a directed segment is the driven lane: the true poses, taken only where their
    heading is within 45 deg of the segment's (so the opposite direction never counts). Not
    roads.json's shapes: those are the middle of all of an edge's lanes, 1.6 m off the lane
    driven on a two-lane one-way road, a floor no map built from this car could beat. Turn
    segments are left out (no truth for junction interiors).
    """
    from scipy.spatial import cKDTree

    pts = np.concatenate(world.true_xy_m)
    heading = np.concatenate(world.true_heading_rad)
    tree = cKDTree(pts)
    out = []
    for r in road_map.roads():
        if road_map.segments[r].n_traversals < min_traversals:
            continue
        d, xy = road_map.samples(r)
        tangent = road_map.segments[r].tangent(d)
        dist, idx = tree.query(xy, k=32)
        agree = (
            np.cos(heading[idx]) * tangent[:, None, 0] + np.sin(heading[idx]) * tangent[:, None, 1]
        ) > np.cos(np.radians(45.0))
        out.append(np.where(agree, dist, np.inf).min(axis=1))
    lane = np.concatenate(out)
    return np.asarray(lane[np.isfinite(lane)], dtype=np.float64)


def driven_truth(src: Path, world: World, out: Path, near_m: float = 6.0) -> Path:
    """The truth lines the car drove: whole roads, >= half their length within near_m of a
    true pose. mapeval's --traces cut works edge by edge with the noisy GPS: at the junctions
    it drops the short pieces into the junction centre, and here cuts the truth graph into 30
    pieces, so TOPO's along-graph reach stops at every junction of the truth but not of the
    candidate. Kept whole, the driven roads stay connected as the town's roads are.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(np.concatenate(world.true_xy_m))
    doc = json.loads(src.read_text())
    kept = []
    for f in doc["features"]:
        lonlat = np.asarray(f["geometry"]["coordinates"], dtype=np.float64)
        x, y = world.frame.to_local(lonlat[:, 1], lonlat[:, 0])
        line = np.stack((x, y), axis=1)
        steps = np.hypot(*np.diff(line, axis=0).T)
        s = np.concatenate(([0.0], np.cumsum(steps)))
        q = np.linspace(0.0, s[-1], max(int(s[-1]), 2))
        pts = np.stack((np.interp(q, s, x), np.interp(q, s, y)), axis=1)
        if np.mean(tree.query(pts)[0] < near_m) >= 0.5:
            kept.append(f)
    out.write_text(json.dumps({"type": "FeatureCollection", "features": kept}))
    return out


def projection_accuracy(
    road_map: RoadMap, world: World, config: MapBuildConfig
) -> dict[str, float]:
    """True poses projected (with heading): |lateral|, and the share on the true segment.

    The true segment of a pose comes from bucketing the true trajectory itself with the same
    nodes; poses outside complete traversals (drive start / end) are not scored.
    """
    proj = MapProjector.build(road_map)
    truth = bucket_tracks(world.true_xy_m, road_map.nodes, config)
    lat_err, hit, hit_road, n_road = [], 0, 0, 0
    total = 0
    missing = 0
    for seg_id, passes in truth.by_segment.items():
        if seg_id not in road_map.segments:
            # Driven, but no complete GPS traversal of it (the GPS track was cut there).
            missing += sum(p.xy_m.shape[0] - 2 for p in passes)
            continue
        for p in passes:
            xy = p.xy_m[1:-1]  # rim crossings are interpolated, not poses
            if xy.shape[0] < 2:
                continue
            heading = np.arctan2(*np.gradient(xy, axis=0)[:, ::-1].T)
            res = proj.project(xy, heading)
            ok = res.valid
            lat_err.append(np.abs(res.lateral_m[ok]))
            same = np.array([proj.seg_ids[k] == seg_id for k in res.segment[ok]], dtype=bool)
            hit += int(same.sum())
            total += xy.shape[0]
            if isinstance(seg_id, RoadId):
                hit_road += int(same.sum())
                n_road += xy.shape[0]
    lat = np.concatenate(lat_err) if lat_err else np.zeros(1)
    return {
        "lat_mean_m": float(lat.mean()),
        "lat_p95_m": float(np.percentile(lat, 95)),
        "seg_rate": hit / max(total, 1),
        "road_seg_rate": hit_road / max(n_road, 1),
        "not_in_map": missing / max(missing + total, 1),
    }


@dataclass
class SimDrive:
    """One simulated drive without a camera: its phone GPS and the SUMO ego truth."""

    started_at_s: float  # Unix seconds of the drive's t = 0 (GPS clock, offset 0)
    sample: Any  # ml.sim.phone_gps.GpsSample, positions in the town frame
    track: Any  # ml.gps.Track of the sample
    ego: Any  # ml.sim.traffic ego trace: .at(t_s) -> x, y, heading, speed (town frame)


def simulate_gps_drives(
    drives: int, minutes: float, seed: int, cache: Path
) -> tuple[LocalFrame, list[Intersection], Any, list[SimDrive]]:
    """The drive world without cameras: SUMO ego traces + the phone GPS model, true nodes.

    Same town, route plan, traffic and GPS noise as simulate_world, but no video is rendered,
    so a world with enough traversals per segment (issue 6 asks >= 3) takes seconds a drive.
    Returns the nodes' frame, the true nodes, the town and the drives.
    """
    from ml.roadmap.planning import PlanConfig, plan_routes, split_plan
    from ml.sim.phone_gps import sample_gps, to_track
    from ml.sim.traffic import run_traffic
    from ml.sim.world import (
        _ROUTE_BUDGET_MPS,
        WorldConfig,
        drive_configs,
        make_town,
        write_town_truth,
    )

    wc = WorldConfig(drives=drives, minutes=minutes, seed=seed)
    town = make_town(wc.town, seed, cache / "truth" / "town")
    assert town.graph is not None
    write_town_truth(town, cache / "truth" / "town")
    plan = plan_routes(
        town.graph,
        PlanConfig(
            budget_m=drives * minutes * 60.0 * _ROUTE_BUDGET_MPS, simulations=200, seed=seed
        ),
    )
    configs, _ = drive_configs(wc)
    lonlat = np.array(
        [town.to_lonlat(*map(np.atleast_1d, town.junctions_m[n])) for n in town.graph.nodes]
    )
    frame = LocalFrame(float(lonlat[:, 1].mean()), float(lonlat[:, 0].mean()))
    nodes = []
    for n in town.graph.nodes:
        lon, lat = town.to_lonlat(*map(np.atleast_1d, town.junctions_m[n]))
        x, y = frame.to_local(lat, lon)
        shape = town.junction_shapes_m.get(n)
        c = np.asarray(town.junctions_m[n])
        r = (
            float(np.max(np.linalg.norm(shape - c, axis=1)))
            if shape is not None and len(shape)
            else 8.0
        )
        nodes.append(
            Intersection(
                n, float(x[0]), float(y[0]), float(np.clip(r + GPS_MARGIN_M, MIN_RADIUS_M, 25.0))
            )
        )
    out = []
    for dc, roads in zip(configs, split_plan(town.graph, plan, drives), strict=True):
        ego, _ = run_traffic(town, roads, dc.duration_s, dc.traffic)
        rng = np.random.default_rng([dc.seed, 2])
        start = dc.started_at.timestamp()
        sample = sample_gps(ego.t_s, ego.x_m, ego.y_m, ego.heading_rad, ego.speed_mps,
                            start, 0.0, dc.gps, rng)  # fmt: skip
        lon, lat = town.to_lonlat(sample.x_m, sample.y_m)
        out.append(SimDrive(start, sample, to_track(sample, lon, lat), ego))
    return frame, nodes, town, out


def gps_world(drives: int, minutes: float, seed: int, cache: Path) -> World:
    """simulate_gps_drives, each drive RTS-smoothed and sampled every SAMPLE_DT_S."""
    frame, nodes, town, sims = simulate_gps_drives(drives, minutes, seed, cache)
    gps, true_xy, true_h = [], [], []
    for sim in sims:
        smoothed = smooth_track(sim.track, AnnotateConfig(), frame)
        for seg in smoothed.segments:
            gps.append(seg.position_at(np.arange(seg.t_start_s, seg.t_end_s, SAMPLE_DT_S)))
        t = np.arange(0.0, sim.ego.t_s[-1], 1.0 / 30.0)
        x, y, heading, _ = sim.ego.at(t)
        tlon, tlat = town.to_lonlat(x, y)
        lx, ly = frame.to_local(tlat, tlon)
        true_xy.append(np.stack((lx, ly), axis=1))
        true_h.append(heading)
    return World(
        frame, nodes, gps, true_xy, true_h, cache / "truth" / "town" / "centreline.geojson"
    )


def cached_gps_world(drives: int, minutes: float, seed: int, cache: Path) -> World:
    """gps_world, pickled in the world folder: the traffic runs take a minute, the map seconds."""
    path = cache / f"gps_world_{drives}x{minutes:g}min_seed{seed}.pkl"
    if path.exists():
        world: World = pickle.loads(path.read_bytes())
        return world
    world = gps_world(drives, minutes, seed, cache)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(world))
    tmp.replace(path)
    return world


def _score_row(
    name: str, road_map: RoadMap, world: World, truths: dict[str, Path], tmp: Path
) -> str:
    """One table row: joins, then GEO / TOPO / distances against each truth."""
    js = join_stats(road_map.segments)
    cand = tmp / "cand.geojson"
    cand.write_text(json.dumps(centreline_geojson(road_map, world.frame, world.nodes)))
    row = f"{name:<22} {js.max_gap_m:7.3f} {js.max_kink_deg:7.2f}"
    for label, truth in truths.items():
        s = score(cand, truth, world.gps_tracks_m if label == "cut" else None, world.frame)
        row += (
            f" | {s['geo_p']:.3f}/{s['geo_r']:.3f}/{s['geo_f1']:.3f}"
            f" {s['topo_p']:.3f}/{s['topo_r']:.3f}/{s['topo_f1']:.3f}"
            f" {s['cand_to_gt_mean_m']:5.2f}/{s['cand_to_gt_p95_m']:5.2f}"
        )
    row += " |"
    for min_traversals in (1, MIN_TRAVERSALS):
        lane = lane_distance_m(road_map, world, min_traversals)
        row += f" {lane.mean():5.2f}/{np.percentile(lane, 95):5.2f}"
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", type=Path, default=None)
    ap.add_argument("--simulate", type=int, default=0, help="drives to simulate into --world")
    ap.add_argument("--gps-only", type=int, default=0, help="drives of a GPS-only world")
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    world_dir = a.world or Path(tempfile.mkdtemp(prefix="map_world_"))
    if a.gps_only:
        world = cached_gps_world(a.gps_only, a.minutes, a.seed, world_dir)
    else:
        if a.simulate:
            from ml.sim.world import WorldConfig, simulate_world

            simulate_world(
                WorldConfig(drives=a.simulate, minutes=a.minutes, seed=a.seed), world_dir
            )
        world = load_world(world_dir)
    config = MapBuildConfig()
    nodes = NodeIndex.build(world.nodes)
    t0 = time.perf_counter()
    buckets = bucket_tracks(world.gps_tracks_m, nodes, config)
    stages = {"initial (paper 2)": fit_initial(buckets, config)}
    stages["refit (paper 3)"] = refit_with_neighbours(stages["initial (paper 2)"], config)
    stages["refit + pinned"] = pin_joins(stages["refit (paper 3)"], config)
    # build_map itself: each pass's slow GPS error estimated and taken off first, roads that
    # retrace better-driven ones left out.
    stages["aligned + pinned"] = build_map(world.gps_tracks_m, nodes, config).segments
    build_s = time.perf_counter() - t0
    km = sum(float(np.sum(np.hypot(*np.diff(t, axis=0).T))) for t in world.gps_tracks_m) / 1e3
    n_tr = np.array([s.n_traversals for s in stages["initial (paper 2)"].values()])
    print(f"world {world_dir}: {len(world.gps_tracks_m)} GPS pieces ({km:.0f} km), "
          f"{len(nodes.nodes)} nodes; all stages built in {build_s:.1f} s")  # fmt: skip
    print(f"segments {n_tr.size}: traversals per segment median {np.median(n_tr):.0f}, "
          f">= 3 for {np.mean(n_tr >= 3):.0%}")  # fmt: skip
    # The oracle: the same pipeline on the true poses, no GPS error. What it misses is the
    # truth's convention (a two-lane one-way road's line is between the lanes; the car
    # drives one), a floor for any map built from this car's traces.
    # Alignment off: true poses have no GPS error to take off (aligned, the lanes and paths
    # they vary by would be read as one: 0.93 / 2.71 m lane on the 2026 world).
    oracle = build_map(
        [t[::3] for t in world.true_xy_m], nodes, replace(config, align_iterations=0)
    )
    print("truths: cut = world centreline, cut by mapeval to the GPS traces (--traces);")
    print("        driven = world centreline roads the true poses drive, whole (driven_truth)")
    print(f"{'stage':<22} {'gap max':>7} {'kink max':>7} |"
          f" {'cut: GEO P/R/F1':<17} {'TOPO P/R/F1':<17} {'->gt m/p95':<11} |"
          f" {'driven: GEO P/R/F1':<17} {'TOPO P/R/F1':<17} {'->gt m/p95':<11} |"
          f" lane m/p95  >=3 m/p95")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        driven = driven_truth(world.centreline, world, tmp / "driven.geojson")
        truths = {"cut": world.centreline, "driven": driven}
        for name, segs in stages.items():
            print(_score_row(name, RoadMap(nodes, segs, config.sample_step_m), world, truths, tmp))
        print(_score_row("oracle (true poses)", oracle, world, truths, tmp))
    print("lane: directed road segments -> the lane driven (true poses, same direction); all"
          f" roads, and those driven >= {MIN_TRAVERSALS} times (issue 6's condition)")  # fmt: skip
    final = RoadMap(nodes, stages["aligned + pinned"], config.sample_step_m)
    pa = projection_accuracy(final, world, config)
    print(
        f"projection of true poses: |lateral| mean {pa['lat_mean_m']:.2f} m, p95 "
        f"{pa['lat_p95_m']:.2f} m; on the true segment {pa['seg_rate']:.1%} "
        f"(roads only {pa['road_seg_rate']:.1%}); poses on segments not in the map "
        f"{pa['not_in_map']:.1%} (not scored)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
