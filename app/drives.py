"""Drive rows and their blobs: lookup scoped to a fleet, read models, deletion."""

import base64
import binascii
import json
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, selectinload

from app.db import on_commit
from app.errors import Problem
from app.models import Blob, Drive, DriveFile, Job, Upload, UploadState
from app.schemas import DriveFileRead, DriveRead, TrackSummary, UploadRead
from app.storage import Storage
from app.tus import partial_paths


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


def encode_cursor(row: Drive | Job) -> str:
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


def _blob_still_used(session: Session, sha256: str, drive_id: str) -> bool:
    other_file = session.scalar(
        select(DriveFile.id).where(DriveFile.blob_sha256 == sha256, DriveFile.drive_id != drive_id)
    )
    other_track = session.scalar(
        select(Drive.id).where(Drive.track_sha256 == sha256, Drive.id != drive_id)
    )
    return other_file is not None or other_track is not None


def delete_drive(session: Session, storage: Storage, upload_dir_root: str, drive: Drive) -> None:
    """Remove the drive's rows, its partial uploads and every blob no other drive references.

    Files go only after the commit, so a failed request never loses stored bytes.
    """
    shas = {f.blob_sha256 for f in drive.files}
    if drive.track_sha256:
        shas.add(drive.track_sha256)
    orphans = [s for s in shas if not _blob_still_used(session, s, drive.id)]
    partials = [p for u in drive.uploads for p in partial_paths(upload_dir_root, u.id)]
    session.delete(drive)
    session.flush()
    blobs = session.scalars(select(Blob).where(Blob.sha256.in_(orphans))).all()
    keys = [b.storage_key for b in blobs]
    for blob in blobs:
        session.delete(blob)
    session.flush()

    def _remove_files() -> None:
        for key in keys:
            storage.delete(key)
        for path in partials:
            path.unlink(missing_ok=True)

    on_commit(session, _remove_files)
