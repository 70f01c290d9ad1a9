"""Score a trained navigation net on a manifest's test drives (issue 16 item 4).

    evaluate_navigator(checkpoint_dir, manifest_path, out_dir) -> metrics dict
    evaluate_constant_velocity(manifest_path, out_dir) -> metrics dict

Both write `out_dir/metrics.json` (the returned dict) and `out_dir/predictions.npz` (per test
example: pred_m, true_m, poses, at_node, and for a multi-modal net hypotheses_m and
confidence), which the plots of ml.evaluate.navigation_plots read back. The metrics
themselves are ml.evaluate.navigation's: speed / steering MAE per second, ADE / FDE, minADE,
direction accuracy at intersections, on all test frames and on the intersection subset.

The crop centre at test time is the run's own `location` unless `location` overrides it: a
net trained on true-location crops can be tested on a localizer's estimates (the paper's
"predicted location" setting). The targets and the poses placing points on the map stay the
labels' in both settings.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import DataLoader

from ml.data.navigate import NavigateDataset
from ml.evaluate.navigation import (
    IntersectionCase,
    constant_velocity,
    intersection_case,
    navigation_metrics,
)
from ml.roadmap.map import RoadMap
from ml.tasks.navigator import NavigatorTask, load_map, load_navigator, predict

FloatArray = npt.NDArray[np.float64]

METRICS: Final = "metrics.json"
PREDICTIONS: Final = "predictions.npz"


def intersection_cases(
    dataset: NavigateDataset, road_map: RoadMap
) -> list[IntersectionCase | None]:
    """Per example: its IntersectionCase (the routes on from the node ahead), or None."""
    return [intersection_case(road_map, *place) for place in dataset.places()]


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)


def _write_npz(path: Path, arrays: dict[str, npt.NDArray[Any]]) -> None:
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    tmp.replace(path)


def score(
    dataset: NavigateDataset,
    road_map: RoadMap,
    pred_m: FloatArray,
    out_dir: Path,
    hypotheses_m: FloatArray | None = None,
    confidence: FloatArray | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Metrics of predictions (N, 7, 2) on the dataset's examples, written to out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    true_m, poses = dataset.targets(), dataset.poses()
    cases = intersection_cases(dataset, road_map)
    metrics = navigation_metrics(pred_m, true_m, poses, cases, hypotheses_m)
    arrays: dict[str, npt.NDArray[Any]] = {
        "pred_m": pred_m,
        "true_m": true_m,
        "poses": poses,
        "speed_mps": dataset.speeds_mps(),
        "at_node": np.array([c is not None for c in cases], dtype=bool),
    }
    if hypotheses_m is not None and confidence is not None:
        arrays["hypotheses_m"] = hypotheses_m
        arrays["confidence"] = confidence
    _write_npz(out_dir / PREDICTIONS, arrays)
    result: dict[str, Any] = {
        **(extra or {}),
        "examples": asdict(dataset.stats),
        "all": asdict(metrics.all),
        "intersection": asdict(metrics.intersection),
        "direction_acc": metrics.direction_acc,
        "direction_scored": metrics.direction_scored,
    }
    _write_json(out_dir / METRICS, result)
    return result


def evaluate_navigator(
    checkpoint_dir: Path,
    manifest_path: Path | None,
    out_dir: Path,
    location: str | None = None,
    predictions: str | None = None,
    frame_stride: int | None = None,
    batch_size: int = 64,
    device: str = "cpu",
) -> dict[str, Any]:
    """Score the run in checkpoint_dir on the test drives of manifest_path (default: the
    run's own manifest); see the module docstring. Adds infer_ms (forward pass per example,
    batched, on `device`), train_s and step of the run."""
    loaded = load_navigator(checkpoint_dir, device)
    task: NavigatorTask = loaded.task
    if manifest_path is not None:
        task = replace(task, manifest=str(manifest_path))
    data_config = task.data_config(location, predictions)
    dataset = task.dataset("test", data_config, frame_stride)
    road_map = load_map(task.map_path)
    loader: DataLoader[Any] = DataLoader(dataset, batch_size=batch_size, shuffle=False)  # type: ignore[arg-type]
    preds, hyps, confs = [], [], []
    infer_s = 0.0
    for batch in loader:
        t0 = time.perf_counter()
        out = predict(loaded.model, batch)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        infer_s += time.perf_counter() - t0
        preds.append(out.traj_m)
        if out.hypotheses_m is not None and out.confidence is not None:
            hyps.append(out.hypotheses_m)
            confs.append(out.confidence)
    n = len(dataset)
    pred_m = np.concatenate(preds) if preds else np.empty((0, 7, 2))
    extra = {
        "method": task.method,
        "location": data_config.location,
        "trained_location": loaded.task.location,
        "step": loaded.step,
        "train_s": round(loaded.train_s, 2),
        "infer_ms": round(1000.0 * infer_s / max(n, 1), 3),
        "device": device,
    }
    return score(
        dataset,
        road_map,
        pred_m,
        Path(out_dir),
        np.concatenate(hyps) if hyps else None,
        np.concatenate(confs) if confs else None,
        extra,
    )


def evaluate_constant_velocity(
    manifest_path: Path, out_dir: Path, frame_stride: int = 1
) -> dict[str, Any]:
    """The "constant speed, straight ahead" baseline on the same test examples (true location)."""
    task = NavigatorTask(manifest=str(manifest_path), frame_stride=frame_stride)
    dataset = task.dataset("test")
    road_map = load_map(task.map_path)
    t0 = time.perf_counter()
    pred_m = constant_velocity(dataset.speeds_mps())
    infer_ms = 1000.0 * (time.perf_counter() - t0) / max(len(dataset), 1)
    extra = {
        "method": "constant_velocity",
        "location": "true",
        "train_s": 0.0,
        "infer_ms": round(infer_ms, 5),
    }
    return score(dataset, road_map, pred_m, Path(out_dir), extra=extra)
