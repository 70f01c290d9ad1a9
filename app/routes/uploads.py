"""tus 1.0.0 server at /v1/uploads: the phone's resumable upload of a drive's files."""

import errno
import hashlib
import logging
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import session_scope
from app.deps import DeviceAuth, SessionDep, SessionFactoryDep, SettingsDep, StorageDep
from app.drives import get_drive, upload_read
from app.errors import Problem, problems
from app.ingest import finalize_upload
from app.jobs import JobQueue
from app.models import FileKind, Upload, UploadState, utcnow
from app.ratelimit import UploadRateLimit
from app.schemas import UploadRead
from app.storage import Storage, sha256_file
from app.tus import (
    CHECKSUM_ALGORITHMS,
    OFFSET_CONTENT_TYPE,
    RUNNING_SHA256,
    TUS_EXTENSIONS,
    TUS_VERSION,
    Checksum,
    check_sha256_hex,
    check_tus_resumable,
    http_date,
    is_upload_id,
    parse_checksum,
    parse_int_header,
    parse_metadata,
    partial_paths,
    safe_filename,
    stream_body_to_file,
    upload_lock,
)

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1/uploads", tags=["uploads"])

TusHeader = Annotated[str | None, Header(alias="Tus-Resumable")]


@dataclass
class TusWrite:
    """What the two routes that take bytes (creation-with-upload and PATCH) both read: the
    caller, where the bytes go, and the tus headers they share."""

    request: Request
    principal: DeviceAuth
    factory: SessionFactoryDep
    settings: SettingsDep
    storage: StorageDep
    tus_resumable: TusHeader = None
    upload_checksum: Annotated[str | None, Header(alias="Upload-Checksum")] = None
    content_type: Annotated[str | None, Header(alias="Content-Type")] = None

    @property
    def is_offset_stream(self) -> bool:
        """The body is upload bytes (tus' application/offset+octet-stream)."""
        return (self.content_type or "").split(";")[0].strip().lower() == OFFSET_CONTENT_TYPE


TusWriteDep = Annotated[TusWrite, Depends()]

GONE_STATES = {UploadState.terminated.value, UploadState.expired.value, UploadState.rejected.value}


def _capabilities(settings: Settings) -> dict[str, str]:
    return {
        "Tus-Version": TUS_VERSION,
        "Tus-Extension": TUS_EXTENSIONS,
        "Tus-Max-Size": str(settings.tus_max_size_bytes),
        "Tus-Checksum-Algorithm": ",".join(CHECKSUM_ALGORITHMS),
    }


@router.options("", status_code=204, summary="tus capabilities (no key needed)")
def tus_options(settings: SettingsDep) -> Response:
    return Response(status_code=204, headers=_capabilities(settings))


@router.options("/{upload_id}", status_code=204, summary="tus capabilities (no key needed)")
def tus_options_upload(upload_id: str, settings: SettingsDep) -> Response:
    return Response(status_code=204, headers=_capabilities(settings))


def _metadata_field(meta: dict[str, str], *names: str) -> str:
    for name in names:
        if meta.get(name):
            return meta[name]
    raise Problem(
        400,
        "missing_metadata",
        f"Upload-Metadata lacks {names[0]!r}.",
        fix="Send Upload-Metadata with drive_id, kind (video|gps), filename and sha256.",
        field=f"Upload-Metadata.{names[0]}",
    )


def _validate_creation(
    settings: Settings, length: int, meta: dict[str, str]
) -> tuple[str, str, str, str]:
    if length > settings.tus_max_size_bytes:
        raise Problem(
            413,
            "upload_too_large",
            f"Upload-Length {length} exceeds Tus-Max-Size {settings.tus_max_size_bytes}.",
            fix="Split the recording into shorter drives.",
            field="Upload-Length",
            headers={"Tus-Max-Size": str(settings.tus_max_size_bytes)},
        )
    if length == 0:
        raise Problem(
            400,
            "empty_file",
            "Upload-Length is 0: an empty file carries no drive data.",
            fix="Check the recording was saved before uploading it.",
            field="Upload-Length",
        )
    drive_id = _metadata_field(meta, "drive_id")
    kind = _metadata_field(meta, "kind")
    if kind not in {k.value for k in FileKind}:
        raise Problem(
            400,
            "invalid_kind",
            f"Upload-Metadata kind {kind!r} is not one of: video, gps.",
            fix="Send kind `video` for the camera file and `gps` for the GPS log.",
            field="Upload-Metadata.kind",
        )
    if kind == FileKind.gps.value and length > settings.gps_max_size_bytes:
        raise Problem(
            413,
            "gps_file_too_large",
            f"A {length}-byte GPS log exceeds the {settings.gps_max_size_bytes}-byte limit.",
            fix="Check that this is the GPS log and not the video (kind=video).",
            field="Upload-Length",
        )
    filename = safe_filename(_metadata_field(meta, "filename", "name"))
    sha256 = check_sha256_hex(_metadata_field(meta, "sha256"), "Upload-Metadata.sha256")
    return drive_id, kind, filename, sha256


def _create_row(
    factory: sessionmaker[Session],
    settings: Settings,
    fleet_id: str,
    fields: tuple[str, str, str, str],
    length: int,
    meta: dict[str, str],
) -> Upload:
    drive_id, kind, filename, sha256 = fields
    with session_scope(factory) as session:
        drive = get_drive(session, fleet_id, drive_id, field="Upload-Metadata.drive_id")
        upload = Upload(
            fleet_id=fleet_id,
            drive_id=drive.id,
            kind=kind,
            filename=filename,
            sha256=sha256,
            length_bytes=length,
            meta=meta,
            expires_at=utcnow() + timedelta(seconds=settings.upload_expiry_s),
        )
        session.add(upload)
        if drive.state == "created":
            drive.state = "uploading"
        session.flush()
        data_path = partial_paths(settings.resolved_upload_dir, upload.id)[0]
        data_path.parent.mkdir(parents=True, exist_ok=True)
        data_path.touch()
    return upload


# What the routes that take bytes may answer besides the shared problems: bad tus headers (400,
# 412), a size or body past the limits (413), a locked upload (423), a wrong checksum (460), a
# full disk (507), and, on the last byte, a file the ingest refuses (415, 422).
_WRITE_PROBLEMS = (400, 412, 413, 415, 423, 460, 507)


@router.post(
    "",
    status_code=201,
    summary="Create an upload (tus creation, creation-with-upload)",
    responses=problems(*_WRITE_PROBLEMS, 404),
    dependencies=[UploadRateLimit],
)
async def create_upload(
    write: TusWriteDep,
    upload_length: Annotated[str | None, Header(alias="Upload-Length")] = None,
    upload_defer_length: Annotated[str | None, Header(alias="Upload-Defer-Length")] = None,
    upload_metadata: Annotated[str | None, Header(alias="Upload-Metadata")] = None,
) -> Response:
    check_tus_resumable(write.tus_resumable)
    if upload_defer_length is not None:
        raise Problem(
            400,
            "defer_length_unsupported",
            "This server needs the size up front (creation-defer-length is not offered).",
            fix="Send Upload-Length with the file's size in bytes.",
            field="Upload-Defer-Length",
        )
    length = parse_int_header(upload_length, "Upload-Length")
    meta = parse_metadata(upload_metadata)
    fields = _validate_creation(write.settings, length, meta)
    checksum = parse_checksum(write.upload_checksum)
    upload = await run_in_threadpool(
        _create_row, write.factory, write.settings, write.principal.fleet_id, fields, length, meta
    )
    headers = {
        "Location": f"/v1/uploads/{upload.id}",
        "Upload-Expires": http_date(upload.expires_at),
    }
    if write.is_offset_stream:
        offset = await _receive(write, upload.id, 0, checksum)
        headers["Upload-Offset"] = str(offset)
    return Response(status_code=201, headers=headers)


def _load(session: Session, fleet_id: str, upload_id: str) -> Upload:
    upload = (
        session.scalar(select(Upload).where(Upload.id == upload_id, Upload.fleet_id == fleet_id))
        if is_upload_id(upload_id)
        else None
    )
    if upload is None:
        raise Problem(
            404,
            "upload_not_found",
            f"No upload {upload_id!r} in your fleet.",
            fix="Create a new upload with POST /v1/uploads.",
            field="upload_id",
        )
    return upload


def _gone(upload: Upload, state: str | None = None) -> Problem:
    state = state or upload.state
    reason = {
        UploadState.terminated.value: "was terminated",
        UploadState.expired.value: "expired before it was finished",
        UploadState.rejected.value: "was rejected: " + str((upload.error or {}).get("detail", "")),
    }[state]
    return Problem(
        410,
        "upload_gone",
        f"Upload {upload.id} {reason}.",
        fix="Create a new upload with POST /v1/uploads.",
        field="upload_id",
        extra={"upload_state": state},
    )


def _live(session: Session, fleet_id: str, upload_id: str) -> Upload:
    upload = _load(session, fleet_id, upload_id)
    if upload.state in GONE_STATES:
        raise _gone(upload)
    _check_not_expired(upload)
    return upload


def _check_not_expired(upload: Upload) -> None:
    # Refused at once; the sweeper marks the row expired and frees its bytes.
    if upload.state == UploadState.receiving.value and upload.expires_at <= utcnow():
        raise _gone(upload, UploadState.expired.value)


@router.head("/{upload_id}", summary="Offset of an upload (tus core)", responses=problems(410, 412))
def head_upload(
    upload_id: str,
    principal: DeviceAuth,
    session: SessionDep,
    tus_resumable: TusHeader = None,
) -> Response:
    check_tus_resumable(tus_resumable)
    upload = _live(session, principal.fleet_id, upload_id)
    headers = {
        "Upload-Offset": str(upload.offset_bytes),
        "Upload-Length": str(upload.length_bytes),
        "Cache-Control": "no-store",
    }
    if upload.state == UploadState.receiving.value:
        headers["Upload-Expires"] = http_date(upload.expires_at)
    return Response(status_code=200, headers=headers)


@router.get("/{upload_id}", response_model=UploadRead, summary="An upload's state as JSON")
def get_upload(upload_id: str, principal: DeviceAuth, session: SessionDep) -> UploadRead:
    return upload_read(_load(session, principal.fleet_id, upload_id))


@router.patch(
    "/{upload_id}",
    status_code=204,
    summary="Append bytes at Upload-Offset (tus core)",
    responses=problems(*_WRITE_PROBLEMS, 409, 410),
    dependencies=[UploadRateLimit],
)
async def patch_upload(
    upload_id: str,
    write: TusWriteDep,
    upload_offset: Annotated[str | None, Header(alias="Upload-Offset")] = None,
) -> Response:
    check_tus_resumable(write.tus_resumable)
    if not write.is_offset_stream:
        # tus 1.0.0 says SHOULD 415; tusd, the reference server, answers 400
        # (ERR_INVALID_CONTENT_TYPE), and tus clients treat the two alike.
        raise Problem(
            400,
            "wrong_content_type",
            f"PATCH needs Content-Type {OFFSET_CONTENT_TYPE}, not {write.content_type!r}.",
            fix=f"Send the raw bytes with Content-Type: {OFFSET_CONTENT_TYPE} (no multipart).",
            field="Content-Type",
        )
    offset = parse_int_header(upload_offset, "Upload-Offset")
    checksum = parse_checksum(write.upload_checksum)

    upload = await run_in_threadpool(
        _live_detached, write.factory, upload_id, write.principal.fleet_id
    )
    new_offset = await _receive(write, upload_id, offset, checksum, upload)
    expires = utcnow() + timedelta(seconds=write.settings.upload_expiry_s)
    return Response(
        status_code=204,
        headers={"Upload-Offset": str(new_offset), "Upload-Expires": http_date(expires)},
    )


async def _receive(
    write: TusWrite,
    upload_id: str,
    offset: int,
    checksum: Checksum | None,
    upload: Upload | None = None,
) -> int:
    """Append the body at `offset` under the upload's lock; finalize on the last byte.

    `upload`: the row as the caller just read it, if it did (one database round trip fewer).
    """
    request, factory, settings, storage = (
        write.request,
        write.factory,
        write.settings,
        write.storage,
    )
    root = settings.resolved_upload_dir
    data_path = partial_paths(root, upload_id)[0]
    # Checked before the lock too, so requests to finished uploads never recreate lock files.
    if upload is None:
        upload = await run_in_threadpool(_live_detached, factory, upload_id)
    if (done := _finished_offset(upload, offset)) is not None:
        return done
    with upload_lock(root, upload_id):
        # Read again under the lock: another PATCH may have moved it on meanwhile.
        upload = await run_in_threadpool(_live_detached, factory, upload_id)
        if (done := _finished_offset(upload, offset)) is not None:
            return done
        if offset != upload.offset_bytes:
            raise _offset_conflict(offset, upload.offset_bytes)
        remaining = upload.length_bytes - offset
        if settings.max_patch_bytes:
            remaining = min(remaining, settings.max_patch_bytes)
        cached = RUNNING_SHA256.get(upload_id)
        file_hash = cached[1].copy() if cached and cached[0] == offset else None
        if file_hash is None and offset == 0:
            file_hash = hashlib.sha256()
        patch_hash = checksum.new_hasher() if checksum else None
        hashers = [h for h in (file_hash, patch_hash) if h is not None]
        try:
            result = await stream_body_to_file(
                request.stream(), data_path, offset, remaining, hashers
            )
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            _truncate(data_path, offset)  # frees what this body took; the upload stays intact
            raise Problem(
                507,
                "insufficient_storage",
                "The server ran out of disk space while storing this chunk; none of it was kept.",
                fix=f"Retry later from Upload-Offset {offset}; the bytes before it are stored.",
                field="body",
                headers={"Upload-Offset": str(offset), "Retry-After": "60"},
            ) from exc

        if result.overflow:
            _truncate(data_path, offset)
            raise Problem(
                413,
                "body_exceeds_length",
                f"The body runs past Upload-Length ({upload.length_bytes} bytes).",
                fix="Send at most Upload-Length minus Upload-Offset bytes.",
                field="body",
            )
        kept = result.written_bytes
        # Nothing of an unverifiable (cut) or mismatching body is kept.
        if checksum is not None and (result.disconnected or _digest(patch_hash) != checksum.digest):
            _truncate(data_path, offset)
            if result.disconnected:
                return offset
            raise Problem(
                460,
                "checksum_mismatch",
                f"The body's {checksum.algorithm} does not match Upload-Checksum.",
                fix="Resend this chunk; the bytes were corrupted on the way.",
                field="Upload-Checksum",
            )
        new_offset = offset + kept
        if file_hash is not None:
            RUNNING_SHA256[upload_id] = (new_offset, file_hash)
        if new_offset == upload.length_bytes:
            # Offset and state change together: a HEAD never shows a full offset for an upload
            # that may still be rejected.
            jobs: JobQueue = request.app.state.jobs
            await run_in_threadpool(
                _complete, factory, settings, storage, jobs, upload_id, data_path
            )
        else:
            await run_in_threadpool(_save_offset, factory, settings, upload_id, new_offset)
        return new_offset


def _finished_offset(upload: Upload, offset: int) -> int | None:
    """The offset to report for a complete upload (a retried final PATCH), else None."""
    if upload.state != UploadState.complete.value:
        return None
    if offset != upload.length_bytes:
        raise _offset_conflict(offset, upload.length_bytes)
    return offset


def _digest(hasher: Any) -> bytes | None:
    return None if hasher is None else bytes(hasher.digest())


def _offset_conflict(sent: int, actual: int) -> Problem:
    return Problem(
        409,
        "offset_mismatch",
        f"Upload-Offset {sent} does not match the upload's offset {actual}.",
        fix="HEAD the upload for its current Upload-Offset and resume from there.",
        field="Upload-Offset",
        headers={"Upload-Offset": str(actual)},
    )


def _truncate(path: Path, size: int) -> None:
    with path.open("r+b") as f:
        f.truncate(size)
        f.flush()


def _live_detached(
    factory: sessionmaker[Session], upload_id: str, fleet_id: str | None = None
) -> Upload:
    """The upload in its own short transaction (none is held while bytes stream)."""
    with session_scope(factory) as session:
        upload = session.get(Upload, upload_id) if is_upload_id(upload_id) else None
        if upload is None or (fleet_id is not None and upload.fleet_id != fleet_id):
            upload = _load(session, fleet_id or "", upload_id)  # raises the 404
        if upload.state in GONE_STATES:
            raise _gone(upload)
        _check_not_expired(upload)
        session.expunge(upload)
        return upload


def _save_offset(
    factory: sessionmaker[Session], settings: Settings, upload_id: str, offset: int
) -> None:
    with session_scope(factory) as session:
        upload = session.get(Upload, upload_id)
        assert upload is not None
        upload.offset_bytes = offset
        upload.expires_at = utcnow() + timedelta(seconds=settings.upload_expiry_s)


def _complete(
    factory: sessionmaker[Session],
    settings: Settings,
    storage: Storage,
    jobs: JobQueue,
    upload_id: str,
    data_path: Path,
) -> None:
    cached = RUNNING_SHA256.pop(upload_id, None)
    with session_scope(factory) as session:
        upload = session.get(Upload, upload_id)
        assert upload is not None
        file_sha256 = (
            cached[1].hexdigest()
            if cached and cached[0] == upload.length_bytes
            else sha256_file(data_path)
        )
        try:
            finalize_upload(session, storage, settings, jobs, upload, data_path, file_sha256)
        except Problem as problem:
            session.rollback()
            upload = session.get(Upload, upload_id)
            assert upload is not None
            upload.state = UploadState.rejected.value
            upload.error = {"code": problem.code, "detail": problem.detail, "fix": problem.fix}
            session.commit()
            _discard_partial(settings, upload_id)
            raise
    # Kept on any other error, so a retried final PATCH can complete it.
    _discard_partial(settings, upload_id)


def _discard_partial(settings: Settings, upload_id: str) -> None:
    for path in partial_paths(settings.resolved_upload_dir, upload_id):
        path.unlink(missing_ok=True)


@router.delete(
    "/{upload_id}",
    status_code=204,
    summary="Terminate an upload (tus termination)",
    responses=problems(409, 410, 412, 423),
)
def terminate_upload(
    upload_id: str,
    principal: DeviceAuth,
    factory: SessionFactoryDep,
    settings: SettingsDep,
    tus_resumable: TusHeader = None,
) -> Response:
    check_tus_resumable(tus_resumable)
    root = settings.resolved_upload_dir
    _refuse_if_complete(_live_detached(factory, upload_id, principal.fleet_id))
    # Committed before the lock is released, so no PATCH can slip in and write again.
    with upload_lock(root, upload_id), session_scope(factory) as session:
        upload = _live(session, principal.fleet_id, upload_id)
        _refuse_if_complete(upload)
        upload.state = UploadState.terminated.value
    _discard_partial(settings, upload_id)
    RUNNING_SHA256.pop(upload_id, None)
    return Response(status_code=204)


def _refuse_if_complete(upload: Upload) -> None:
    if upload.state == UploadState.complete.value:
        raise Problem(
            409,
            "upload_complete",
            "This upload is complete; its file belongs to the drive now.",
            fix="Delete the drive (DELETE /v1/drives/{id}) to remove its files.",
            field="upload_id",
        )
