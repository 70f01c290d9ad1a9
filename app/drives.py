"""Drive rows and their blobs: lookup scoped to a fleet, annotations and their best labels,
read models, list cursors (deletion is app/deletion.py)."""

import base64
import binascii
import json
import mimetypes
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, selectinload

from app.errors import Problem
from app.models import (
    AuditEntry,
    Drive,
    DriveAnnotation,
    Job,
    JobArtifact,
    MapVersion,
    Upload,
    UploadState,
)
from app.runtime import refined_labels_name
from app.schemas import (
    AnnotationFileRead,
    DriveAnnotationRead,
    DriveFileRead,
    DriveRead,
    RefinedLabelsRead,
    TrackSummary,
    UploadRead,
)
from ml.data.labels import LabelsRef, RefinedLabelsRef, best_labels, usable_refined


def get_drive(session: Session, fleet_id: str, drive_id: str, *, field: str = "drive_id") -> Drive:
    """The drive, or 404 — also for another fleet's drive, so ids leak nothing."""
    drive = session.scalar(
        select(Drive)
        .where(Drive.id == drive_id, Drive.fleet_id == fleet_id)
        .options(selectinload(Drive.files), selectinload(Drive.uploads))
    )
    if drive is None:
        raise Problem(
            404,
            "drive_not_found",
            f"No drive {drive_id!r} in your fleet.",
            fix="Create the drive first with POST /v1/drives and use the id it returns.",
            field=field,
        )
    return drive


def latest_annotations(session: Session, drive_ids: Sequence[str]) -> dict[str, DriveAnnotation]:
    """Each drive's newest annotation row (drives never annotated are left out)."""
    if not drive_ids:
        return {}
    rows = session.scalars(
        select(DriveAnnotation)
        .where(DriveAnnotation.drive_id.in_(list(drive_ids)))
        .order_by(DriveAnnotation.drive_id, DriveAnnotation.version)
    )
    return {row.drive_id: row for row in rows}  # the later version of a drive wins


def latest_annotation(session: Session, drive_id: str) -> DriveAnnotation | None:
    return session.scalars(
        select(DriveAnnotation)
        .where(DriveAnnotation.drive_id == drive_id)
        .order_by(DriveAnnotation.version.desc())
        .limit(1)
    ).first()


@dataclass(frozen=True)
class Annotation:
    """A drive's latest successful annotation: its row, its job's artifacts, its GPS-only
    labels and the labels that active map versions refined from some labels of the drive."""

    row: DriveAnnotation
    artifacts: dict[str, JobArtifact]
    gps: LabelsRef
    refined: list[RefinedLabelsRef]

    @property
    def usable_refined(self) -> list[RefinedLabelsRef]:
        """The refined labels that may stand for the drive's, best first."""
        return usable_refined(self.gps, self.refined)

    @property
    def best_labels(self) -> LabelsRef | RefinedLabelsRef:
        """The one rule (ml.data.labels): refined by an active map where current, else GPS."""
        return best_labels(self.gps, self.refined)


def labels_source(ref: LabelsRef | RefinedLabelsRef) -> str:
    """How a served labels file was made, as the Navloc-Labels-Source header says it."""
    if isinstance(ref, RefinedLabelsRef):
        return f"map; area={ref.area_id}; version={ref.map_version}"
    return "gps"


def _refined_refs(session: Session, drive: Drive) -> list[RefinedLabelsRef]:
    """Labels of the drive refined by its fleet's active map versions (current or not)."""
    name = refined_labels_name(drive.id)
    versions = session.scalars(
        select(MapVersion).where(MapVersion.fleet_id == drive.fleet_id, MapVersion.active.is_(True))
    ).all()
    return [
        RefinedLabelsRef(
            key=entry["storage_key"],
            sha256=entry["sha256"],
            area_id=v.area_id,
            map_version=v.version,
            active=v.active,
            source_sha256=str(entry.get("source_sha256") or ""),
            frames_refined=int(entry.get("frames_refined", 0)),
        )
        for v in versions
        if (entry := v.files.get(name)) is not None
    ]


def find_annotation(session: Session, drive: Drive) -> Annotation | None:
    """The drive's annotation, or None while it has none (never annotated, or the latest
    annotation failed: its labels may no longer match the drive's files)."""
    row = latest_annotation(session, drive.id)
    if row is None or "error" in (drive.annotation or {}):
        return None
    artifacts = {}
    if row.job_id:
        artifacts = {
            a.name: a
            for a in session.scalars(select(JobArtifact).where(JobArtifact.job_id == row.job_id))
        }
    gps = LabelsRef(row.labels_key, row.labels_sha256)
    return Annotation(row, artifacts, gps, _refined_refs(session, drive))


def get_annotation(session: Session, drive: Drive) -> Annotation:
    """The drive's annotation, or 409 while it has none (not yet annotated, or it failed)."""
    found = find_annotation(session, drive)
    if found is None:
        summary = drive.annotation or {}
        raise Problem(
            409,
            "drive_not_annotated",
            f"Drive {drive.id!r} has no annotation yet (state {drive.state}"
            + (f": {summary['error']}" if "error" in summary else "")
            + ").",
            fix="Wait until the drive is `annotated` (GET /v1/drives/{id}), or retry its "
            "failed annotate.drive job (POST /v1/jobs/{job_id}/retry).",
            field="drive_id",
        )
    return found


def media_type(name: str) -> str:
    return mimetypes.guess_type(name)[0] or "application/octet-stream"


def annotation_read(drive: Drive, found: Annotation) -> DriveAnnotationRead:
    name = refined_labels_name(drive.id)
    usable = found.usable_refined
    return DriveAnnotationRead(
        drive_id=drive.id,
        job_id=found.row.job_id or "",
        summary=drive.annotation or {},
        files=[
            AnnotationFileRead(
                name=a.name, size_bytes=a.size_bytes, sha256=a.sha256, media_type=media_type(a.name)
            )
            for _, a in sorted(found.artifacts.items())
        ],
        refined_labels=[
            RefinedLabelsRead(
                area_id=r.area_id,
                version=r.map_version,
                frames_refined=r.frames_refined,
                url=f"/v1/areas/{r.area_id}/maps/{r.map_version}/{name}",
            )
            for r in usable
        ],
        labels_source="map" if usable else "gps",
    )


def upload_read(upload: Upload) -> UploadRead:
    live = upload.state == UploadState.receiving.value
    return UploadRead(
        id=upload.id,
        kind=upload.kind,
        filename=upload.filename,
        state=upload.state,
        offset_bytes=upload.offset_bytes,
        length_bytes=upload.length_bytes,
        progress=upload.offset_bytes / upload.length_bytes if upload.length_bytes else 0.0,
        sha256=upload.sha256,
        error=upload.error,
        expires_at=upload.expires_at if live else None,
        url=f"/v1/uploads/{upload.id}",
    )


def drive_read(drive: Drive) -> DriveRead:
    track = None
    if drive.track_sha256 is not None:
        track = TrackSummary(
            sha256=drive.track_sha256,
            points=drive.track_points or 0,
            source=drive.track_source or "",
        )
    return DriveRead(
        id=drive.id,
        fleet_id=drive.fleet_id,
        device_id=drive.device_id,
        started_at=drive.started_at,
        camera=drive.camera,
        labels=drive.labels,
        state=drive.state,
        files=[DriveFileRead.model_validate(f) for f in drive.files],
        uploads=[upload_read(u) for u in drive.uploads],
        track=track,
        annotation=drive.annotation,
        created_at=drive.created_at,
        updated_at=drive.updated_at,
    )


def encode_cursor(row: Drive | Job | AuditEntry) -> str:
    raw = json.dumps([row.created_at.isoformat(), row.id]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[datetime, str]:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        created_iso, drive_id = json.loads(raw)
        created_at = datetime.fromisoformat(created_iso)
        if created_at.tzinfo is None or not isinstance(drive_id, str):
            raise ValueError("not a cursor this server issued")
        return created_at, drive_id
    except (binascii.Error, ValueError, TypeError) as exc:
        raise Problem(
            400,
            "invalid_cursor",
            "The cursor is not one this server issued.",
            fix="Pass back `next_cursor` from the previous page unchanged, or omit it.",
            field="cursor",
        ) from exc
