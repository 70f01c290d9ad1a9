"""Small helpers every handler shares: local copies of blobs and stored version files."""

import hashlib
import shutil
from pathlib import Path
from typing import Any

from app.jobs import JobContext

NPZ_MEDIA_TYPE = "application/octet-stream"


def materialize(ctx: JobContext, key: str, dest: Path) -> Path:
    """A local copy to decode from, whichever store holds the bytes."""
    with ctx.storage.open_read(key) as src, dest.open("wb") as out:
        shutil.copyfileobj(src, out, 1 << 20)
    return dest


def version_file(ctx: JobContext, name: str, data: bytes, media_type: str) -> dict[str, Any]:
    """Store `data` as the job's artifact `name`; its key, hash, size and type for a row."""
    return {
        "storage_key": ctx.write_artifact(name, data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "size_bytes": len(data),
        "media_type": media_type,
    }
