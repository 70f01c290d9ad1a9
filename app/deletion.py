"""Deleting drives and everything made from them (issue 19 #7).

A drive's data lives in more places than its rows: the blobs of its files (content-addressed,
so possibly shared with another drive), partial tus uploads, the artifacts of its annotate
jobs (frames, crops, labels, report, plot under jobs/<job id>/), the labels map builds refined
from it (a map version's `labels-<drive>.npz`), and copies of those in the trainer's local
cache. All of it goes. What cannot be taken back is marked instead: map versions built from
the drive need a rebuild, and models trained on it say they learned deleted data.

Rows go in the request's transaction; stored bytes go only after it commits (app.db.on_commit),
so a failed request never loses bytes whose rows remain. An annotate job still running refuses
the deletion (409): it would write the drive's frames again after they were removed; so does a
running map build of an area the drive's track touches: it read the drive at its start and
would record a version built from it, with its refined labels.
"""

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import delete, or_, select
from sqlalchemy.orm import Session

from app.areas import overlaps
from app.audit import record
from app.auth import Principal
from app.config import Settings
from app.db import on_commit
from app.errors import Problem
from app.jobkinds import MAP_BUILD
from app.models import (
    Area,
    Blob,
    Drive,
    DriveAnnotation,
    DriveFile,
    Job,
    JobArtifact,
    JobStatus,
    MapVersion,
    ModelVersion,
)
from app.runtime import BUILD_STATE_PREFIX, refined_labels_name
from app.storage import Storage
from app.tus import partial_paths
from ml.data.cache import FileCache

# Where app/tasks/train.py keeps its FileCache of frames and labels (under data_dir).
TRAIN_CACHE_PARTS = ("cache", "train")


@dataclass
class Deleted:
    """What a deletion removed and marked; counts of stored objects, ids of marked rows."""

    drive_ids: list[str] = field(default_factory=list)
    blobs_deleted: int = 0
    blobs_kept_shared: int = 0  # still used by a drive that remains (same content hash)
    annotations_deleted: int = 0
    jobs_deleted: int = 0
    objects_deleted: int = 0  # storage objects: blobs, job artifacts, refined labels
    maps_marked: list[str] = field(default_factory=list)  # map version ids
    models_marked: list[str] = field(default_factory=list)  # model version ids
    # (storage key, sha256) of everything to remove once the transaction commits
    keys: list[tuple[str, str]] = field(default_factory=list)
    partials: list[Path] = field(default_factory=list)


def _blob_still_used(session: Session, sha256: str, drive_id: str) -> bool:
    other_file = session.scalar(
        select(DriveFile.id).where(DriveFile.blob_sha256 == sha256, DriveFile.drive_id != drive_id)
    )
    other_track = session.scalar(
        select(Drive.id).where(Drive.track_sha256 == sha256, Drive.id != drive_id)
    )
    return other_file is not None or other_track is not None


def _drive_jobs(session: Session, drive: Drive) -> list[Job]:
    """The drive's own jobs (annotate.drive, and whichever job stored one of its annotation
    versions); refused while one runs (module docstring)."""
    annotating = select(DriveAnnotation.job_id).where(DriveAnnotation.drive_id == drive.id)
    jobs = list(
        session.scalars(select(Job).where(or_(Job.drive_id == drive.id, Job.id.in_(annotating))))
    )
    running = [j for j in jobs if j.status == JobStatus.running.value]
    if running:
        raise Problem(
            409,
            "drive_busy",
            f"Drive {drive.id!r} has a running {running[0].kind} job ({running[0].id}); "
            "deleting now would let it write the drive's frames again.",
            fix=f"Cancel it (POST /v1/jobs/{running[0].id}/cancel), wait until it stops, "
            "then delete again.",
            field="drive_id",
        )
    return jobs


def _no_map_build_reading(session: Session, drive: Drive) -> None:
    """409 while a map build that may have read the drive runs (module docstring)."""
    bounds = (drive.annotation or {}).get("bounds")
    if not bounds:
        return  # never annotated: no build reads it
    builds = session.scalars(
        select(Job).where(
            Job.fleet_id == drive.fleet_id,
            Job.kind == MAP_BUILD,
            Job.status == JobStatus.running.value,
        )
    )
    for job in builds:
        area = session.get(Area, str(job.payload.get("area_id", "")))
        if area is not None and overlaps(area, bounds):
            raise Problem(
                409,
                "map_build_running",
                f"Map build {job.id} of area {area.id!r} is running and may have read drive "
                f"{drive.id!r}; it would record a map version built from it.",
                fix=f"Wait until job {job.id} ends (GET /v1/jobs/{job.id}) or cancel it, then "
                "delete again; the map versions it made are then marked for a rebuild.",
                field="drive_id",
            )


def _job_artifacts(session: Session, drive: Drive, jobs: Sequence[Job], out: Deleted) -> None:
    job_ids = [j.id for j in jobs]
    annotations = list(
        session.scalars(select(DriveAnnotation).where(DriveAnnotation.drive_id == drive.id))
    )
    # Every annotation's job is among the drive's jobs, unless that row is gone; collect by
    # the annotation too so no stored version is missed.
    job_ids += [a.job_id for a in annotations if a.job_id and a.job_id not in job_ids]
    artifacts = list(session.scalars(select(JobArtifact).where(JobArtifact.job_id.in_(job_ids))))
    out.keys += [(a.storage_key, a.sha256) for a in artifacts]
    known = {a.storage_key for a in artifacts}
    out.keys += [
        (key, a.labels_sha256 if key == a.labels_key else "")
        for a in annotations
        for key in (a.labels_key, a.report_key)
        if key not in known
    ]
    out.annotations_deleted += len(annotations)
    for row in annotations:
        session.delete(row)
    session.execute(delete(JobArtifact).where(JobArtifact.job_id.in_(job_ids)))
    # By status in the DELETE itself: a queued job a worker claims meanwhile is not deleted
    # from under it (Postgres re-checks the row), and the count tells us so.
    gone = session.execute(
        delete(Job)
        .where(Job.id.in_([j.id for j in jobs]), Job.status != JobStatus.running.value)
        .execution_options(synchronize_session=False)
    ).rowcount  # type: ignore[attr-defined]
    if gone != len(jobs):
        raise Problem(
            409,
            "drive_busy",
            f"An annotate job of drive {drive.id!r} started while it was being deleted.",
            fix="Wait until the drive's job finishes (GET /v1/jobs), then delete again.",
            field="drive_id",
        )
    for job in jobs:
        session.expunge(job)
    out.jobs_deleted += len(jobs)


def _maps(session: Session, drive: Drive, out: Deleted) -> None:
    """Drop the labels map builds refined from the drive; mark versions built from it."""
    name = refined_labels_name(drive.id)
    versions = session.scalars(select(MapVersion).where(MapVersion.fleet_id == drive.fleet_id))
    for version in versions:
        entry = version.files.get(name)
        if entry is not None:
            out.keys.append((entry["storage_key"], entry["sha256"]))
            # A new dict: JSON columns only notice reassignment.
            version.files = {k: v for k, v in version.files.items() if k != name}
            if version.job_id:
                session.execute(
                    delete(JobArtifact).where(
                        JobArtifact.job_id == version.job_id, JobArtifact.name == name
                    )
                )
        if drive.id in version.drive_ids:
            # The build state (app.tasks.map_build) holds the drive's passes: it goes, and
            # the next build of the area starts from scratch, without the drive.
            state = [k for k in version.files if k.startswith(BUILD_STATE_PREFIX)]
            for key in state:
                entry = version.files[key]
                out.keys.append((entry["storage_key"], entry["sha256"]))
            version.files = {k: v for k, v in version.files.items() if k not in state}
            if version.job_id and state:
                session.execute(
                    delete(JobArtifact).where(
                        JobArtifact.job_id == version.job_id, JobArtifact.name.in_(state)
                    )
                )
            note = f"drive {drive.id} was deleted"
            version.needs_rebuild = True
            version.rebuild_reason = (
                f"{version.rebuild_reason}; {note}" if version.rebuild_reason else note
            )
            out.maps_marked.append(version.id)


def _models(session: Session, drive: Drive, out: Deleted) -> None:
    models = session.scalars(select(ModelVersion).where(ModelVersion.fleet_id == drive.fleet_id))
    for model in models:
        if drive.id in model.drive_ids and drive.id not in model.trained_on_deleted_drives:
            model.trained_on_deleted_drives = [*model.trained_on_deleted_drives, drive.id]
            out.models_marked.append(model.id)


def _delete_one(
    session: Session, upload_root: Path, drive: Drive, actor: Principal, out: Deleted
) -> None:
    before = (len(out.keys), out.annotations_deleted, out.jobs_deleted)
    jobs = _drive_jobs(session, drive)
    _no_map_build_reading(session, drive)
    _job_artifacts(session, drive, jobs, out)
    _maps(session, drive, out)
    _models(session, drive, out)
    shas = {f.blob_sha256 for f in drive.files}
    if drive.track_sha256:
        shas.add(drive.track_sha256)
    orphans = [s for s in shas if not _blob_still_used(session, s, drive.id)]
    out.blobs_kept_shared += len(shas) - len(orphans)
    out.partials += [p for u in drive.uploads for p in partial_paths(upload_root, u.id)]
    session.delete(drive)
    session.flush()
    blobs = session.scalars(select(Blob).where(Blob.sha256.in_(orphans))).all()
    out.keys += [(b.storage_key, b.sha256) for b in blobs]
    out.blobs_deleted += len(blobs)
    for blob in blobs:
        session.delete(blob)
    session.flush()
    out.drive_ids.append(drive.id)
    record(
        session,
        actor,
        "drive.delete",
        "drive",
        drive.id,
        {
            "device_id": drive.device_id,
            "objects_deleted": len(out.keys) - before[0],
            "annotations_deleted": out.annotations_deleted - before[1],
            "jobs_deleted": out.jobs_deleted - before[2],
        },
    )


def delete_drives(
    session: Session,
    storage: Storage,
    settings: Settings,
    drives: Sequence[Drive],
    actor: Principal,
) -> Deleted:
    """Delete the drives and all made from them (module docstring), one audit entry each.

    One after the other, flushing between: a blob shared only among these drives is kept
    while another of them still holds it and goes with the last one.
    """
    out = Deleted()
    upload_root = settings.resolved_upload_dir
    for drive in drives:
        _delete_one(session, upload_root, drive, actor, out)
    out.objects_deleted = len({key for key, _ in out.keys})
    keys = list(dict.fromkeys(out.keys))
    partials = list(out.partials)
    cache_root = settings.data_dir.joinpath(*TRAIN_CACHE_PARTS)

    def _remove_files() -> None:
        for key, _ in keys:
            storage.delete(key)
        for path in partials:
            path.unlink(missing_ok=True)
        _evict_cached(cache_root, keys)

    on_commit(session, _remove_files)
    return out


def _evict_cached(cache_root: Path, keys: Sequence[tuple[str, str]]) -> None:
    """The trainer's local copies of the removed files (this machine's cache only)."""
    if not cache_root.is_dir():
        return

    def no_fetch(key: str, dest: Path) -> None:
        raise FileNotFoundError(key)

    cache = FileCache(cache_root, 1, no_fetch)
    for key, sha256 in keys:
        if sha256:
            cache.path_for(key, sha256).unlink(missing_ok=True)
