"""Expiration: unfinished uploads past Upload-Expires are marked expired and their bytes freed.

The same sweep also frees partial files that no unfinished upload owns: a process killed
between committing an upload's completion (or rejection, termination) and unlinking its
partial file leaves one behind, and nothing else would ever remove it (issue 19).
"""

import logging
import time
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.db import session_scope
from app.errors import Problem
from app.models import Upload, UploadState, utcnow
from app.tus import RUNNING_SHA256, is_upload_id, partial_paths, upload_lock

log = logging.getLogger(__name__)

# A partial file younger than this is left alone even without its row: creation touches the
# file inside the transaction that inserts the row, before that row is visible here.
ORPHAN_GRACE_S = 600.0


def sweep_expired_uploads(factory: sessionmaker[Session], upload_root: Path) -> int:
    """Expire every overdue upload not being written right now; return how many.

    Orphaned partial files (see the module docstring) are removed too, and logged.
    """
    with session_scope(factory) as session:
        overdue = session.scalars(
            select(Upload.id).where(
                Upload.state == UploadState.receiving.value, Upload.expires_at <= utcnow()
            )
        ).all()
    swept = 0
    for upload_id in overdue:
        try:
            with upload_lock(upload_root, upload_id), session_scope(factory) as session:
                upload = session.get(Upload, upload_id)
                # Re-checked under the lock: a PATCH may have extended it meanwhile.
                if upload is None or upload.state != UploadState.receiving.value:
                    continue
                if upload.expires_at > utcnow():
                    continue
                upload.state = UploadState.expired.value
                session.flush()
                for path in partial_paths(upload_root, upload_id):
                    path.unlink(missing_ok=True)
                RUNNING_SHA256.pop(upload_id, None)
                swept += 1
        except Problem:
            continue  # locked by a live PATCH: not expired after all
    if swept:
        log.info("expired %d unfinished uploads", swept)
    orphans = sweep_orphan_partials(factory, upload_root)
    if orphans:
        log.info("removed the partial files of %d finished or unknown uploads", orphans)
    return swept


def sweep_orphan_partials(
    factory: sessionmaker[Session], upload_root: Path, grace_s: float = ORPHAN_GRACE_S
) -> int:
    """Remove partial and lock files of uploads that are not receiving; return how many
    uploads had some. Files not named like an upload's are not ours and are left alone."""
    cutoff = time.time() - grace_s
    candidates: dict[str, list[Path]] = {}
    for path in upload_root.glob("*/*"):
        if path.suffix in (".part", ".lock") and is_upload_id(path.stem):
            try:
                if path.stat().st_mtime <= cutoff:
                    candidates.setdefault(path.stem, []).append(path)
            except FileNotFoundError:
                continue  # removed meanwhile by its own request
    removed = 0
    for upload_id in candidates:
        try:
            with upload_lock(upload_root, upload_id), session_scope(factory) as session:
                upload = session.get(Upload, upload_id)
                if upload is not None and upload.state == UploadState.receiving.value:
                    continue  # a live upload: its bytes are kept until it expires
                for path in partial_paths(upload_root, upload_id):
                    path.unlink(missing_ok=True)
                RUNNING_SHA256.pop(upload_id, None)
                removed += 1
        except Problem:
            continue  # a request holds it right now
    return removed
