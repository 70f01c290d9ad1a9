"""Completing an upload: verify, detect the type from magic bytes, validate, store by content.

Runs once the last byte of a tus upload arrived. A file that fails here is refused with a
problem+json; nothing already stored changes.
"""

import hashlib
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.dialects.postgresql import insert as postgresql_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from app.config import Settings
from app.errors import Problem
from app.jobkinds import annotate_drive_spec
from app.jobs import JobQueue
from app.models import Blob, Drive, DriveFile, DriveState, FileKind, Upload, UploadState
from app.storage import Storage, blob_key
from ml.gps import GpsError, sniff_gps_format
from ml.gps.sandbox import ParseLimits, gpmf_track_file, parse_gps_file
from ml.track import Track, write_track_csv
from ml.video import VideoError, VideoLimits, probe_video, sniff_video_container

SNIFF_BYTES = 64 * 1024
VIDEO_MEDIA_TYPES = {"mp4": "video/mp4", "matroska": "video/x-matroska"}
GPS_MEDIA_TYPES = {
    "gpx": "application/gpx+xml",
    "nmea": "text/x-nmea",
    "gpslogger_csv": "text/csv",
    "csv": "text/csv",
    "geojson": "application/geo+json",
    "exif_jpeg": "image/jpeg",
}
TRACK_MEDIA_TYPE = "text/csv; navloc=track"


def video_limits(settings: Settings) -> VideoLimits:
    return VideoLimits(
        max_width_px=settings.video_max_width_px,
        max_height_px=settings.video_max_height_px,
        max_duration_s=settings.video_max_duration_s,
        timeout_s=settings.probe_timeout_s,
        max_memory_mb=settings.probe_memory_mb,
    )


def gps_limits(settings: Settings) -> ParseLimits:
    # The video probe's limits: both bound one child parsing one untrusted upload.
    return ParseLimits(timeout_s=settings.probe_timeout_s, max_memory_mb=settings.probe_memory_mb)


def _content_problem(code: str, detail: str, fix: str, kind: str) -> Problem:
    return Problem(422, code, detail, fix=fix, field=f"file ({kind})")


_GPS_HINTS = {
    "exif_jpeg": " It is a geotagged photo, not a video: navloc takes the drive's video file.",
}


def _check_video(path: Path, head: bytes, settings: Settings) -> tuple[str, dict[str, object]]:
    container = sniff_video_container(head)
    if container is None:
        hint = (
            _GPS_HINTS.get(
                sniff_gps_format(head) or "", " It looks like a GPS file: upload it with kind=gps."
            )
            if sniff_gps_format(head)
            else ""
        )
        raise Problem(
            415,
            "not_a_video",
            f"The file does not start like an MP4 or Matroska video.{hint}",
            fix="Upload the camera's MP4 (H.264/HEVC) as kind=video.",
            field="file (video)",
        )
    try:
        info = probe_video(path, video_limits(settings))
    except VideoError as exc:
        raise _content_problem(exc.code, exc.detail, exc.fix, "video") from exc
    return VIDEO_MEDIA_TYPES.get(container, "video/" + container), info.to_json()


def _check_gps(path: Path, head: bytes, settings: Settings) -> tuple[str, Track]:
    fmt = sniff_gps_format(head)
    if fmt is None:
        hint = " It is a video: upload it with kind=video." if sniff_video_container(head) else ""
        raise Problem(
            415,
            "not_a_gps_file",
            f"The file is not GPX, NMEA 0183, CSV or GeoJSON.{hint}",
            fix="Upload the phone's GPS log in one of: GPX 1.0/1.1, NMEA (RMC/GGA), GPSLogger "
            "CSV, navloc CSV, GeoJSON.",
            field="file (gps)",
        )
    try:
        track = parse_gps_file(path, fmt, gps_limits(settings))
    except GpsError as exc:
        raise _content_problem(exc.code, exc.detail, exc.fix, "gps") from exc
    return GPS_MEDIA_TYPES[fmt], track


def _embedded_track(path: Path, settings: Settings) -> Track | None:
    """A GoPro video's own GPS; its telemetry comes from the client like any file (issue 19:
    a corrupt GPMF track was a 500)."""
    try:
        return gpmf_track_file(path, gps_limits(settings))
    except GpsError as exc:
        raise _content_problem(
            exc.code,
            f"the video's embedded GPS (GoPro GPMF): {exc.detail}",
            f"{exc.fix} Or upload the drive's GPS log (kind=gps) before the video.",
            "video",
        ) from exc


def _store_blob(
    session: Session, storage: Storage, sha256: str, size: int, media_type: str, src: Path | bytes
) -> Blob:
    """Content-addressed: the same bytes are stored once, whoever uploads them again."""
    blob = session.get(Blob, sha256)
    if blob is not None and storage.exists(blob.storage_key):
        return blob
    key = blob_key(sha256)
    if isinstance(src, bytes):
        storage.put_bytes(key, src)
    else:
        storage.put_file(key, src)
    if blob is None:
        # Two uploads of the same bytes finishing at once both found no row: a plain INSERT
        # made the second a 500 (UNIQUE blobs.sha256, bench/load.py). The loser's insert is a
        # no-op instead, and both use the one row.
        row = {"sha256": sha256, "size_bytes": size, "media_type": media_type, "storage_key": key}
        if session.get_bind().dialect.name == "postgresql":
            session.execute(postgresql_insert(Blob).values(**row).on_conflict_do_nothing())
        else:
            session.execute(sqlite_insert(Blob).values(**row).on_conflict_do_nothing())
        blob = session.get(Blob, sha256)
        assert blob is not None  # ours, or the one that won the race (committed before ours)
    return blob


def _set_track(session: Session, storage: Storage, drive: Drive, track: Track) -> None:
    data = write_track_csv(track)
    sha = hashlib.sha256(data).hexdigest()
    _store_blob(session, storage, sha, len(data), TRACK_MEDIA_TYPE, data)
    drive.track_sha256 = sha
    drive.track_points = len(track)
    drive.track_source = track.source_format


def refresh_drive_state(drive: Drive) -> None:
    """created -> uploading -> uploaded (a video plus a GPS track, embedded or separate)."""
    has_video = any(f.kind == FileKind.video.value for f in drive.files)
    if has_video and drive.track_sha256 is not None:
        drive.state = DriveState.uploaded.value
    elif drive.files or drive.uploads:
        drive.state = DriveState.uploading.value
    else:
        drive.state = DriveState.created.value


def gps_summary(track: Track) -> dict[str, object]:
    return {
        "format": track.source_format,
        "points": len(track),
        "start_t_s": float(track.t_s[0]),
        "end_t_s": float(track.t_s[-1]),
    }


def _enqueue_annotation(session: Session, jobs: JobQueue, drive: Drive) -> None:
    """The outbox: the job is recorded in the transaction that makes the drive `uploaded`."""
    jobs.enqueue(session, annotate_drive_spec(drive.fleet_id, drive.id, drive.track_sha256))


def finalize_upload(
    session: Session,
    storage: Storage,
    settings: Settings,
    jobs: JobQueue,
    upload: Upload,
    data_path: Path,
    file_sha256: str,
) -> DriveFile:
    if file_sha256 != upload.sha256:
        raise Problem(
            422,
            "sha256_mismatch",
            f"The received file hashes to {file_sha256}, not the sha256 given at creation.",
            fix="The bytes were corrupted or the metadata is wrong: create a new upload.",
            field="Upload-Metadata.sha256",
        )
    with data_path.open("rb") as f:
        head = f.read(SNIFF_BYTES)
    drive = upload.drive
    track: Track | None = None
    if upload.kind == FileKind.video.value:
        media_type, info = _check_video(data_path, head, settings)
        # Only a video with a telemetry stream (the probe saw GPMF's bin_data) can carry GPS:
        # a phone's MP4 then costs one sandbox child, not two (bench/load.py).
        no_track = drive.track_sha256 is None or drive.track_source == "gpmf"
        if no_track and info.get("has_data_stream"):
            track = _embedded_track(data_path, settings)
        if track is not None:
            info["embedded_gps"] = gps_summary(track)
    else:
        media_type, track = _check_gps(data_path, head, settings)
        info = gps_summary(track)

    _store_blob(session, storage, file_sha256, upload.length_bytes, media_type, data_path)
    drive_file = session.scalar(
        select(DriveFile).where(
            DriveFile.drive_id == drive.id,
            DriveFile.kind == upload.kind,
            DriveFile.blob_sha256 == file_sha256,
        )
    )
    if drive_file is None:
        drive_file = DriveFile(
            drive_id=drive.id,
            kind=upload.kind,
            filename=upload.filename,
            blob_sha256=file_sha256,
            size_bytes=upload.length_bytes,
            media_type=media_type,
            info=info,
        )
        drive.files.append(drive_file)
        session.flush()
    if track is not None:
        _set_track(session, storage, drive, track)
    upload.state = UploadState.complete.value
    upload.offset_bytes = upload.length_bytes
    upload.drive_file_id = drive_file.id
    was_uploaded = drive.state == DriveState.uploaded.value
    refresh_drive_state(drive)
    if drive.state == DriveState.uploaded.value and not was_uploaded:
        _enqueue_annotation(session, jobs, drive)
    return drive_file
