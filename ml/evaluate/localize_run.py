"""Scoring a trained localizer on a manifest's test drives (issue 15, paper Table 1).

    evaluate_localizer(checkpoint_dir, manifest_path, out_dir, truth_dir=None) -> report

One checkpoint gives one or more rows of the table:

- a PoseNet run (posenet15 / posenet17): its own row, always a response;
- a seg / ours1 run: its row (dot decoding, no orientation); with `retrieval=True` also the
  retrieval baseline (`ml.nets.retrieval`) on its encoder;
- an ours2 run: ours2 (dot + half-dot), ours3 (`project_and_smooth` on ours2's estimates) and
  ours4 (`RoadGraphFilter` on ours2's maps), both per drive, in time order, causal.

Ground truth: the world's true pose per frame (`truth_dir/<drive>.npz`, `ml.sim.prepared`)
when given, else the drive's labels (what a product without a simulator has). The occluded
subset (a large vehicle right ahead) comes from the truth files' `occluded` where they have it.

Figures per test drive and pooled, with and without the occluded subset
(`ml.evaluate.localization.localization_report`); `infer_ms` is the wall time per frame of the
net and its decoding (and smoothing / filtering for ours3 / ours4), batched as evaluation runs
it. Written to out_dir: report.json, errors.npz (per row, per frame: position and orientation
error, NaN where no answer; drive and occluded flag), cdf.png and topdown_<drive>.png.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from ml.data.localize import LocalizeDataset, normalize_rgb
from ml.data.record import read_manifest
from ml.evaluate.localization import (
    heading_errors_deg,
    localization_report,
    position_errors_m,
)
from ml.evaluate.plots import plot_error_cdfs, plot_topdown
from ml.nets.localizer import Localizer
from ml.nets.retrieval import RetrievalIndex, describe
from ml.postprocess import Estimates, SmoothConfig, decode_frames, project_and_smooth
from ml.postprocess_filter import FilterConfig, RoadGraphFilter
from ml.roadmap.project import MapProjector, ProjectConfig
from ml.tasks.localizer import LocalizerTask, load_localizer, predict, predict_pose

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

BATCH = 64
REPORT = "report.json"
ERRORS = "errors.npz"


@dataclass
class _Row:
    """One method's per-frame answers over the test frames, in dataset order."""

    xy_m: list[FloatArray] = field(default_factory=list)
    heading_rad: list[FloatArray] = field(default_factory=list)
    valid: list[BoolArray] = field(default_factory=list)
    heading_valid: list[BoolArray] = field(default_factory=list)
    seconds: float = 0.0

    def add(self, est: Estimates, seconds: float) -> None:
        self.xy_m.append(est.xy_m)
        self.heading_rad.append(est.heading_rad)
        self.valid.append(est.valid)
        self.heading_valid.append(est.heading_valid)
        self.seconds += seconds

    def estimates(self) -> Estimates:
        return Estimates(
            np.concatenate(self.xy_m),
            np.concatenate(self.heading_rad),
            np.concatenate(self.valid),
            np.concatenate(self.heading_valid),
        )


@dataclass(frozen=True)
class _Truth:
    xy_m: FloatArray  # (N, 2)
    heading_rad: FloatArray  # (N,)
    occluded: BoolArray | None  # (N,), None without truth files that say


def _truth(dataset: LocalizeDataset, truth_dir: Path | None) -> _Truth:
    if truth_dir is None:
        return _Truth(dataset.pose[:, :2].copy(), dataset.pose[:, 2].copy(), None)
    xy = np.zeros((len(dataset), 2))
    heading = np.zeros(len(dataset))
    occluded: BoolArray | None = np.zeros(len(dataset), dtype=bool)
    for k, drive in enumerate(dataset.drive_ids):
        rows = np.flatnonzero(dataset.drive_of == k)
        with np.load(Path(truth_dir) / f"{drive}.npz") as npz:
            frames = dataset.frame_of[rows]
            xy[rows, 0] = npz["true_x_m"][frames]
            xy[rows, 1] = npz["true_y_m"][frames]
            heading[rows] = npz["true_heading_rad"][frames]
            if "occluded" in npz.files and occluded is not None:
                occluded[rows] = npz["occluded"][frames].astype(bool)
            else:
                occluded = None
    return _Truth(xy, heading, occluded)


def _frames(
    dataset: LocalizeDataset, rows: npt.NDArray[np.int64]
) -> Iterator[npt.NDArray[np.uint8]]:
    """(B, H, W, 3) uint8 batches of the given examples, in order."""
    for start in range(0, rows.size, BATCH):
        yield np.stack([dataset.rgb(int(i)) for i in rows[start : start + BATCH]])


def _drive_rows(dataset: LocalizeDataset) -> list[tuple[str, npt.NDArray[np.int64]]]:
    return [(d, np.flatnonzero(dataset.drive_of == k)) for k, d in enumerate(dataset.drive_ids)]


def _seg_rows(
    model: Localizer,
    task: LocalizerTask,
    dataset: LocalizeDataset,
    filter_config: FilterConfig | None,
    seed: int,
) -> dict[str, _Row]:
    """seg / ours1 / ours2 rows, and ours3 / ours4 on an ours2 net, drive by drive."""
    grid, radius = task.grid, float(task.dot_radius_px)
    has_half = model.config.out_maps == 2
    name = task.method
    rows: dict[str, _Row] = {name: _Row()}
    projector: MapProjector | None = None
    if has_half:
        rows["ours3"], rows["ours4"] = _Row(), _Row()
        smoothing = SmoothConfig()
        projector = MapProjector.build(
            task.road_map,
            ProjectConfig(
                max_heading_diff_rad=smoothing.max_heading_diff_rad,
                max_dist_m=smoothing.max_project_m,
            ),
        )
    for _, idx in _drive_rows(dataset):
        filt = (
            RoadGraphFilter(task.road_map, grid, radius, filter_config, seed) if has_half else None
        )
        parts: list[Estimates] = []
        filtered: list[FloatArray] = []
        net_s = filter_s = 0.0
        for b, frames in enumerate(_frames(dataset, idx)):
            t0 = time.perf_counter()
            probs = predict(model, frames)
            half = probs[:, 1] if has_half else None
            parts.append(decode_frames(probs[:, 0], half, grid, radius))
            t1 = time.perf_counter()
            net_s += t1 - t0
            if filt is not None and half is not None:
                times = dataset.t_s[idx[b * BATCH : b * BATCH + len(frames)]]
                outs = [filt.step(float(t), probs[j, 0], half[j]) for j, t in enumerate(times)]
                filtered.append(np.array([[o.x_m, o.y_m, o.heading_rad] for o in outs]))
                filter_s += time.perf_counter() - t1
        est = _concat(parts)
        rows[name].add(est, net_s)
        if has_half and projector is not None:
            t0 = time.perf_counter()
            smooth = project_and_smooth(dataset.t_s[idx], est, task.road_map, projector=projector)
            rows["ours3"].add(smooth, net_s + time.perf_counter() - t0)
            track = np.concatenate(filtered)
            rows["ours4"].add(Estimates.from_arrays(track[:, :2], track[:, 2]), net_s + filter_s)
    return rows


def _concat(parts: list[Estimates]) -> Estimates:
    return Estimates(
        np.concatenate([p.xy_m for p in parts]),
        np.concatenate([p.heading_rad for p in parts]),
        np.concatenate([p.valid for p in parts]),
        np.concatenate([p.heading_valid for p in parts]),
    )


def _pose_row(model: torch.nn.Module, task: LocalizerTask, dataset: LocalizeDataset) -> _Row:
    row = _Row()
    for _, idx in _drive_rows(dataset):
        for frames in _frames(dataset, idx):
            t0 = time.perf_counter()
            xy, heading = predict_pose(model, frames, task.pose_norm)
            row.add(Estimates.from_arrays(xy, heading), time.perf_counter() - t0)
    return row


def _retrieval_row(
    model: Localizer,
    task: LocalizerTask,
    manifest_path: Path,
    dataset: LocalizeDataset,
    stride: int,
) -> tuple[_Row, int]:
    """The retrieval baseline on this net's encoder; -> (row, index size)."""
    records = [r for r in read_manifest(manifest_path) if r.split == "train"]
    train = LocalizeDataset(records, task.grid, task.localize_config(stride))
    all_rows = np.arange(len(train), dtype=np.int64)
    desc = describe(model, (_normalized(f) for f in _frames(train, all_rows)))
    index = RetrievalIndex(desc, train.pose.copy())
    row = _Row()
    for _, idx in _drive_rows(dataset):
        for frames in _frames(dataset, idx):
            t0 = time.perf_counter()
            xy, heading = index.query(describe(model, [_normalized(frames)]))
            row.add(Estimates.from_arrays(xy, heading), time.perf_counter() - t0)
    return row, len(train)


def _normalized(frames: npt.NDArray[np.uint8]) -> torch.Tensor:
    return torch.stack([normalize_rgb(f) for f in frames])


def evaluate_localizer(
    checkpoint_dir: Path,
    manifest_path: Path,
    out_dir: Path,
    truth_dir: Path | None = None,
    frame_stride: int = 1,
    retrieval: bool = False,
    retrieval_stride: int = 5,
    filter_config: FilterConfig | None = None,
    seed: int = 0,
    device: str = "cpu",
) -> dict[str, object]:
    """Score the checkpoint on the manifest's test drives (module docstring).

    frame_stride: every k-th test frame (Ours3 / Ours4 see the drive at that rate too);
    retrieval_stride: every k-th training frame goes into the retrieval index; device: where
    the net runs ("cpu" or "cuda"; decoding, smoothing and the filter run on the CPU).
    -> {"method", "checkpoint", "truth", "frame_stride", "rows": {name: {"infer_ms",
    "pooled", "drives", "subsets"}}} (also written to out_dir/report.json).
    """
    checkpoint_dir, manifest_path, out_dir = (
        Path(checkpoint_dir),
        Path(manifest_path),
        Path(out_dir),
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    model, task, grid = load_localizer(checkpoint_dir, torch.device(device))
    records = [r for r in read_manifest(manifest_path) if r.split == "test"]
    if not records:
        raise ValueError(f"{manifest_path}: no test drives")
    dataset = LocalizeDataset(records, grid, task.localize_config(frame_stride))
    if len(dataset) == 0:
        raise ValueError(f"{manifest_path}: the test drives have no labelled frames")
    truth = _truth(dataset, truth_dir)
    extra: dict[str, object] = {}
    if isinstance(model, Localizer):
        rows = _seg_rows(model, task, dataset, filter_config, seed)
        if retrieval:
            rows["retrieval"], extra["retrieval_index_frames"] = _retrieval_row(
                model, task, manifest_path, dataset, retrieval_stride
            )
    else:
        rows = {task.method: _pose_row(model, task, dataset)}
    drive_ids = np.array(dataset.drive_ids)[dataset.drive_of]
    subsets = {} if truth.occluded is None else {"occluded": truth.occluded}
    report_rows: dict[str, object] = {}
    errors: dict[str, npt.NDArray[np.generic]] = {
        "drive": drive_ids.astype(str),
        "occluded": truth.occluded if truth.occluded is not None else np.zeros(0, bool),
    }
    for name, row in rows.items():
        est = row.estimates()
        rep = localization_report(
            drive_ids,
            est.xy_m,
            est.heading_rad,
            est.valid,
            est.heading_valid,
            truth.xy_m,
            truth.heading_rad,
            subsets,
        )
        rep["infer_ms"] = 1000.0 * row.seconds / len(dataset)
        report_rows[name] = rep
        pos = np.where(est.valid, position_errors_m(est.xy_m, truth.xy_m), np.nan)
        ori = np.where(
            est.heading_valid, heading_errors_deg(est.heading_rad, truth.heading_rad), np.nan
        )
        errors[f"{name}.pos_m"], errors[f"{name}.orient_deg"] = pos, ori
        errors[f"{name}.xy_m"] = est.xy_m
    errors["true_xy_m"] = truth.xy_m
    report: dict[str, object] = {
        "method": task.method,
        "checkpoint": str(checkpoint_dir),
        "truth": "world" if truth_dir is not None else "labels",
        "frame_stride": frame_stride,
        "n_frames": len(dataset),
        "rows": report_rows,
        **extra,
    }
    _write_json(out_dir / REPORT, report)
    _write_npz(out_dir / ERRORS, errors)
    _plots(out_dir, task, rows, errors, drive_ids)
    return report


def _plots(
    out_dir: Path,
    task: LocalizerTask,
    rows: dict[str, _Row],
    errors: dict[str, npt.NDArray[np.generic]],
    drive_ids: npt.NDArray[np.str_],
) -> None:
    pos = {n: errors[f"{n}.pos_m"] for n in rows}
    ori = {
        n: errors[f"{n}.orient_deg"] for n in rows if np.isfinite(errors[f"{n}.orient_deg"]).any()
    }
    plot_error_cdfs(pos, ori or None, out_dir / "cdf.png", title=f"{task.method}: test drives")
    truth_xy = np.asarray(errors["true_xy_m"], dtype=np.float64)
    for drive in sorted(set(drive_ids.tolist())):
        sel = drive_ids == drive
        preds = {n: np.asarray(errors[f"{n}.xy_m"], dtype=np.float64)[sel] for n in rows}
        plot_topdown(task.road_map, truth_xy[sel], preds, out_dir / f"topdown_{drive}.png", drive)


def _write_json(path: Path, data: object) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _write_npz(path: Path, arrays: dict[str, npt.NDArray[np.generic]]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    os.replace(tmp, path)
