"""The thresholds of ml.roadmap.evidence, measured: which rarely driven roads are real (issue 18).

A road driven once or twice is kept when at least min_off_share of its samples (away from its
ends) lie farther than near_m from every road driven three times or more. This sweeps both
and prints, per setting, how well "kept" agrees with a label that needs no truth map where
the rule is fitted:

- ``chicago``: a rare road of the Chicago map (bench/map_chicago.py --nodes proposed, all
  trips) is *confirmed* when a trip other than its own passes runs along it: within
  ``--support-m`` of at least 80 % of its judged samples, heading the same way. A stray
  trace is alone where it runs; a real road driven by two trips often has a second pass the
  buckets did not count (one that started or ended on it). Roads driven by one trip in all
  are real but unconfirmed, so the label undercounts real roads: its precision is a floor.
- ``world``: the simulated town (bench/map_world.py's GPS-only world, phone GPS error model)
  on proposed nodes; there a rare road is *real* when 80 % of its judged samples lie within
  10 m of the town's true centrelines (tuning on the simulation is allowed: no real truth).

    .venv/bin/python bench/map_chicago.py --nodes proposed --keep-full --out /tmp/chi
    .venv/bin/python bench/map_evidence.py --chicago-map /tmp/chi/full_proposed_rts.pkl \\
        --world /tmp/mw --json bench/results/map_evidence.json

--world is bench/map_world.py's GPS-only world folder (20 drives x 10 min, seed 2026: simulated
there on first use and cached); its map is built here on proposed nodes, without judging.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # map_world, for --world

from ml.roadmap.evidence import EvidenceConfig, judge_rare_roads
from ml.roadmap.graph import RoadId
from ml.roadmap.map import RoadMap

FloatArray = npt.NDArray[np.float64]
NEAR_M = (8.0, 12.0, 16.0, 20.0)
SHARES = tuple(round(float(s), 2) for s in np.arange(0.0, 1.0001, 0.1))
COVER = 0.8  # share of a road's judged samples a supporting trace (or the truth) must cover


def judged_samples(road_map: RoadMap, road: RoadId, config: EvidenceConfig) -> tuple[Any, Any]:
    seg = road_map.segments[road]
    d = np.arange(config.end_m, seg.length_m - config.end_m + 1e-9, config.step_m)
    if d.size == 0:
        d = np.array([seg.length_m / 2])
    return seg.xy_m(d), seg.tangent(d)


def trace_support(
    road_map: RoadMap, roads: list[RoadId], tracks: list[FloatArray], support_m: float
) -> dict[RoadId, int]:
    """Per road, the number of tracks that run along >= COVER of it, the same way."""
    pts, tan, owner = [], [], []
    for i, t in enumerate(tracks):
        xy = t[::3]
        if xy.shape[0] < 3:
            continue
        g = np.gradient(xy, axis=0)
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
        pts.append(xy)
        tan.append(g)
        owner.append(np.full(xy.shape[0], i))
    p, tg, ow = np.concatenate(pts), np.concatenate(tan), np.concatenate(owner)
    tree = cKDTree(p)
    out: dict[RoadId, int] = {}
    cfg = EvidenceConfig()
    for r in roads:
        xy, t = judged_samples(road_map, r, cfg)
        near = tree.query_ball_point(xy, support_m)
        covered: dict[int, int] = {}
        for k, idx in enumerate(near):
            idx = np.asarray(idx, dtype=np.int64)
            same = idx[tg[idx] @ t[k] > 0.7]
            for trk in set(ow[same].tolist()):
                covered[trk] = covered.get(trk, 0) + 1
        out[r] = sum(1 for c in covered.values() if c >= COVER * len(near))
    return out


def truth_real(
    road_map: RoadMap, roads: list[RoadId], truth_xy_m: FloatArray
) -> dict[RoadId, bool]:
    tree = cKDTree(truth_xy_m)
    cfg = EvidenceConfig()
    out = {}
    for r in roads:
        xy, _ = judged_samples(road_map, r, cfg)
        d, _ = tree.query(xy)
        out[r] = bool(np.mean(d < 10.0) >= COVER)
    return out


def sweep(road_map: RoadMap, label: dict[RoadId, bool]) -> list[dict[str, Any]]:
    """Keep-vs-label precision / recall / F1 (by road length) per near_m and min_off_share."""
    rows = []
    for near in NEAR_M:
        ev = judge_rare_roads(road_map.segments, EvidenceConfig(near_m=near, min_off_share=0.0))
        for share in SHARES:
            tp = fp = fn = 0.0
            for e in ev:
                keep = e.reverse_confirmed or not (e.off_share < share)
                real = label[e.road]
                tp += e.length_m * (keep and real)
                fp += e.length_m * (keep and not real)
                fn += e.length_m * (not keep and real)
            p = tp / (tp + fp) if tp + fp else 0.0
            rc = tp / (tp + fn) if tp + fn else 0.0
            f1 = 2 * p * rc / (p + rc) if p + rc else 0.0
            rows.append({"near_m": near, "min_off_share": share, "precision": round(p, 3),
                         "recall": round(rc, 3), "f1": round(f1, 3)})  # fmt: skip
    return rows


def report(name: str, rows: list[dict[str, Any]], n_rare: int, km_rare: float) -> None:
    best = max(rows, key=lambda r: (r["f1"], -r["near_m"]))
    print(f"{name}: {n_rare} rare roads, {km_rare:.1f} km; best F1 {best}")
    for near in NEAR_M:
        cells = " ".join(
            f"{r['min_off_share']:.1f}:{r['f1']:.2f}" for r in rows if r["near_m"] == near
        )
        print(f"  near {near:4.0f} m  share:F1  {cells}")


def rare_roads(road_map: RoadMap) -> list[RoadId]:
    return [e.road for e in judge_rare_roads(road_map.segments, EvidenceConfig())]


def world_map(folder: Path) -> tuple[RoadMap, FloatArray]:
    """The GPS-only drive world's map on proposed nodes, unjudged, and its true centrelines
    as points every 2 m (local frame)."""
    import map_world  # type: ignore[import-not-found]

    from ml.roadmap.align import build_map
    from ml.roadmap.fit import MapBuildConfig
    from ml.roadmap.graph import NodeIndex
    from ml.roadmap.proposals import propose_nodes

    world = map_world.cached_gps_world(20, 10.0, 2026, folder)
    nodes = NodeIndex.build(propose_nodes(world.gps_tracks_m))
    config = MapBuildConfig(evidence=EvidenceConfig(min_off_share=0.0))
    road_map = build_map(world.gps_tracks_m, nodes, config)
    pts = []
    for f in json.loads(world.centreline.read_text())["features"]:
        c = np.asarray(f["geometry"]["coordinates"], dtype=np.float64)
        x, y = world.frame.to_local(c[:, 1], c[:, 0])
        xy = np.stack((x, y), axis=1)
        s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))))
        q = np.arange(0.0, s[-1] + 1e-9, 2.0)
        pts.append(np.stack([np.interp(q, s, xy[:, k]) for k in range(2)], axis=1))
    return road_map, np.concatenate(pts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chicago-map", type=Path, help="pickle of (RoadMap, tracks) unfiltered")
    ap.add_argument("--world-map", type=Path, help="pickle of (RoadMap, truth points (N, 2))")
    ap.add_argument("--world", type=Path, help="bench/map_world.py GPS-only world folder")
    ap.add_argument("--support-m", type=float, default=8.0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    out: dict[str, Any] = {}
    if a.chicago_map:
        road_map, tracks = pickle.loads(a.chicago_map.read_bytes())
        roads = rare_roads(road_map)
        support = trace_support(road_map, roads, tracks, a.support_m)
        label = {r: support[r] > road_map.segments[r].n_traversals for r in roads}
        km = sum(road_map.segments[r].length_m for r in roads) / 1000
        rows = sweep(road_map, label)
        report("chicago (confirmed by another trip)", rows, len(roads), km)
        out["chicago"] = {"rare_roads": len(roads), "rare_km": round(km, 2),
                          "confirmed": sum(label.values()), "sweep": rows}  # fmt: skip
    if a.world and not a.world_map:
        a.world_map = a.world / "evidence_map.pkl"
        a.world_map.write_bytes(pickle.dumps(world_map(a.world)))
    if a.world_map:
        road_map, truth_xy = pickle.loads(a.world_map.read_bytes())
        roads = rare_roads(road_map)
        label = truth_real(road_map, roads, truth_xy)
        km = sum(road_map.segments[r].length_m for r in roads) / 1000
        rows = sweep(road_map, label)
        report("world (true centrelines)", rows, len(roads), km)
        out["world"] = {"rare_roads": len(roads), "rare_km": round(km, 2),
                        "real": sum(label.values()), "sweep": rows}  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
