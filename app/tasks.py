"""Job handlers: the one place that glues app/ to ml/ (DESIGN.md).

Annotation, map building and training register here as their issues land. `test.*` are real
jobs with observable side effects (files and rows) that exercise the machinery end to end.
"""

import json
import math
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import func, select

from app.db import session_scope
from app.jobs import JobCancelled, JobContext, JobFailed, JobLeaseLost, JobSpec, job_handler
from app.models import Blob, Drive, DriveState, FileKind, Job, JobArtifact, JobStatus
from ml.drive_annotation import REPORT, DriveAnnotationConfig, annotate_drive
from ml.frames import FramesError
from ml.gps import read_track_csv


@job_handler("test.write")
def write_file(ctx: JobContext) -> dict[str, Any]:
    """Work in `steps` of `step_s`, then write one artifact; optionally fail or chain.

    payload: steps, step_s, text, fail_attempts (fail the first N attempts), poison (always
    fail), invalid (fail permanently), group (chain a debounced `test.aggregate`).
    """
    steps = int(ctx.payload.get("steps", 1))
    step_s = float(ctx.payload.get("step_s", 0.0))
    if ctx.payload.get("invalid"):
        raise JobFailed("payload marked invalid")
    for step in range(steps):
        ctx.check_cancelled()
        time.sleep(step_s)
        ctx.progress((step + 1) / steps, f"step {step + 1}/{steps}")
    if ctx.payload.get("poison") or ctx.attempt <= int(ctx.payload.get("fail_attempts", 0)):
        raise RuntimeError(f"planned failure on attempt {ctx.attempt}")
    ctx.write_artifact("output.txt", str(ctx.payload.get("text", ctx.job_id)).encode())
    group = ctx.payload.get("group")
    if group:
        ctx.enqueue(
            JobSpec(
                kind="test.aggregate",
                fleet_id=ctx.fleet_id,
                payload={"group": group},
                concurrency_key=f"test.aggregate:{group}",
                parent_id=ctx.job_id,
            )
        )
    return {"steps": steps}


@job_handler("test.aggregate")
def aggregate(ctx: JobContext) -> dict[str, Any]:
    """Counts the group's finished `test.write` jobs, as map.build will read annotated drives."""
    group = ctx.payload["group"]
    with session_scope(ctx.factory) as session:
        done = session.scalar(
            select(func.count())
            .select_from(JobArtifact)
            .join(Job, Job.id == JobArtifact.job_id)
            .where(
                Job.kind == "test.write",
                Job.status == JobStatus.succeeded.value,
                Job.payload["group"].as_string() == group,
            )
        )
    time.sleep(float(ctx.payload.get("step_s", 0.2)))
    ctx.check_cancelled()
    ctx.write_artifact("aggregate.json", json.dumps({"group": group, "seen": done}).encode())
    return {"seen": done}


@dataclass(frozen=True)
class _DriveInputs:
    video_key: str
    track_key: str
    track_source: str
    start_s: float
    hfov_deg: float


def _hfov_deg(camera: dict[str, Any]) -> float:
    if camera.get("hfov_deg"):
        return float(camera["hfov_deg"])
    fx_px = float(camera["intrinsics"]["fx_px"])
    return math.degrees(2 * math.atan(float(camera["width_px"]) / 2 / fx_px))


def _start_annotation(ctx: JobContext, drive_id: str) -> _DriveInputs:
    with session_scope(ctx.factory) as session:
        drive = session.get(Drive, drive_id)
        if drive is None or drive.fleet_id != ctx.fleet_id:
            raise JobFailed(f"drive {drive_id} does not exist (deleted?)")
        video = next((f for f in drive.files if f.kind == FileKind.video.value), None)
        track_blob = session.get(Blob, drive.track_sha256) if drive.track_sha256 else None
        if video is None or track_blob is None:
            raise JobFailed(f"drive {drive_id} has no video or no GPS track yet")
        video_blob = session.get(Blob, video.blob_sha256)
        assert video_blob is not None
        drive.state = DriveState.annotating.value
        return _DriveInputs(
            video_key=video_blob.storage_key,
            track_key=track_blob.storage_key,
            track_source=drive.track_source or "csv",
            start_s=drive.started_at.timestamp(),
            hfov_deg=_hfov_deg(drive.camera),
        )


def _finish_annotation(ctx: JobContext, drive_id: str, summary: dict[str, Any]) -> None:
    with session_scope(ctx.factory) as session:
        drive = session.get(Drive, drive_id)
        if drive is not None:
            failed = "error" in summary
            drive.state = (DriveState.failed if failed else DriveState.annotated).value
            drive.annotation = {"job_id": ctx.job_id, "attempt": ctx.attempt, **summary}


def _materialize(ctx: JobContext, key: str, dest: Path) -> Path:
    """A local copy to decode from, whichever store holds the bytes."""
    with ctx.storage.open_read(key) as src, dest.open("wb") as out:
        shutil.copyfileobj(src, out, 1 << 20)
    return dest


def _summary(report: dict[str, Any], artifacts: list[str]) -> dict[str, Any]:
    sync = report["sync"]
    return {
        "clock_offset_s": sync["offset_s"],
        "clock_offset_applied_s": sync["applied_offset_s"],
        "clock_offset_confident": sync["confident"],
        "clock_offset_reason": sync["reason"],
        "frames": report["frames"]["frames_sampled"],
        "frames_labelled": report["n_frames_state_valid"],
        "frames_future_valid": report["n_frames_future_valid"],
        "dropped_fixes": report["dropped"],
        "artifacts": artifacts,
    }


@job_handler("annotate.drive")
def annotate_drive_job(ctx: JobContext) -> dict[str, Any]:
    """Labels, training frames, report and plot of one uploaded drive (issue 5)."""
    drive_id = str(ctx.payload["drive_id"])
    inputs = _start_annotation(ctx, drive_id)
    work_root = ctx.settings.data_dir / "work"
    work_root.mkdir(parents=True, exist_ok=True)

    def progress(fraction: float, message: str) -> None:
        ctx.progress(0.1 + 0.8 * fraction, message)
        ctx.check_cancelled()

    try:
        with tempfile.TemporaryDirectory(dir=work_root) as tmp:
            work = Path(tmp)
            video = _materialize(ctx, inputs.video_key, work / "video")
            track = read_track_csv(ctx.storage.get_bytes(inputs.track_key), inputs.track_source)
            config = DriveAnnotationConfig().with_camera(inputs.hfov_deg)
            out = annotate_drive(config, video, track, inputs.start_s, work / "out", progress)
            ctx.progress(0.9, "storing artifacts")
            names = [p.relative_to(out).as_posix() for p in sorted(out.rglob("*")) if p.is_file()]
            for name in names:
                ctx.write_artifact_file(name, out / name)
            report = json.loads((out / REPORT).read_text())
    except (JobCancelled, JobLeaseLost):
        raise
    except FramesError as exc:
        _finish_annotation(ctx, drive_id, {"error": str(exc)})
        raise JobFailed(str(exc)) from exc
    except Exception as exc:
        _finish_annotation(ctx, drive_id, {"error": f"{type(exc).__name__}: {exc}"})
        raise
    summary = _summary(report, names)
    _finish_annotation(ctx, drive_id, summary)
    return {k: v for k, v in summary.items() if k != "artifacts"}
