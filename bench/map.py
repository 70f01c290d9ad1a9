"""Map build and crop speed (issue 6): build time from 350 km of traces, time per ego crop.

    .venv/bin/python bench/map.py [--km 350] [--sim-km 350] [--cache DIR] [--out DIR]

Targets: build_map on 350 km of traces (the paper's dataset size) <= 60 s on 2 cores; one ego
crop (128 x 128, 1 px = 1 m) <= 1 ms. Numpy's thread pools are limited to 2 threads (set
before numpy is imported) and, where the OS allows, the process is pinned to 2 CPUs.

Traces are the drive world's GPS (bench/map_world.py's gps_world: SUMO ego traces through the
phone GPS model and the annotation smoother, sampled every 0.1 s, the world's true nodes), made
once and cached under --cache. With --sim-km below --km, the simulated traces are repeated
with fresh noise (a per-trace offset of sigma 1 m plus 0.2 m white noise per sample) until
--km is reached, and the output says so.

Also writes the three map PNGs (map over traces, a join close-up, a route with its crops) and
the map version document into --out. Prints figures; never asserts on time.
"""

from __future__ import annotations

import os

# Before numpy is imported: its BLAS pools size themselves once, at import.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "2"

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(REPO_ROOT / "bench"))

from ml.geo import LocalFrame  # noqa: E402
from ml.roadmap.align import build_map  # noqa: E402
from ml.roadmap.fit import MapBuildConfig  # noqa: E402
from ml.roadmap.graph import Intersection, NodeIndex  # noqa: E402
from ml.roadmap.map import RoadMap  # noqa: E402
from ml.roadmap.mapjson import map_json_bytes, road_map_to_json  # noqa: E402
from ml.roadmap.plots import (  # noqa: E402
    busiest_node,
    plot_join_closeup,
    plot_map_over_traces,
    plot_route_crops,
)
from ml.roadmap.project import MapProjector  # noqa: E402
from ml.roadmap.raster import area_raster, ego_crop, ego_crops, route_layer  # noqa: E402
from ml.roadmap.routing import NoRouteError, Route, plan_route  # noqa: E402

FloatArray = npt.NDArray[np.float64]
KM_PER_DRIVE = 4.2  # a 10 min drive of the drive world covers ~4.2 km (measured)
BUILD_TARGET_S = 60.0
CROP_TARGET_S = 1e-3


def _pin_two_cpus() -> str:
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, cpus[:2])
        return f"pinned to CPUs {cpus[:2]} of {len(cpus)}"
    except (AttributeError, OSError):
        return "not pinned (no sched_setaffinity)"


def _km(tracks: list[FloatArray]) -> float:
    return sum(float(np.sum(np.hypot(*np.diff(t, axis=0).T))) for t in tracks) / 1000.0


def simulated_traces(
    sim_km: float, seed: int, cache: Path
) -> tuple[list[FloatArray], list[Intersection], LocalFrame, float]:
    """(GPS traces, true nodes, frame, seconds spent simulating: 0 when cached)."""
    drives = max(math.ceil(sim_km / KM_PER_DRIVE), 1)
    path = cache / f"traces_{drives}x10min_seed{seed}.npz"
    meta = path.with_suffix(".json")
    if path.exists() and meta.exists():
        with np.load(path) as z:
            tracks = [z[k] for k in sorted(z.files, key=lambda k: int(k[1:]))]
        doc = json.loads(meta.read_text())
        nodes = [Intersection(**n) for n in doc["nodes"]]
        return tracks, nodes, LocalFrame(*doc["origin"]), 0.0
    from map_world import gps_world

    t0 = time.perf_counter()
    world = gps_world(drives, 10.0, seed, cache / f"world_{drives}_{seed}")
    sim_s = time.perf_counter() - t0
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **{f"t{i}": t for i, t in enumerate(world.gps_tracks_m)})
    os.replace(tmp, path)
    nodes_doc = [
        {"node_id": n.node_id, "x_m": n.x_m, "y_m": n.y_m, "radius_m": n.radius_m}
        for n in world.nodes
    ]
    origin = [world.frame.origin_lat_deg, world.frame.origin_lon_deg]
    meta.write_text(json.dumps({"nodes": nodes_doc, "origin": origin}))
    return world.gps_tracks_m, world.nodes, world.frame, sim_s


def repeat_with_noise(tracks: list[FloatArray], km: float, seed: int) -> list[FloatArray]:
    """The tracks, then noisy copies of them, until km of traces."""
    out, total = list(tracks), _km(tracks)
    rng = np.random.default_rng(seed)
    i = 0
    while total < km - 1e-6:
        t = tracks[i % len(tracks)]
        copy = t + rng.normal(0.0, 1.0, 2) + rng.normal(0.0, 0.2, t.shape)
        out.append(copy)
        total += _km([copy])
        i += 1
    return out


def crop_poses(road_map: RoadMap, n: int, seed: int) -> FloatArray:
    """n poses (x, y, heading) on random road samples, heading along the road."""
    rng = np.random.default_rng(seed)
    roads = road_map.roads()
    poses = np.empty((n, 3))
    for i in range(n):
        seg = road_map.segments[roads[int(rng.integers(len(roads)))]]
        d = float(rng.uniform(0.0, seg.length_m))
        t = seg.tangent(d)
        poses[i] = (*seg.xy_m(d), math.atan2(t[1], t[0]))
    return poses


def longest_route(road_map: RoadMap) -> Route:
    """A long route from the middle of the first road: the figure shows several turns."""
    proj = MapProjector.build(road_map)
    start = road_map.roads()[0]
    seg = road_map.segments[start]
    t = seg.tangent(seg.length_m / 2)
    xy = seg.xy_m(seg.length_m / 2)
    best: Route | None = None
    for node in road_map.nodes.ids():
        try:
            r = plan_route(
                road_map, proj, (float(xy[0]), float(xy[1])), math.atan2(t[1], t[0]), node
            )
        except NoRouteError:
            continue
        if best is None or r.length_m > best.length_m:
            best = r
    assert best is not None, "no route from the first road"
    return best


def time_crops(road_map: RoadMap, n: int, seed: int, out: Path) -> None:
    t0 = time.perf_counter()
    area = area_raster(road_map)
    area_s = time.perf_counter() - t0
    route = longest_route(road_map)
    t0 = time.perf_counter()
    layer = route_layer(area, road_map, route.segments)
    route_s = time.perf_counter() - t0
    print(
        f"area raster {area.width_px} x {area.height_px} px (1 px = 1 m): "
        f"{area_s * 1e3:.0f} ms all roads, {route_s * 1e3:.0f} ms route layer "
        f"({len(route.segments)} segments, {route.length_m:.0f} m)"
    )
    poses = crop_poses(road_map, n, seed)
    for name, lay in (("all roads", area), ("route", layer)):
        ego_crop(lay, tuple(poses[0, :2]), float(poses[0, 2]))  # warm up
        per = np.empty(n)
        for i, (x, y, h) in enumerate(poses):
            t0 = time.perf_counter()
            ego_crop(lay, (x, y), h, 128)
            per[i] = time.perf_counter() - t0
        med = float(np.median(per))
        print(
            f"crop 128 x 128 ({name:9}): median {med * 1e6:6.1f} us, p95 "
            f"{np.percentile(per, 95) * 1e6:6.1f} us over {n} crops; "
            f"{med / CROP_TARGET_S:.3f} x the 1 ms target"
        )
    # Chunks of 50 poses, median chunk: a mean over one long run also counts every time the
    # OS ran something else (the lone crops above are medians for the same reason).
    chunk = 50
    per_chunk, cpu_chunk = [], []
    for k in range(0, n - chunk + 1, chunk):
        t0, c0 = time.perf_counter(), time.process_time()
        both = ego_crops([area, layer], poses[k : k + chunk], 128)
        per_chunk.append((time.perf_counter() - t0) / chunk)
        cpu_chunk.append((time.process_time() - c0) / chunk)
    print(
        f"ego_crops, both layers, {chunk} poses a call -> {both.shape}: median "
        f"{np.median(per_chunk) * 1e6:.1f} us wall a pose, "
        f"{np.mean(cpu_chunk) * 1e6:.1f} us CPU a pose"
    )
    plot_route_crops(road_map, route, out / "route_crops.png", layers=(area, layer))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--km", type=float, default=350.0, help="km of traces to build from")
    ap.add_argument("--sim-km", type=float, default=350.0, help="km to simulate (<= --km)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--crops", type=int, default=2000)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/navloc_bench_map"))
    ap.add_argument("--out", type=Path, default=Path("/tmp/navloc_bench_map/out"))
    a = ap.parse_args()
    pinned = _pin_two_cpus()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    # Timings on a shared machine are only as good as its idle share: say how busy it was.
    print(f"threads: OMP/OPENBLAS/MKL_NUM_THREADS=2, {pinned}; load average {load:.1f}")
    sim_km = min(a.sim_km, a.km)
    sim, nodes, frame, sim_s = simulated_traces(sim_km, a.seed, a.cache)
    how = f"simulated in {sim_s:.0f} s" if sim_s else "cached"
    print(f"drive world: {_km(sim):.1f} km of GPS traces in {len(sim)} pieces ({how}), "
          f"{len(nodes)} true nodes")  # fmt: skip
    tracks = repeat_with_noise(sim, a.km, a.seed) if _km(sim) < a.km - 1e-6 else sim
    km = _km(tracks)
    if len(tracks) > len(sim):
        print(f"repeated with fresh noise (offset sigma 1 m, 0.2 m per sample) to {km:.1f} km, "
              f"{len(tracks)} traces")  # fmt: skip
    n_pts = sum(t.shape[0] for t in tracks)
    t0, c0 = time.perf_counter(), time.process_time()
    road_map = build_map(tracks, NodeIndex.build(nodes), MapBuildConfig())
    build_s, build_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    road_km = sum(road_map.segments[r].length_m for r in road_map.roads()) / 1000
    n_tr = [s.n_traversals for s in road_map.segments.values()]
    print(
        f"build_map: {km:.1f} km ({n_pts} samples) -> {len(road_map.roads())} roads "
        f"({road_km:.1f} km), {len(road_map.turns())} turns, median {np.median(n_tr):.0f} "
        f"traversals a segment"
    )
    print(
        f"build_map: {build_s:.1f} s wall, {build_s / km * 100:.2f} s per 100 km; "
        f"{build_s / BUILD_TARGET_S:.3f} x the 60 s target"
    )
    # CPU seconds of the process (all threads) do not grow when other processes share the
    # cores: on an idle 2-core machine the wall time lies between CPU / 2 and CPU.
    print(f"build_map: {build_cpu_s:.1f} s CPU (process, all threads)")
    a.out.mkdir(parents=True, exist_ok=True)
    doc_bytes = map_json_bytes(road_map_to_json(road_map, frame, {"bench": "map", "km": km}))
    (a.out / "map.json").write_bytes(doc_bytes)
    print(f"map document: {len(doc_bytes) / 1e6:.2f} MB")
    time_crops(road_map, a.crops, a.seed, a.out)
    # Every 5th sample (0.5 s) is plenty to show the traces and keeps the PNG small.
    thin = [t[::5] for t in tracks[: len(sim)]]
    plot_map_over_traces(road_map, thin, a.out / "map_over_traces.png")
    node = busiest_node(road_map)
    plot_join_closeup(road_map, a.out / "join_closeup.png", node, traces=thin)
    print(f"PNGs in {a.out}: map_over_traces.png, join_closeup.png (node {node}), "
          "route_crops.png")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
