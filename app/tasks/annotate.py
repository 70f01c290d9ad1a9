"""`annotate.drive`: labels, training frames, report and plot of one uploaded drive (issue 5)."""

import dataclasses
import json
import math
import posixpath
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import areas
from app.db import session_scope
from app.drives import latest_annotation
from app.jobkinds import ANNOTATE_DRIVE, map_build_spec
from app.jobs import JobCancelled, JobContext, JobFailed, JobLeaseLost, job_handler
from app.models import Area, Blob, Drive, DriveAnnotation, DriveState, FileKind, Fleet
from app.storage import sha256_file
from app.tasks.common import materialize
from ml.data.frames import META
from ml.drive_annotation import FRAMES, LABELS, REPORT, DriveAnnotationConfig, annotate_drive
from ml.frames import FramesError
from ml.privacy import PrivacyConfig
from ml.track import Track, read_track_csv


@dataclass(frozen=True)
class _DriveInputs:
    video_key: str
    track_key: str
    track_source: str
    start_s: float
    hfov_deg: float
    blur_frames: bool  # the fleet's privacy setting when the job started (issue 19.6)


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
        fleet = session.get(Fleet, drive.fleet_id)
        return _DriveInputs(
            video_key=video_blob.storage_key,
            track_key=track_blob.storage_key,
            track_source=drive.track_source or "csv",
            start_s=drive.started_at.timestamp(),
            hfov_deg=_hfov_deg(drive.camera),
            # Blurring unless the fleet turned it off: a missing row is no opt-out.
            blur_frames=fleet is None or fleet.blur_frames,
        )


@dataclass(frozen=True)
class StoredAnnotation:
    """Where an annotation's files went: storage keys by their name under out_dir."""

    keys: dict[str, str]
    labels_sha256: str
    report: dict[str, Any]


def _finish_annotation(
    ctx: JobContext, drive_id: str, summary: dict[str, Any], stored: StoredAnnotation | None = None
) -> None:
    with session_scope(ctx.factory) as session:
        drive = session.get(Drive, drive_id)
        if drive is not None:
            failed = "error" in summary
            drive.state = (DriveState.failed if failed else DriveState.annotated).value
            drive.annotation = {"job_id": ctx.job_id, "attempt": ctx.attempt, **summary}
            if stored is not None:
                add_annotation_row(session, ctx.job_id, drive_id, stored)


def add_annotation_row(
    session: Session, job_id: str, drive_id: str, stored: StoredAnnotation
) -> None:
    """The annotation's version n+1, unless version n is this very one (a retried job
    stores the same files under the same keys again)."""
    latest = latest_annotation(session, drive_id)
    input_key = str(stored.report["input_key"])
    if (
        latest is not None
        and latest.job_id == job_id
        and latest.input_key == input_key
        and latest.labels_sha256 == stored.labels_sha256
    ):
        return
    frames = stored.report["config"]["frames"]
    session.add(
        DriveAnnotation(
            drive_id=drive_id,
            version=latest.version + 1 if latest is not None else 1,
            job_id=job_id,
            # The frames folder's files lie under one prefix: its meta.json's folder.
            frames_key=posixpath.dirname(stored.keys[f"{FRAMES}/{META}"]),
            labels_key=stored.keys[LABELS],
            labels_sha256=stored.labels_sha256,
            report_key=stored.keys[REPORT],
            frame_count=int(stored.report["frames"]["frames_sampled"]),
            sample_fps=float(frames["sample_fps"]),
            sizes={"rgb_px": frames["rgb_sizes_px"], "gray_px": frames["gray_size_px"]},
            input_key=input_key,
            config=stored.report["config"],
        )
    )
    session.flush()


def _track_bounds(track: Track) -> dict[str, float]:
    return {
        "min_lat": float(track.lat_deg.min()),
        "min_lon": float(track.lon_deg.min()),
        "max_lat": float(track.lat_deg.max()),
        "max_lon": float(track.lon_deg.max()),
    }


def annotation_config(hfov_deg: float, blur_frames: bool) -> DriveAnnotationConfig:
    """The annotation's config for a camera and the fleet's privacy setting."""
    config = DriveAnnotationConfig().with_camera(hfov_deg)
    privacy = PrivacyConfig() if blur_frames else None
    return dataclasses.replace(config, frames=dataclasses.replace(config.frames, privacy=privacy))


def _privacy_summary(frames_dir: Path) -> dict[str, Any]:
    """How many faces and plates were blurred in the drive's frames (from their meta.json)."""
    privacy = json.loads((frames_dir / META).read_text()).get("privacy")
    if privacy is None:
        return {"blurred": False}
    keys = ("faces", "plates", "frames_with_boxes", "frames_searched", "detect_ms_per_frame")
    return {"blurred": True, **{k: privacy[k] for k in keys}}


def _summary(
    report: dict[str, Any], artifacts: list[str], track: Track, privacy: dict[str, Any]
) -> dict[str, Any]:
    sync = report["sync"]
    return {
        "bounds": _track_bounds(track),
        "clock_offset_s": sync["offset_s"],
        "clock_offset_applied_s": sync["applied_offset_s"],
        "clock_offset_confident": sync["confident"],
        "clock_offset_reason": sync["reason"],
        "frames": report["frames"]["frames_sampled"],
        "frames_labelled": report["n_frames_state_valid"],
        "frames_future_valid": report["n_frames_future_valid"],
        "dropped_fixes": report["dropped"],
        "privacy": privacy,
        "artifacts": artifacts,
    }


@job_handler(ANNOTATE_DRIVE)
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
            video = materialize(ctx, inputs.video_key, work / "video")
            track = read_track_csv(ctx.storage.get_bytes(inputs.track_key), inputs.track_source)
            config = annotation_config(inputs.hfov_deg, inputs.blur_frames)
            out = annotate_drive(config, video, track, inputs.start_s, work / "out", progress)
            ctx.progress(0.9, "storing artifacts")
            names = [p.relative_to(out).as_posix() for p in sorted(out.rglob("*")) if p.is_file()]
            keys = {name: ctx.write_artifact_file(name, out / name) for name in names}
            report = json.loads((out / REPORT).read_text())
            stored = StoredAnnotation(keys, sha256_file(out / LABELS), report)
            privacy = _privacy_summary(out / FRAMES)
    except (JobCancelled, JobLeaseLost):
        raise
    except FramesError as exc:
        _finish_annotation(ctx, drive_id, {"error": str(exc)})
        raise JobFailed(str(exc)) from exc
    except Exception as exc:
        _finish_annotation(ctx, drive_id, {"error": f"{type(exc).__name__}: {exc}"})
        raise
    summary = _summary(report, names, track, privacy)
    _finish_annotation(ctx, drive_id, summary, stored)
    _chain_map_builds(ctx, summary["bounds"])
    return {k: v for k, v in summary.items() if k != "artifacts"}


def _chain_map_builds(ctx: JobContext, bounds: dict[str, float]) -> None:
    """Every area this drive touches gets a rebuild; the concurrency key debounces a burst of
    uploads into one waiting build."""
    with session_scope(ctx.factory) as session:
        fleet_areas = session.scalars(select(Area).where(Area.fleet_id == ctx.fleet_id)).all()
        for area in fleet_areas:
            if areas.overlaps(area, bounds):
                ctx.enqueue(map_build_spec(ctx.fleet_id, area.id, parent_id=ctx.job_id))
