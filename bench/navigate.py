"""Table 2 and the direction-accuracy figure on the benchmark world (issue 16, Show).

    nohup nice .venv/bin/python bench/navigate.py --budget-min 8 > var/navigate.log 2>&1 &
    .venv/bin/python bench/navigate.py --device cuda --budget-min 20   # the day a GPU is lent

Every trained method gets the same wall-clock budget (`--budget-min`, the trainer's budget_s)
on the same train drives and is scored on the same test drives of the prepared manifest
(ml.sim.prepared); writes bench/results/navigate.json and the plots under
bench/results/navigate/. Resumable per method: each run lives in `--work/<name>/` (checkpoint,
config, eval/metrics.json); rerunning resumes an interrupted training from its checkpoint and
skips what is already scored.

Methods: pilotnet7, hecker7, ours_nomap, ours_multimodal and ours_true_location are trained;
ours is the ours_true_location net tested on crops centred on a localizer's estimates (the
"predicted location" setting: trained on the labels' poses, run on what the car would have at
drive time), once bench/localize.py's ours2 run is finished (or one given by --localizer):
its per-frame output is decoded and projected + smoothed on the map (the localizer's ours3) for
every test frame. Without one, ours is the true-location row and the JSON says so.
constant_velocity is "constant speed, straight ahead" from the labelled current speed.

The budget is wall time, so on a shared machine a method trained while the load was high gets
fewer steps: each row records the steps it reached. One torch thread by default (two OpenMP
threads spin against each other and the rest of the load on 2 shared cores).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ml.data.navigate import LocationEstimates, write_estimates
from ml.data.record import DriveRecord, read_manifest
from ml.evaluate.navigate_run import (
    METRICS,
    PREDICTIONS,
    evaluate_constant_velocity,
    evaluate_navigator,
)
from ml.evaluate.navigation import ego_to_local
from ml.evaluate.navigation_plots import (
    pick_examples,
    plot_direction_accuracy,
    plot_mae_vs_horizon,
    plot_trajectories,
)
from ml.tasks.navigator import load_map
from ml.train import CHECKPOINT, CONFIG, TrainConfig, train

ROOT = Path(__file__).resolve().parents[1]
TRAINED = {
    "ours_true_location": "ours",
    "pilotnet7": "pilotnet7",
    "hecker7": "hecker7",
    "ours_nomap": "ours_nomap",
    "ours_multimodal": "ours_multimodal",
}
ORDER = (
    "ours",
    "pilotnet7",
    "hecker7",
    "ours_nomap",
    "ours_true_location",
    "ours_multimodal",
    "constant_velocity",
)
# The paper's Table 2 (its own data: 19 h of real driving, 30 fps), for the note beside ours.
PAPER_TABLE2 = {
    "pilotnet7": {
        "speed_mae_mps": [1.9, 1.91, 1.99, 1.94, 1.96, 1.95, 2.33],
        "steer_mae_deg": [1.01, 1.61, 2.09, 2.65, 3.14, 3.9, 5.48],
    },
    "hecker7": {
        "speed_mae_mps": [1.76, 1.7, 1.68, 1.68, 1.69, 1.72, 1.76],
        "steer_mae_deg": [0.91, 1.32, 1.74, 2.05, 2.39, 2.95, 4.3],
    },
    "ours": {
        "speed_mae_mps": [0.94, 0.92, 0.91, 0.92, 0.94, 0.98, 1.03],
        "steer_mae_deg": [0.84, 1.26, 1.68, 2.0, 2.36, 2.91, 4.24],
    },
}

log = logging.getLogger("bench.navigate")


def _train(name: str, args: argparse.Namespace) -> Path:
    run: Path = args.work / name
    options: dict[str, str | int | float | bool] = {
        "method": TRAINED[name],
        "manifest": str(args.manifest),
        "frame_stride": args.train_stride,
    }
    if name == "ours_multimodal":
        options["modes"] = args.modes
    config = TrainConfig(
        task="navigator",
        task_options=options,
        steps=args.max_steps,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        log_every=50,
        num_workers=args.workers,
        device=args.device,
        budget_s=60.0 * args.budget_min,
    )
    ckpt = run / CHECKPOINT
    if ckpt.exists():
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        done = state["step"] >= config.steps or state.get("train_s", 0.0) >= config.budget_s
        if done:
            log.info("%s: trained (step %d), skipping", name, state["step"])
            return run
    log.info("%s: training for %.1f min", name, args.budget_min)
    train(config, run)
    return run


def find_localizer(root: Path) -> Path | None:
    """bench/localize.py's ours2 run once it is finished (its row is in the results, so the
    checkpoint is the final one, not one mid-training), else None."""
    results, run = root / "bench/results/localize.json", root / "var/localize/ours2"
    try:
        rows = json.loads(results.read_text()).get("methods", {})
    except (OSError, ValueError):
        return None
    done = "ours2" in rows and (run / CHECKPOINT).is_file() and (run / CONFIG).is_file()
    return run if done else None


def write_localizer_estimates(
    localizer_dir: Path, records: list[DriveRecord], out_dir: Path, batch: int = 64
) -> Path:
    """The localizer's ours3 pose (decode + map projection + causal smoothing) for every
    frame of every record, as ml.data.navigate estimates files."""
    from ml.postprocess import Estimates, decode_frames, project_and_smooth
    from ml.tasks.localizer import load_localizer, predict

    model, task, grid = load_localizer(localizer_dir)
    radius = float(task.dot_radius_px)
    for record in records:
        if (out_dir / f"{record.drive_id}.npz").is_file():
            continue
        store = record.frames()
        t_s = np.asarray(record.labels()["t_s"], dtype=np.float64)
        parts = []
        for start in range(0, len(store), batch):
            rgb = np.stack([store[i][0] for i in range(start, min(start + batch, len(store)))])
            probs = predict(model, rgb)
            parts.append(decode_frames(probs[:, 0], probs[:, 1], grid, radius))
        raw = Estimates(
            np.concatenate([p.xy_m for p in parts]),
            np.concatenate([p.heading_rad for p in parts]),
            np.concatenate([p.valid for p in parts]),
            np.concatenate([p.heading_valid for p in parts]),
        )
        est = project_and_smooth(t_s, raw, task.road_map)
        write_estimates(
            out_dir,
            record.drive_id,
            LocationEstimates(
                est.xy_m[:, 0].astype(np.float64),
                est.xy_m[:, 1].astype(np.float64),
                est.heading_rad.astype(np.float64),
                est.valid & est.heading_valid,
            ),
        )
        log.info("estimates of %s: %d of %d frames", record.drive_id, est.valid.sum(), len(store))
    return out_dir


def _evaluate(name: str, run: Path, args: argparse.Namespace, **kw: Any) -> dict[str, Any]:
    out = args.work / name / "eval"
    if (out / METRICS).is_file() and not args.rescore:
        data: dict[str, Any] = json.loads((out / METRICS).read_text())
        return data
    log.info("%s: scoring", name)
    return evaluate_navigator(
        run, None, out, frame_stride=args.test_stride, device=args.device, **kw
    )


def _row(metrics: dict[str, Any]) -> dict[str, Any]:
    a = metrics["all"]
    return {
        "speed_mae_mps": a["speed_mae_mps"],
        "steer_mae_deg": a["steer_mae_deg"],
        "direction_acc": metrics["direction_acc"],
        "ade_m": a["ade_m"],
        "fde_m": a["fde_m"],
        "min_ade_m": a.get("min_ade_m"),
        "train_s": metrics.get("train_s", 0.0),
        "infer_ms": metrics.get("infer_ms"),
        "location": metrics.get("location"),
        "steps": metrics.get("step"),
        "n_test": a["n"],
        "intersection": metrics["intersection"],
        "direction_scored": metrics.get("direction_scored"),
    }


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _plots(results: dict[str, dict[str, Any]], args: argparse.Namespace) -> list[str]:
    out = args.out_dir
    rows = {k: results[k]["_metrics"] for k in ORDER if k in results}
    written = [
        plot_mae_vs_horizon(rows, out / "mae_vs_horizon.png"),
        plot_mae_vs_horizon(rows, out / "mae_vs_horizon_intersections.png", "intersection"),
        plot_direction_accuracy(rows, out / "direction_accuracy.png"),
    ]
    # Top-down views from the methods scored on the same (true-location) test examples.
    same = [k for k in ORDER if k in results and results[k]["location"] == "true"]
    preds = {k: np.load(results[k]["_eval"] / PREDICTIONS) for k in same}
    if preds:
        first = preds[same[0]]
        road_map = load_map(args.manifest.parent / "map.json")
        for what, i in pick_examples(first["true_m"], first["at_node"], first["speed_mps"]).items():
            pose = first["poses"][i]
            local = {
                k: ego_to_local(p["pred_m"][i][None], pose[None])[0]
                for k, p in preds.items()
                if p["pred_m"].shape == first["pred_m"].shape
            }
            true_local = ego_to_local(first["true_m"][i][None], pose[None])[0]
            title = f"{'before a turn' if what == 'turn' else 'on a straight'} (test example {i})"
            written.append(
                plot_trajectories(
                    road_map, pose, true_local, local, out / f"topdown_{what}.png", title
                )
            )
    return [_rel(p) for p in written]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manifest", type=Path, default=ROOT / "var/benchmark/prepared/manifest.json")
    ap.add_argument("--work", type=Path, default=ROOT / "var/navigate_bench")
    ap.add_argument("--out", type=Path, default=ROOT / "bench/results/navigate.json")
    ap.add_argument("--budget-min", type=float, default=8.0, help="training minutes per method")
    ap.add_argument("--max-steps", type=int, default=1_000_000)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", type=int, default=3)
    ap.add_argument("--train-stride", type=int, default=1)
    ap.add_argument("--test-stride", type=int, default=2)
    ap.add_argument("--checkpoint-every", type=int, default=100)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (2 cores are shared)")
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument("--localizer", type=Path, default=None, help="an ours2 localizer run")
    ap.add_argument("--only", nargs="*", default=None, help="a subset of the methods")
    ap.add_argument("--rescore", action="store_true", help="score again even if scored")
    args = ap.parse_args(argv)
    args.out_dir = args.out.parent / "navigate"
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.set_num_threads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    wanted = set(args.only or ORDER)

    results: dict[str, dict[str, Any]] = {}
    notes: list[str] = []
    for name in TRAINED:
        if name not in wanted and not (name == "ours_true_location" and "ours" in wanted):
            continue
        run = _train(name, args)
        metrics = _evaluate(name, run, args)
        results[name] = {**_row(metrics), "_metrics": metrics, "_eval": run / "eval"}
        log.info(
            "%s: ADE %.2f m FDE %.2f m", name, metrics["all"]["ade_m"], metrics["all"]["fde_m"]
        )
    if "constant_velocity" in wanted:
        out = args.work / "constant_velocity" / "eval"
        if (out / METRICS).is_file() and not args.rescore:
            cv = json.loads((out / METRICS).read_text())
        else:
            cv = evaluate_constant_velocity(args.manifest, out, args.test_stride)
        results["constant_velocity"] = {**_row(cv), "_metrics": cv, "_eval": out}
    if "ours" in wanted:
        localizer = args.localizer or find_localizer(ROOT)
        run = args.work / "ours_true_location"
        if localizer is None:
            notes.append(
                "ours: no finished ours2 localizer (bench/localize.py's var/localize/ours2), so "
                "'ours' is the true-location net on true-location crops (= ours_true_location)"
            )
            results["ours"] = dict(results["ours_true_location"])
        else:
            est_dir = args.work / "estimates" / localizer.name
            tests = [r for r in read_manifest(args.manifest) if r.split == "test"]
            t0 = time.monotonic()
            write_localizer_estimates(localizer, tests, est_dir)
            log.info("localizer estimates in %.0f s", time.monotonic() - t0)
            metrics = _evaluate("ours", run, args, location="predicted", predictions=str(est_dir))
            results["ours"] = {
                **_row(metrics),
                "_metrics": metrics,
                "_eval": run.parent / "ours" / "eval",
            }
            notes.append(
                f"ours: the ours_true_location net on crops centred on the localizer's ours3 "
                f"estimates ({_rel(localizer)}); "
                "test frames without an estimate are left out (n_test)"
            )
    plots = _plots(results, args)
    doc = {
        "world": _rel(args.manifest),
        "budget_min_per_method": args.budget_min,
        "device": args.device,
        "threads": args.threads,
        "batch_size": args.batch_size,
        "test_stride": args.test_stride,
        "notes": notes,
        "paper_table2": PAPER_TABLE2,
        "plots": plots,
        "methods": {
            k: {kk: vv for kk, vv in results[k].items() if not kk.startswith("_")}
            for k in ORDER
            if k in results
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(args.out)
    print(json.dumps(doc["methods"], indent=1))


if __name__ == "__main__":
    main()
