"""`train.localizer` / `train.navigator`: one model version trained on its area's drives.

The handler prepares a local dataset the way ml/ expects it (DESIGN.md): each drive's frames
from storage through the size-bounded FileCache (ml.data.cache), its best labels (refined by
the active map where current, else GPS-only: app/drives.py's one rule), the map version the
model learns (map.json beside the manifest) and a manifest of DriveRecords split by drive
(ml.data.splits); then ml.train.train with progress on the job record and cancel through the
progress callback, the serving spec, the ONNX export with its parity check (ml.export), and
the artifacts uploaded. The model row becomes a `candidate` (or `failed`, with the reason),
and its shadow evaluation (app/tasks/evaluate.py) is queued.
"""

import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app import drives, registry
from app.db import session_scope
from app.errors import Problem
from app.jobkinds import TRAIN_LOCALIZER, TRAIN_NAVIGATOR, evaluate_spec
from app.jobs import JobCancelled, JobContext, JobFailed, JobLeaseLost, job_handler
from app.models import Drive, MapVersion, ModelState, ModelVersion
from app.runtime import MAP_DOCUMENT
from app.tasks.common import materialize

TEST_SHARE = 0.25  # drives held out for the shadow evaluation (at least one)
SPLIT_SEED = 0
CACHE_MAX_BYTES = 50 * 1024**3
FRAMES_PREFIX = "frames/"  # annotate.drive stores the frames folder's files under it
MEDIA = {
    registry.CHECKPOINT: "application/octet-stream",
    registry.CONFIG: "application/json",
    registry.METRICS: "application/json",
    registry.ONNX: "application/octet-stream",
    registry.MANIFEST: "application/json",
    "serving.json": "application/json",
}


@dataclass(frozen=True)
class _DriveData:
    drive_id: str
    frames: dict[str, tuple[str, str]]  # name in the frames folder -> (storage key, sha256)
    labels: tuple[str, str]  # (storage key, sha256)
    labels_source: str  # gps | map v<n>
    labels_map_version: int | None  # the map version that refined the labels; None: GPS
    annotation_version: int  # the drive's DriveAnnotation version
    annotation_key: str  # its input key (sha256 of config + video + track)


@dataclass(frozen=True)
class ModelInputs:
    model_id: str
    kind: str
    area_id: str
    map_version: int
    map_key: str
    map_sha256: str
    train_config: dict[str, Any]
    drives: list[_DriveData]


def _drive_data(session: Any, fleet_id: str, drive_id: str) -> _DriveData:
    drive = session.get(Drive, drive_id)
    if drive is None or drive.fleet_id != fleet_id:
        raise JobFailed(f"drive {drive_id} is gone (deleted?)")
    try:
        found = drives.get_annotation(session, drive)
    except Problem as exc:
        raise JobFailed(f"drive {drive_id}: {exc.detail}") from exc
    frames = {
        a.name[len(FRAMES_PREFIX) :]: (a.storage_key, a.sha256)
        for a in found.artifacts.values()
        if a.name.startswith(FRAMES_PREFIX)
    }
    if not frames:
        raise JobFailed(f"drive {drive_id}: its annotation stored no training frames")
    best = found.best_labels
    version = getattr(best, "map_version", None)
    return _DriveData(
        drive_id,
        frames,
        (best.key, best.sha256),
        "gps" if version is None else f"map v{version}",
        version,
        found.row.version,
        found.row.input_key,
    )


def model_inputs(ctx: JobContext, model_id: str) -> ModelInputs:
    with session_scope(ctx.factory) as session:
        model = session.get(ModelVersion, model_id)
        if model is None or model.fleet_id != ctx.fleet_id:
            raise JobFailed(f"model {model_id} does not exist (deleted?)")
        version = session.get(MapVersion, model.map_version_id) if model.map_version_id else None
        if version is None:
            raise JobFailed(f"model {model_id}: its map version is gone")
        doc = version.files[MAP_DOCUMENT]
        data = [_drive_data(session, ctx.fleet_id, d) for d in model.drive_ids]
        return ModelInputs(
            model.id,
            model.kind,
            model.area_id,
            version.version,
            doc["storage_key"],
            doc["sha256"],
            dict(model.train_config),
            data,
        )


def prepare_data(
    ctx: JobContext, inputs: ModelInputs, out_dir: Path
) -> tuple[Path, dict[str, Any]]:
    """The local dataset (module docstring): -> (manifest path, per-drive lineage)."""
    from ml.data.cache import FileCache
    from ml.data.record import DriveRecord, write_manifest
    from ml.data.splits import split_by_drive

    def fetch(key: str, dest: Path) -> None:
        materialize(ctx, key, dest)

    cache = FileCache(ctx.settings.data_dir / "cache" / "train", CACHE_MAX_BYTES, fetch)
    out_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(cache.get(inputs.map_key, inputs.map_sha256), out_dir / "map.json")
    splits = split_by_drive([d.drive_id for d in inputs.drives], TEST_SHARE, SPLIT_SEED)
    records, lineage = [], {}
    for i, drive in enumerate(inputs.drives):
        ctx.check_cancelled()
        frames_dir = cache.get_folder(drive.frames, out_dir / "frames" / drive.drive_id)
        labels = out_dir / "labels" / f"{drive.drive_id}.npz"
        labels.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(cache.get(*drive.labels), labels)
        records.append(
            DriveRecord(
                drive.drive_id,
                frames_dir,
                labels,
                drive.labels_map_version,
                splits[drive.drive_id],
                drive.annotation_key,
            )
        )
        lineage[drive.drive_id] = {
            "split": splits[drive.drive_id],
            "labels_sha256": drive.labels[1],
            "labels_source": drive.labels_source,
            "annotation_version": drive.annotation_version,
            "annotation_key": drive.annotation_key,
        }
        ctx.progress(0.02 + 0.13 * (i + 1) / len(inputs.drives), f"prepared drive {i + 1}")
    return write_manifest(records, out_dir / registry.MANIFEST), lineage


def _fail_model(ctx: JobContext, model_id: str, error: str) -> None:
    with session_scope(ctx.factory) as session:
        model = session.get(ModelVersion, model_id)
        if model is not None:
            model.state = ModelState.failed.value
            model.error = error[:2000]


def _train_run(
    ctx: JobContext, inputs: ModelInputs, manifest: Path, run_dir: Path
) -> dict[str, Any]:
    """ml.train on the prepared data; -> the training's own metrics."""
    from ml.train import Progress, TrainConfig, train

    cfg = inputs.train_config
    options = {**cfg.get("task_options", {}), "manifest": str(manifest)}
    config = TrainConfig(
        task=inputs.kind,
        task_options=options,
        steps=int(cfg["steps"]),
        batch_size=int(cfg["batch_size"]),
        lr=float(cfg["lr"]),
        seed=int(cfg.get("seed", 0)),
        budget_s=float(cfg.get("budget_s") or 0.0),
        checkpoint_every=max(int(cfg["steps"]) // 10, 1),
        log_every=0,
    )
    last: list[Progress] = []

    def on_progress(p: Progress) -> None:
        last[:] = [p]
        ctx.progress(0.15 + 0.7 * p.step / p.steps, f"step {p.step}/{p.steps} loss {p.loss:.4f}")
        ctx.check_cancelled()  # raising here stops the trainer between steps

    train(config, run_dir, on_progress=on_progress)
    p = last[0] if last else None
    return {
        "steps": config.steps,
        "step": p.step if p else 0,
        "final_loss": p.loss if p else None,
        "train_s": round(p.train_s, 3) if p else 0.0,
        "samples_per_s": round(p.samples_per_s, 2) if p else None,
    }


def _export(run_dir: Path, manifest: Path) -> float:
    """serving.json and model.onnx; the ONNX parity's max abs difference."""
    from ml import export, infer
    from ml.data.record import read_manifest

    first = next(r.frames_dir for r in read_manifest(manifest) if r.split == "train")
    raw = infer.write_serving_spec(run_dir, first)
    spec: infer.LocalizerSpec | infer.NavigatorSpec = (
        infer.localizer_spec(raw) if raw["kind"] == "localizer" else infer.navigator_spec(raw)
    )
    names = (
        (export.LOCALIZER_INPUTS, export.LOCALIZER_OUTPUTS)
        if raw["kind"] == "localizer"
        else (export.NAVIGATOR_INPUTS, export.NAVIGATOR_OUTPUTS)
    )
    module = infer.load_module(run_dir)
    return export.export_checked(
        module, infer.example_inputs(spec), names[0], names[1], run_dir / registry.ONNX
    )


def _train_job(ctx: JobContext) -> dict[str, Any]:
    model_id = str(ctx.payload["model_id"])
    inputs = model_inputs(ctx, model_id)
    work_root = ctx.settings.data_dir / "work"
    work_root.mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryDirectory(dir=work_root) as tmp:
            work = Path(tmp)
            manifest, lineage = prepare_data(ctx, inputs, work / "data")
            metrics = _train_run(ctx, inputs, manifest, work / "run")
            ctx.progress(0.88, "exporting ONNX")
            metrics["onnx_max_abs_diff"] = _export(work / "run", manifest)
            (work / "run" / registry.METRICS).write_text(json.dumps(metrics, indent=1))
            shutil.copyfile(manifest, work / "run" / registry.MANIFEST)
            files = {}
            for name, media_type in MEDIA.items():
                path = work / "run" / name
                key = ctx.write_artifact_file(name, path)
                sha = next(a[2] for a in ctx.artifacts if a[0] == name)
                files[name] = {
                    "storage_key": key,
                    "sha256": sha,
                    "size_bytes": path.stat().st_size,
                    "media_type": media_type,
                }
    except (JobCancelled, JobLeaseLost) as exc:
        if isinstance(exc, JobCancelled):
            _fail_model(ctx, model_id, "training cancelled")
        raise
    except ValueError as exc:
        # The trainer's and the tasks' config checks: the admin's options are wrong.
        _fail_model(ctx, model_id, str(exc))
        raise JobFailed(str(exc)) from exc
    except Exception as exc:
        _fail_model(ctx, model_id, f"{type(exc).__name__}: {exc}")
        raise
    with session_scope(ctx.factory) as session:
        model = session.get(ModelVersion, model_id)
        if model is None:
            raise JobFailed(f"model {model_id} was deleted during training")
        model.files, model.metrics = files, metrics
        model.annotation_versions = lineage
        model.state = ModelState.candidate.value
    ctx.enqueue(evaluate_spec(ctx.fleet_id, model_id, parent_id=ctx.job_id))
    return {"model_id": model_id, **metrics}


@job_handler(TRAIN_LOCALIZER, queue="gpu")
def train_localizer_job(ctx: JobContext) -> dict[str, Any]:
    """Train a localizer model version (issue 17)."""
    return _train_job(ctx)


@job_handler(TRAIN_NAVIGATOR, queue="gpu")
def train_navigator_job(ctx: JobContext) -> dict[str, Any]:
    """Train a navigator model version (issue 17)."""
    return _train_job(ctx)
