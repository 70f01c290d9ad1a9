"""Labels refined against the map (ml.roadmap.refine) vs GPS-only labels, on the drive world.

    .venv/bin/python bench/annotate_refine.py --drives 20 --minutes 10 --seed 2026 --dir /tmp/ar

The GPS-only drive world of bench/map_world.py (SUMO ego traces, phone GPS: Gauss-Markov
error sigma 4 m per axis, tau 30 s, multipath jumps, dropouts; Doppler speed and bearing):
every drive is labelled at 10 frames/s on its own frame (ml.annotate.annotate_track), the map
is built from all drives on the true nodes (the paper's admin-given discs) or on the nodes
proposed from the tracks, exactly as the map.build job does (sampled_passes -> clip_passes
-> build_map_aligned -> drive_corrections), and each drive's labels are refined.

Printed per label set: raw fix error RMS, label position RMS and its ratio to raw (issue 5:
<= 0.6), median heading error, ADE of the 7 s future vs the true future, MAE of the 7
per-second speeds, and the share of frames refined. Figures are over all drives' frames.
Measured (seeds 2026 / 7 / 11): ratio 0.66 / 0.61 / 0.65 GPS only -> 0.51 / 0.46 / 0.46
refined on proposed nodes, 0.55 / 0.52 / 0.46 on the true nodes; heading and futures are
unchanged by design (ml/roadmap/refine.py).
"""

from __future__ import annotations

import argparse
import pickle
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.map_world import SAMPLE_DT_S, SimDrive, simulate_gps_drives
from ml.annotate import AnnotateConfig, annotate_track
from ml.geo import LocalFrame, angle_diff_rad, world_to_ego
from ml.roadmap.align import build_map_aligned
from ml.roadmap.fit import MapBuildConfig
from ml.roadmap.graph import NodeIndex
from ml.roadmap.proposals import ProposalConfig, propose_nodes
from ml.roadmap.refine import (
    clip_passes,
    drive_corrections,
    refine_labels,
    sampled_passes,
)
from ml.trajectory import TRAJ_STEPS, traj_to_speed_steering

LABEL_HZ = 10.0
TARGET_RATIO = 0.6


def cached_drives(drives: int, minutes: float, seed: int, cache: Path) -> tuple:
    path = cache / f"refine_{drives}x{minutes:g}min_seed{seed}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())  # type: ignore[no-any-return]
    world = simulate_gps_drives(drives, minutes, seed, cache)
    path.write_bytes(pickle.dumps(world))
    return world


def truth_in(sim: SimDrive, town: object, frame: LocalFrame, t_gps_s: np.ndarray) -> tuple:
    """True x, y, heading (in `frame`) and speed at GPS-clock times."""
    x, y, h, v = sim.ego.at(t_gps_s - sim.started_at_s)
    lon, lat = town.to_lonlat(x, y)  # type: ignore[attr-defined]
    lx, ly = frame.to_local(lat, lon)
    return lx, ly, h, v


def score(sims: list[SimDrive], town: object, labels: list[dict], frames: list[LocalFrame]) -> dict:
    raw, pos, head, ade, spd7, refined, total = [], [], [], [], [], 0, 0
    for sim, lab, frame in zip(sims, labels, frames, strict=True):
        fx, fy = frame.to_local(sim.track.lat_deg, sim.track.lon_deg)
        tx, ty, _, _ = truth_in(sim, town, frame, sim.track.t_s)
        raw.append(np.hypot(fx - tx, fy - ty))
        ok = lab["state_valid"]
        x, y, h, v = truth_in(sim, town, frame, lab["t_s"][ok])
        pos.append(np.hypot(lab["x_m"][ok] - x, lab["y_m"][ok] - y))
        head.append(np.degrees(np.abs(angle_diff_rad(lab["heading_rad"][ok], h)))[v > 1.0])
        fut = lab["future_valid"] & (lab["t_s"] - sim.started_at_s + TRAJ_STEPS <= sim.ego.t_s[-1])
        t0 = lab["t_s"][fut]
        x0, y0, h0, _ = truth_in(sim, town, frame, t0)
        steps = np.arange(1, TRAJ_STEPS + 1, dtype=np.float64)
        fxs, fys, _, _ = truth_in(sim, town, frame, (t0[:, None] + steps).ravel())
        fwd, left = world_to_ego(
            fxs.reshape(-1, TRAJ_STEPS), fys.reshape(-1, TRAJ_STEPS),
            x0[:, None], y0[:, None], h0[:, None],
        )  # fmt: skip
        true_fut = np.stack((fwd, left), axis=-1)
        ade.append(np.linalg.norm(lab["future_xy_m"][fut] - true_fut, axis=-1).mean(axis=1))
        spd7.append(np.abs(lab["future_speed_mps"][fut] - traj_to_speed_steering(true_fut)[0]))
        refined += int(lab.get("map_refined", np.zeros(0, bool)).sum())
        total += int(ok.sum())
    rms = lambda e: float(np.sqrt(np.mean(np.concatenate(e) ** 2)))  # noqa: E731
    return {
        "raw_rms_m": rms(raw),
        "pos_rms_m": rms(pos),
        "ratio": rms(pos) / rms(raw),
        "heading_med_deg": float(np.median(np.concatenate(head))),
        "ade_m": float(np.mean(np.concatenate(ade))),
        "speed7_mae_mps": float(np.mean(np.concatenate(spd7))),
        "refined": refined / max(total, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=20)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--dir", type=Path, default=Path("var/bench/annotate_refine"))
    args = ap.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    area_frame, true_nodes, town, sims = cached_drives(
        args.drives, args.minutes, args.seed, args.dir
    )
    config = AnnotateConfig()
    labels, frames = [], []
    for sim in sims:
        frame = LocalFrame.for_track(sim.track)  # each drive's own frame, as the job labels
        t = np.arange(sim.track.t_s[0], sim.track.t_s[-1], 1.0 / LABEL_HZ)
        labels.append(annotate_track(sim.track, t, config, frame)[0])
        frames.append(frame)
    passes = [sampled_passes(sim.track, area_frame, SAMPLE_DT_S, config) for sim in sims]
    owners = [str(i) for i, p in enumerate(passes) for _ in p]
    flat = [q for p in passes for q in p]
    all_xy = np.concatenate([xy for _, xy in flat])
    box = (*all_xy.min(axis=0), *all_xy.max(axis=0))
    pieces = clip_passes(flat, box)  # the area is the drives' box: nothing is cut off
    rows = [("GPS only", score(sims, town, labels, frames))]
    tracks = [xy for _, xy in pieces]
    node_sets = {
        "true nodes": true_nodes,
        "proposed nodes": propose_nodes(tracks, ProposalConfig()),
    }
    for name, nodes in node_sets.items():
        started = time.perf_counter()
        _, aligned = build_map_aligned(tracks, NodeIndex.build(nodes), MapBuildConfig())
        corr = drive_corrections(owners, [t for t, _ in pieces], tracks, aligned)
        refined = [
            refine_labels(lab, frame, corr[str(i)], area_frame) if str(i) in corr else lab
            for i, (lab, frame) in enumerate(zip(labels, frames, strict=True))
        ]
        row = score(sims, town, refined, frames)
        row["build_s"] = time.perf_counter() - started
        rows.append((f"refined, {name}", row))
    print(
        f"{args.drives} drives x {args.minutes:g} min, seed {args.seed}, labels at {LABEL_HZ:g} Hz"
    )
    print(f"{'labels':<26} raw m  pos m  ratio  hdg° med  ADE m  spd7 MAE  refined")
    for name, r in rows:
        print(
            f"{name:<26} {r['raw_rms_m']:5.2f}  {r['pos_rms_m']:5.2f}  {r['ratio']:5.2f}"
            f"  {r['heading_med_deg']:8.2f}  {r['ade_m']:5.2f}  {r['speed7_mae_mps']:8.3f}"
            f"  {100 * r['refined']:6.1f}%"
        )
    best = min(r["ratio"] for _, r in rows[1:])
    verdict = "PASS" if best <= TARGET_RATIO else "MISS"
    print(f"{verdict}: refined ratio {best:.2f} (<= {TARGET_RATIO})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
