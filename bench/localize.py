"""Table 1 on the benchmark world (issue 15, Show): every localization method, same data.

    nohup nice .venv/bin/python bench/localize.py --budget-min 5 > var/localize.log 2>&1 &
    .venv/bin/python bench/localize.py --device cuda --budget-min 20 --sizes default  # a GPU

Every trained method (seg, ours1, ours2, posenet15, posenet17) gets the same wall-clock budget
(`--budget-min`, the trainer's budget_s) on the train drives of the prepared manifest
(ml.sim.prepared) and is scored on its test drives against the world's true pose
(ml.evaluate.localize_run). ours3 and ours4 run on the ours2 net; retrieval on the seg net's
encoder, its index the training frames every --retrieval-stride. Writes
bench/results/localize.json ({"methods": {NAME: row}, "occluded": {NAME: row}, ...}) and the
plots under bench/results/localize/.

Resumable per method: each run lives in --work/<method>/ (checkpoint, config, eval/); a method
whose row is in the results for the same run key (its train config, budget and eval settings)
is skipped unless --force, and an interrupted training resumes from its checkpoint.

Threads: one torch thread by default. On a 2-core machine shared with other jobs, two OpenMP
threads spin against each other and the rest of the load, and a step is ten times slower
(measured: 0.25 s with one thread, 9.9 s with two, same batch, load 18).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from ml.evaluate.localize_run import ERRORS, evaluate_localizer  # noqa: E402
from ml.evaluate.plots import plot_error_cdfs, plot_topdown  # noqa: E402
from ml.nets.budget import spread, within  # noqa: E402
from ml.roadmap.mapjson import road_map_from_json  # noqa: E402
from ml.tasks.localizer import LocalizerTask, method_budgets  # noqa: E402
from ml.train import CHECKPOINT, TrainConfig, train  # noqa: E402

log = logging.getLogger("bench.localize")

TRAINED = ("seg", "ours1", "ours2", "posenet15", "posenet17")  # seg first: ours1 needs it
NAMES = ("posenet15", "posenet17", "seg", "ours1", "ours2", "ours3", "ours4", "retrieval")
DERIVED = {"ours3": "ours2", "ours4": "ours2", "retrieval": "seg"}
ROW_KEYS = (
    "response",
    "pos_mean_m",
    "pos_median_m",
    "orient_response",
    "orient_mean_deg",
    "orient_median_deg",
)
# Sizes per --sizes: "small" is what trains in minutes on 2 shared CPU cores (measured on the
# tiny world: more steps at a quarter of the pixels beat fewer at full size in the same time);
# "default" the module defaults (160 x 90 frames, 128 x 128 grid, the paper's 15 px dot).
SIZES: dict[str, dict[str, int | float]] = {
    "small": {
        "rgb_width_px": 96,
        "rgb_height_px": 54,
        "out_width_px": 64,
        "out_height_px": 64,
        "dot_radius_px": 7.5,
        "width": 12,
        "posenet_width": 14,
        "posenet_hidden": 640,
    },
    "default": {},
}


def _say(message: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} {message}", flush=True)


def _key(data: object) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _options(method: str, args: argparse.Namespace) -> dict[str, Any]:
    opts: dict[str, Any] = {"method": method, "manifest": str(args.manifest.resolve())}
    opts.update(SIZES[args.sizes])
    if method in ("ours1", "ours2"):
        opts["saliency_from"] = str((args.work / "seg").resolve())
    return opts


def _config(method: str, args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        task="localizer",
        task_options=_options(method, args),
        steps=10**7,  # the budget decides
        batch_size=args.batch_size,
        lr=args.lr,
        seed=0,
        checkpoint_every=50,
        log_every=50,
        device=args.device,
        budget_s=60.0 * args.budget_min,
    )


def _run_key(method: str, args: argparse.Namespace) -> str:
    return _key(
        {
            "train": _config(method, args).to_json(),
            "eval_stride": args.eval_stride,
            "retrieval_stride": args.retrieval_stride,
        }
    )


def _train(method: str, args: argparse.Namespace) -> Path:
    run = args.work / method
    config = _config(method, args)
    if args.force and (run / CHECKPOINT).exists():
        (run / CHECKPOINT).unlink()
    _say(f"{method}: training for {args.budget_min:g} min")
    train(config, run)
    return run


def _row(block: dict[str, Any], train_s: float, infer_ms: float, steps: int) -> dict[str, Any]:
    pooled = block["pooled"]
    row = {k: pooled[k] for k in ROW_KEYS}
    row.update(
        train_s=round(train_s, 1),
        steps=steps,
        infer_ms=round(infer_ms, 2),
        n_frames=pooled["n_frames"],
        pos_p90_m=pooled["pos_p90_m"],
        pos_within_10m=pooled.get("pos_within_10m"),
    )
    return row


def _backfill_steps(
    method: str, names: list[str], args: argparse.Namespace, results: dict[str, Any]
) -> None:
    """Rows written before they carried the steps reached get them from the checkpoint (the
    same wall budget buys fewer steps while other jobs load the CPU: worth seeing)."""
    path = args.work / method / CHECKPOINT
    if not path.is_file():
        return
    steps = int(torch.load(path, weights_only=True)["step"])
    for table in ("methods", "occluded"):
        for name in names:
            if name in results[table]:
                results[table][name].setdefault("steps", steps)


def _load(path: Path) -> dict[str, Any]:
    if path.is_file():
        data: dict[str, Any] = json.loads(path.read_text())
        return data
    return {"methods": {}, "occluded": {}, "per_drive": {}, "run_keys": {}}


def _save(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def _score(method: str, run: Path, args: argparse.Namespace, results: dict[str, Any]) -> None:
    _say(f"{method}: scoring")
    truth = args.manifest.parent / "truth"
    report = evaluate_localizer(
        run,
        args.manifest,
        run / "eval",
        truth if truth.is_dir() else None,
        frame_stride=args.eval_stride,
        retrieval=method == "seg",
        retrieval_stride=args.retrieval_stride,
        seed=0,
        device=args.device,
    )
    state = torch.load(run / CHECKPOINT, weights_only=True)
    train_s, steps = float(state["train_s"]), int(state["step"])
    for name, rep in report["rows"].items():  # type: ignore[union-attr]
        results["methods"][name] = _row(rep, train_s, rep["infer_ms"], steps)
        occ = rep["subsets"].get("occluded")
        if occ is not None:
            results["occluded"][name] = _row(occ, train_s, rep["infer_ms"], steps)
        results["per_drive"][name] = {
            d: {k: m[k] for k in ("n_frames", *ROW_KEYS)} for d, m in rep["drives"].items()
        }
        results["run_keys"][name] = _run_key(method, args)
        results["eval"][name] = os.path.relpath(run / "eval", ROOT)
    results["truth"] = report["truth"]
    if "retrieval_index_frames" in report:
        results["retrieval_index_frames"] = report["retrieval_index_frames"]


def _orderings(m: dict[str, Any]) -> dict[str, bool | None]:
    """The paper's orderings (issue 15, Show), None where a figure is missing."""

    def lt(a: str, b: str, key: str) -> bool | None:
        x, y = m.get(a, {}).get(key), m.get(b, {}).get(key)
        return None if x is None or y is None else bool(x < y)

    def gt(a: str, b: str, key: str) -> bool | None:
        r = lt(b, a, key)
        return r

    return {
        "seg_beats_posenet15_mean": lt("seg", "posenet15", "pos_mean_m"),
        "seg_beats_posenet17_mean": lt("seg", "posenet17", "pos_mean_m"),
        "posenet17_beats_posenet15_mean": lt("posenet17", "posenet15", "pos_mean_m"),
        "ours1_raises_response_over_seg": gt("ours1", "seg", "response"),
        "ours2_no_worse_than_ours1_mean": (
            None
            if lt("ours1", "ours2", "pos_mean_m") is None
            else not lt("ours1", "ours2", "pos_mean_m")
        ),
        "ours3_lowers_mean_vs_ours2": lt("ours3", "ours2", "pos_mean_m"),
        "ours4_beats_ours3_mean": lt("ours4", "ours3", "pos_mean_m"),
    }


def _plots(results: dict[str, Any], args: argparse.Namespace) -> None:
    out = args.results.parent / "localize"
    errors = {}
    for name in NAMES:
        eval_dir = results["eval"].get(name)
        if eval_dir and (ROOT / eval_dir / ERRORS).is_file():
            with np.load(ROOT / eval_dir / ERRORS) as npz:
                errors[name] = {k: npz[k] for k in npz.files}
    if not errors:
        return
    pos = {n: e[f"{n}.pos_m"] for n, e in errors.items()}
    ori = {n: e[f"{n}.orient_deg"] for n, e in errors.items()}
    ori = {n: v for n, v in ori.items() if np.isfinite(v).any()}
    plot_error_cdfs(pos, ori, out / "cdf.png", "Table 1 methods, test drives")
    occ = {n: e["occluded"] for n, e in errors.items() if e["occluded"].size}
    if occ:
        plot_error_cdfs(
            {n: pos[n][occ[n]] for n in occ},
            None,
            out / "cdf_occluded.png",
            "occluded frames (a large vehicle right ahead)",
        )
    road_map, _ = road_map_from_json(json.loads((args.manifest.parent / "map.json").read_text()))
    first = next(iter(errors.values()))
    drives = sorted(set(first["drive"].tolist()))
    for drive in drives:
        preds = {}
        truth = None
        for n in ("posenet17", "seg", "ours2", "ours3", "ours4", "retrieval"):
            if n in errors:
                sel = errors[n]["drive"] == drive
                preds[n] = errors[n][f"{n}.xy_m"][sel]
                truth = errors[n]["true_xy_m"][sel]
        if truth is not None:
            plot_topdown(road_map, truth, preds, out / f"topdown_{drive}.png", drive)


def _table(results: dict[str, Any]) -> None:
    print(
        f"{'method':10s} {'resp':>6s} {'mean_m':>8s} {'med_m':>7s} {'o_resp':>6s} "
        f"{'o_mean':>7s} {'o_med':>6s} {'train_s':>7s} {'steps':>6s} {'ms':>6s}"
    )

    def f(v: object, w: int, d: int = 2) -> str:
        return f"{v:{w}.{d}f}" if isinstance(v, float | int) else f"{'-':>{w}s}"

    for name in NAMES:
        r = results["methods"].get(name)
        if r is None:
            continue
        print(
            f"{name:10s} {f(r['response'], 6)} {f(r['pos_mean_m'], 8, 1)} "
            f"{f(r['pos_median_m'], 7, 1)} {f(r['orient_response'], 6)} "
            f"{f(r['orient_mean_deg'], 7, 1)} {f(r['orient_median_deg'], 6, 1)} "
            f"{f(r['train_s'], 7, 0)} {f(r.get('steps'), 6, 0)} {f(r['infer_ms'], 6, 1)}"
        )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--manifest", type=Path, default=ROOT / "var/benchmark/prepared/manifest.json")
    ap.add_argument("--work", type=Path, default=ROOT / "var/localize")
    ap.add_argument("--results", type=Path, default=ROOT / "bench/results/localize.json")
    ap.add_argument("--budget-min", type=float, default=5.0, help="training minutes per method")
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument("--sizes", choices=sorted(SIZES), default="small")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--eval-stride", type=int, default=5, help="every k-th test frame")
    ap.add_argument("--retrieval-stride", type=int, default=10, help="every k-th train frame")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (module docstring)")
    ap.add_argument("--methods", nargs="*", default=list(TRAINED), choices=TRAINED)
    ap.add_argument("--force", action="store_true", help="retrain and rescore")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.set_num_threads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    budgets = method_budgets(LocalizerTask(manifest=str(args.manifest), **SIZES[args.sizes]))  # type: ignore[arg-type]
    _say(f"budgets vs seg (params, flops): {spread(budgets, 'seg')}")
    if not within(budgets, "seg", 0.2):
        raise SystemExit("the methods' nets are not within +-20 % of seg's budget")
    results = _load(args.results)
    results.setdefault("eval", {})
    results["config"] = {
        "budget_min": args.budget_min,
        "device": args.device,
        "sizes": args.sizes,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "eval_stride": args.eval_stride,
        "retrieval_stride": args.retrieval_stride,
        "threads": args.threads,
        "manifest": os.path.relpath(args.manifest, ROOT),
        "budgets": {k: {"params": b.params, "flops": b.flops} for k, b in budgets.items()},
    }
    started = time.monotonic()
    for method in [m for m in TRAINED if m in args.methods]:
        names = [method, *(n for n, src in DERIVED.items() if src == method)]
        key = _run_key(method, args)
        if not args.force and all(results["run_keys"].get(n) == key for n in names):
            _say(f"{method}: in the results for this config, skipped")
            _backfill_steps(method, names, args, results)
            continue
        run = _train(method, args)
        _score(method, run, args, results)
        results["orderings"] = _orderings(results["methods"])
        results["wall_s"] = round(time.monotonic() - started, 1)
        _save(args.results, results)
        _table(results)
    results["orderings"] = _orderings(results["methods"])
    _save(args.results, results)
    _plots(results, args)
    _table(results)
    print(json.dumps(results["orderings"], indent=1))
    _say(f"done in {time.monotonic() - started:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
