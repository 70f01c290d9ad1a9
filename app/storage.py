"""Blob storage behind one small protocol: the local filesystem (default) or S3-compatible."""

import hashlib
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, Protocol
from urllib.parse import urlparse
from urllib.request import url2pathname

if TYPE_CHECKING:
    from app.config import Settings


class Storage(Protocol):
    """Keys are '/'-separated relative paths; writes are atomic (never half an object).

    Every backend: a missing key raises FileNotFoundError from get_bytes and open_read, exists()
    says False and delete() is a no-op; a key that escapes the store raises ValueError.
    """

    def put_file(self, key: str, src: Path) -> None: ...
    def put_bytes(self, key: str, data: bytes) -> None: ...
    def get_bytes(self, key: str) -> bytes: ...
    def open_read(self, key: str) -> BinaryIO: ...
    def exists(self, key: str) -> bool: ...
    def delete(self, key: str) -> None: ...


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file, read in 1 MiB pieces (never the whole file in memory)."""
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def blob_key(sha256_hex: str) -> str:
    """Content address: fan out by the first bytes so no directory grows huge."""
    return f"sha256/{sha256_hex[:2]}/{sha256_hex[2:4]}/{sha256_hex}"


class LocalStorage:
    def __init__(self, root: Path) -> None:
        self.root = root.resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        path = (self.root / key).resolve()
        if not path.is_relative_to(self.root):
            raise ValueError(f"storage key escapes the store: {key!r}")
        return path

    def put_file(self, key: str, src: Path) -> None:
        dest = self._path(key)

        def write() -> None:
            tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
            try:
                # Same filesystem: a hard link costs nothing; otherwise copy, then rename.
                os.link(src, tmp)
            except OSError:
                shutil.copyfile(src, tmp)
            os.replace(tmp, dest)

        self._write_into_folder(dest, write)

    def put_bytes(self, key: str, data: bytes) -> None:
        dest = self._path(key)

        def write() -> None:
            fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.")
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, dest)

        self._write_into_folder(dest, write)

    def _write_into_folder(self, dest: Path, write: Callable[[], None]) -> None:
        # delete() removes the folders it leaves empty, so one may vanish between this mkdir
        # and the write (another blob in the same fan-out folder): make it again and retry.
        for attempt in range(3):
            dest.parent.mkdir(parents=True, exist_ok=True)
            try:
                write()
                return
            except FileNotFoundError:
                if attempt == 2 or dest.parent.is_dir():
                    raise  # not the folder: the source file itself is missing

    def get_bytes(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def open_read(self, key: str) -> BinaryIO:
        return self._path(key).open("rb")

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def delete(self, key: str) -> None:
        path = self._path(key)
        path.unlink(missing_ok=True)
        # The folders it leaves empty go too, up to the root: deleting a fleet's drives must
        # not leave a tree of empty folders behind (named after its drives and jobs).
        for folder in path.parents:
            if folder == self.root or not folder.is_relative_to(self.root):
                break
            try:
                folder.rmdir()
            except OSError:  # not empty, or already gone
                break


def make_storage(
    url: str,
    *,
    s3_endpoint_url: str = "",
    s3_region: str = "us-east-1",
    s3_access_key_id: str = "",
    s3_secret_access_key: str = "",
) -> Storage:
    """file:///path (or a bare path) or s3://bucket/prefix. Empty S3 credentials fall back to
    boto3's chain (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, ~/.aws, instance roles)."""
    parsed = urlparse(url)
    if parsed.scheme == "file":
        return LocalStorage(Path(url2pathname(parsed.path)))
    if parsed.scheme == "" and url:
        return LocalStorage(Path(url))
    if parsed.scheme == "s3":
        # Imported here so the embedded default never loads boto3.
        from app.storage_s3 import S3Storage

        return S3Storage.from_url(
            url,
            s3_endpoint_url or None,
            s3_region,
            access_key_id=s3_access_key_id or None,
            secret_access_key=s3_secret_access_key or None,
        )
    raise ValueError(
        f"NAVLOC_STORAGE_URL {url!r}: unsupported scheme {parsed.scheme!r}; "
        "use file:///path or s3://bucket/prefix"
    )


def storage_from_settings(settings: "Settings") -> Storage:
    """The one place the API and the workers turn Settings into a Storage."""
    return make_storage(
        settings.resolved_storage_url,
        s3_endpoint_url=settings.s3_endpoint_url,
        s3_region=settings.s3_region,
        s3_access_key_id=settings.s3_access_key_id,
        s3_secret_access_key=settings.s3_secret_access_key.get_secret_value(),
    )
