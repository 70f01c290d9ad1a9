"""A local, size-bounded cache of frame shards and annotation files (issue 14).

Training on object storage (S3) would otherwise download every drive again each epoch. Files
are keyed by storage key + sha256 (so a re-annotated drive's new files never read as its old
ones), checked against their sha256 once when fetched, and evicted least recently used first
when the cache would exceed max_bytes. "Used" is the file's mtime, set on every hit: atime is
unreliable (relatime/noatime mounts).

Pure ml: the caller passes `fetch(key, dest_path)` (app/ passes its Storage download), so this
module knows nothing of S3. Several processes (DataLoader workers) may share one cache root:
bookkeeping runs under an exclusive flock and files appear by atomic rename. A path returned
by `get` stays valid until about max_bytes of other files have been fetched; a file already
open (or memmapped) stays readable even after eviction (POSIX unlink).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import uuid
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final

Fetch = Callable[[str, Path], None]

_LOCK: Final = ".lock"
_TMP_PREFIX: Final = ".tmp-"
_HASH_CHUNK_BYTES: Final = 1 << 20


class CacheError(RuntimeError):
    """A fetched file did not match its sha256, or files in use do not fit max_bytes."""


@dataclass(frozen=True)
class CacheStats:
    hits: int
    misses: int
    evicted: int
    size_bytes: int


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(_HASH_CHUNK_BYTES):
            h.update(chunk)
    return h.hexdigest()


class FileCache:
    """get(key, sha256) -> a local path holding that file's bytes, fetched at most once while
    it stays cached."""

    def __init__(self, root: Path, max_bytes: int, fetch: Fetch) -> None:
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be > 0, got {max_bytes}")
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self._fetch = fetch
        self._hits = self._misses = self._evicted = 0

    def path_for(self, key: str, sha256: str) -> Path:
        # A digest of both: storage keys hold slashes and may be long; the suffix is kept so a
        # cached .npz still reads as one.
        name = hashlib.sha256(f"{key}\0{sha256}".encode()).hexdigest()[:32]
        return self.root / f"{name}{Path(key).suffix}"

    def get(self, key: str, sha256: str, keep: frozenset[Path] = frozenset()) -> Path:
        """The cached file for (key, sha256), fetched first when missing.

        keep: cached paths that must not be evicted to make room (files used together).
        """
        path = self.path_for(key, sha256)
        with self._locked():
            if path.is_file():
                os.utime(path)  # most recently used
                self._hits += 1
                return path
        # Fetch outside the lock: a download may take minutes, other workers carry on.
        tmp = self.root / f"{_TMP_PREFIX}{uuid.uuid4().hex}"
        try:
            self._fetch(key, tmp)
            got = file_sha256(tmp)
            if got != sha256:
                raise CacheError(f"{key}: fetched bytes have sha256 {got}, expected {sha256}")
            with self._locked():
                tmp.replace(path)
                self._misses += 1
                try:
                    self._evict(keep | {path})
                except CacheError:
                    path.unlink(missing_ok=True)  # the bound holds even when get fails
                    raise
        finally:
            tmp.unlink(missing_ok=True)
        return path

    def get_folder(self, files: Mapping[str, tuple[str, str]], dest_dir: Path) -> Path:
        """A folder of links to cached files: relative name -> (storage key, sha256).

        E.g. a frames folder for `FrameStore`. All its files must fit in max_bytes together.
        """
        dest_dir = Path(dest_dir)
        kept: set[Path] = set()
        for name, (key, sha256) in sorted(files.items()):
            cached = self.get(key, sha256, keep=frozenset(kept))
            kept.add(cached)
            link = dest_dir / name
            link.parent.mkdir(parents=True, exist_ok=True)
            if link.is_symlink() or link.exists():
                if link.resolve() == cached.resolve():
                    continue
                link.unlink()
            link.symlink_to(cached.resolve())
        return dest_dir

    def stats(self) -> CacheStats:
        return CacheStats(self._hits, self._misses, self._evicted, self.size_bytes())

    def size_bytes(self) -> int:
        return sum(size for _, _, size in self._entries())

    def _entries(self) -> Iterator[tuple[float, Path, int]]:
        for entry in os.scandir(self.root):
            if entry.name.startswith(".") or not entry.is_file():
                continue
            with contextlib.suppress(FileNotFoundError):  # evicted by another process
                st = entry.stat()
                yield st.st_mtime, Path(entry.path), st.st_size

    def _evict(self, keep: frozenset[Path]) -> None:
        entries = sorted(self._entries())
        total = sum(size for _, _, size in entries)
        for _, path, size in entries:
            if total <= self.max_bytes:
                return
            if path in keep:
                continue
            path.unlink(missing_ok=True)
            total -= size
            self._evicted += 1
        if total > self.max_bytes:
            raise CacheError(
                f"files in use take {total} bytes, over the cache's max_bytes {self.max_bytes}: "
                "raise max_bytes"
            )

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        with (self.root / _LOCK).open("a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)
