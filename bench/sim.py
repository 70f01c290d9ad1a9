"""Render + encode throughput of the drive world (issue 3 target: >= 30 fps at 320x180).

    python bench/sim.py [--seconds 20] [--png-dir DIR]

Prints, per resolution, the render-only fps, the encode-only fps and the end-to-end fps of a
whole drive (SUMO + render + H.264 + GPS), on whatever CPU this runs. With --png-dir it also
writes a contact sheet of one drive and a top-down map of the town and its routes. With
--learnability it simulates a small world (10 x 2 min at 160x90) and prints the 1-NN
localization hit rates (within 25 m) against chance, and with a truck placed ahead.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from ml.roadmap.planning import PlanConfig, plan_routes, split_plan
from ml.sim.drive import DriveConfig, simulate_drive
from ml.sim.learnability import knn_report, occlusion_ablation
from ml.sim.render import CameraConfig
from ml.sim.town import Town, load_town
from ml.sim.traffic import TrafficConfig
from ml.sim.world import WorldConfig, simulate_world


def bench_resolution(
    town: Town, roads: list[int], width: int, height: int, seconds: float, out: Path
) -> None:
    config = DriveConfig(
        index=0,
        seed=1,
        duration_s=seconds,
        hour=15.0,
        overcast=0.3,
        fog_density_per_m=0.002,
        traffic=TrafficConfig(density_veh_per_km=3.0, seed=1),
        camera=CameraConfig(width_px=width, height_px=height),
    )
    t0 = time.perf_counter()
    result = simulate_drive(town, roads, config, out / "up", out / "truth")
    wall = time.perf_counter() - t0
    n = result.frame_count
    print(
        f"{width}x{height}: {n} frames; render {n / result.render_s:.0f} fps, "
        f"encode {n / result.encode_s:.0f} fps (own thread), "
        f"whole drive {n / wall:.0f} fps = {wall / result.duration_s:.2f} s wall per s of video"
    )


def contact_sheet(video: Path, png: Path, count: int = 12) -> None:
    import av
    import cv2

    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    pick = [frames[i] for i in np.linspace(0, len(frames) - 1, count).astype(int)]
    rows = [np.concatenate(pick[i : i + 4], axis=1) for i in range(0, count, 4)]
    cv2.imwrite(str(png), np.concatenate(rows, axis=0)[:, :, ::-1])


def top_down(town: Town, roads: list[list[int]], png: Path, px_per_m: float = 1.0) -> None:
    import cv2

    xy = np.array(list(town.junctions_m.values()))
    lo = xy.min(axis=0) - 100
    size = ((xy.max(axis=0) + 100 - lo) * px_per_m).astype(int)
    img = np.full((size[1], size[0], 3), 245, np.uint8)

    def px(p: np.ndarray) -> np.ndarray:
        q = (p - lo) * px_per_m
        return np.stack([q[:, 0], size[1] - q[:, 1]], axis=1).astype(np.int32)

    for b in town.buildings:
        cv2.fillPoly(img, [px(b.footprint_m)], (170, 170, 190))
    for r in town.roads:
        cv2.polylines(img, [px(r.shape_m)], False, (80, 80, 80), 3)
    colours = [(40, 40, 220), (40, 160, 40), (220, 90, 30), (160, 40, 160)]
    for k, drive in enumerate(roads[:4]):
        for rid in drive:
            cv2.polylines(img, [px(town.roads[rid].shape_m)], False, colours[k], 1)
    for node in town.intersections:
        cv2.circle(
            img, tuple(int(v) for v in px(np.array([town.junctions_m[node]]))[0]), 5, (0, 0, 0), -1
        )
    cv2.imwrite(str(png), img)


def learnability(drives: int, minutes: float, world_dir: Path | None) -> None:
    """1-NN localization of test-drive frames among training-drive frames (issue 3 Show),
    then the occlusion ablation: the same test poses with a truck 5, 9 or 15 m ahead."""
    config = WorldConfig(
        drives=drives,
        minutes=minutes,
        seed=5,
        width_px=160,
        height_px=90,
        plan_simulations=200,
        test_share=0.2,
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = world_dir if world_dir is not None else Path(tmp)
        t0 = time.perf_counter()
        town = load_town()
        simulate_world(config, out, town=town)  # idempotent: a kept world_dir is reused
        sim_s = time.perf_counter() - t0
        report = knn_report(out)
        for ahead_m in (5.0, 9.0, 15.0):
            ablation = occlusion_ablation(out, town, truck_ahead_m=ahead_m)
            report[f"knn_hit_rate_truck_{ahead_m:.0f}m"] = ablation["knn_hit_rate_truck"]
            report["knn_hit_rate_clear_rendered"] = ablation["knn_hit_rate_clear"]
    print(f"learnability ({drives} drives x {minutes} min at 160x90, simulated in {sim_s:.0f} s):")
    for key, value in report.items():
        print(f"  {key}: {value:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--png-dir", type=Path, default=None)
    parser.add_argument("--learnability", action="store_true", help="also run the kNN check")
    parser.add_argument("--no-speed", action="store_true", help="skip the fps benchmark")
    parser.add_argument("--knn-drives", type=int, default=10)
    parser.add_argument("--knn-minutes", type=float, default=2.0)
    parser.add_argument("--knn-dir", type=Path, default=None, help="keep (and reuse) the world")
    args = parser.parse_args()
    if args.learnability:
        learnability(args.knn_drives, args.knn_minutes, args.knn_dir)
    if args.no_speed:
        return
    town = load_town()
    assert town.graph is not None
    plan = plan_routes(town.graph, PlanConfig(budget_m=20_000, simulations=100, seed=0))
    routes = split_plan(town.graph, plan, 4)
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in ((320, 180), (640, 360)):
            bench_resolution(town, routes[0], w, h, args.seconds, Path(tmp) / f"{w}")
        if args.png_dir is not None:
            args.png_dir.mkdir(parents=True, exist_ok=True)
            contact_sheet(
                Path(tmp) / "320" / "up" / "video.mp4", args.png_dir / "contact_sheet.png"
            )
            top_down(town, routes, args.png_dir / "town_top_down.png")
            print(f"PNGs in {args.png_dir}")


if __name__ == "__main__":
    main()
