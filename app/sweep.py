"""Expiration: unfinished uploads past Upload-Expires are marked expired and their bytes freed."""

import logging
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.db import session_scope
from app.errors import Problem
from app.models import Upload, UploadState, utcnow
from app.tus import RUNNING_SHA256, partial_paths, upload_lock

log = logging.getLogger(__name__)


def sweep_expired_uploads(factory: sessionmaker[Session], upload_root: Path) -> int:
    """Expire every overdue upload not being written right now; return how many."""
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
    return swept
