"""Two uploads of the same bytes finishing at once (found by bench/load.py, issue 19 part 5):
both found no blob row, both stored the bytes, both inserted the row, and the second insert
broke UNIQUE(blobs.sha256): a 500 to that phone. Here the race is exact, not left to timing:
the other upload commits its row while this one writes the bytes, between its check for the
row and its insert. Runs on SQLite and on PostgreSQL (NAVLOC_TEST_DATABASE_URL)."""

import hashlib
import os
from pathlib import Path

from sqlalchemy import func, select

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.ingest import _store_blob
from app.models import Blob
from app.storage import LocalStorage

MEDIA_TYPE = "application/octet-stream"


class StorageWithARival(LocalStorage):
    """The real local store; `rival` (the other upload) runs once while this one writes."""

    def __init__(self, root: Path, rival: object) -> None:
        super().__init__(root)
        self.rival = rival

    def put_bytes(self, key: str, data: bytes) -> None:
        super().put_bytes(key, data)
        rival, self.rival = self.rival, None
        if callable(rival):
            rival()


def test_same_bytes_finishing_together_share_one_blob(settings: Settings, tmp_path: Path) -> None:
    engine = make_engine(settings.resolved_database_url)
    factory = make_sessionmaker(engine)
    data = os.urandom(4096)
    sha256 = hashlib.sha256(data).hexdigest()
    root = tmp_path / "blobs"

    def other_upload() -> None:
        with session_scope(factory) as other:
            _store_blob(other, LocalStorage(root), sha256, len(data), MEDIA_TYPE, data)

    try:
        with session_scope(factory) as session:
            blob = _store_blob(
                session, StorageWithARival(root, other_upload), sha256, len(data), MEDIA_TYPE, data
            )
            assert blob.sha256 == sha256
            assert blob.size_bytes == len(data)
        with session_scope(factory) as session:
            rows = session.scalar(select(func.count()).where(Blob.sha256 == sha256))
            assert rows == 1
        assert LocalStorage(root).exists(blob.storage_key)
    finally:
        engine.dispose()
