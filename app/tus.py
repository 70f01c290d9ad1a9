"""The tus 1.0.0 resumable-upload protocol: headers, metadata, locking and body streaming.

Core, creation, creation-with-upload, checksum (sha1, sha256), termination and expiration.
https://tus.io/protocols/resumable-upload
"""

import asyncio
import base64
import binascii
import concurrent.futures
import ctypes
import fcntl
import hashlib
import os
import re
import sys
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from email.utils import format_datetime
from pathlib import Path
from typing import Any

import anyio
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.errors import Problem

TUS_VERSION = "1.0.0"
TUS_EXTENSIONS = "creation,creation-with-upload,termination,checksum,expiration"
CHECKSUM_ALGORITHMS = ("sha1", "sha256")
OFFSET_CONTENT_TYPE = "application/offset+octet-stream"
TUS_EXPOSED_HEADERS = [
    "Location",
    "Upload-Offset",
    "Upload-Length",
    "Upload-Metadata",
    "Upload-Expires",
    "Tus-Resumable",
    "Tus-Version",
    "Tus-Extension",
    "Tus-Max-Size",
    "Tus-Checksum-Algorithm",
]
# Body bytes gathered before one writev: large enough for few syscalls, small enough to bound
# memory. A batch also ends at WRITE_BATCH_CHUNKS chunks (a body trickling in tiny chunks;
# writev takes at most IOV_MAX buffers).
WRITE_BUFFER_BYTES = 1 << 20
WRITE_BATCH_CHUNKS = 512
# Batches queued for hashing and writing: enough to ride out the disk's pauses (1 GiB over
# loopback: 393 vs 344 MB/s for one batch on one thread, 8 paired rounds), few enough to bound
# memory per PATCH. Only a client faster than the disk fills them; a phone keeps about one.
BATCHES_IN_FLIGHT = 8
# Writeback is started every this many bytes, so the fsync that ends a PATCH is short.
WRITEBACK_BYTES = 8 << 20
# Whole-file SHA-256 carried across PATCHes in this process, so completion need not reread
# the file; keyed by upload id with the offset it covers. A restart just rereads once.
RUNNING_SHA256: dict[str, tuple[int, Any]] = {}
_SHA256_HEX = re.compile(r"^[0-9a-f]{64}$")
_CONTROL_CHARS = re.compile(r"[\x00-\x1f\x7f]")
_UPLOAD_ID = re.compile(r"^[0-9a-f]{32}$")


def http_date(moment: datetime) -> str:
    return format_datetime(moment, usegmt=True)


def check_tus_resumable(value: str | None) -> None:
    if value != TUS_VERSION:
        raise Problem(
            412,
            "tus_version_unsupported",
            f"Tus-Resumable {value!r} is not supported; this server speaks tus {TUS_VERSION}.",
            fix=f"Send the header `Tus-Resumable: {TUS_VERSION}` with every tus request.",
            field="Tus-Resumable",
            headers={"Tus-Version": TUS_VERSION},
        )


def parse_metadata(header: str | None) -> dict[str, str]:
    """`Upload-Metadata: key base64value, key2 base64value2` -> {key: decoded value}."""
    result: dict[str, str] = {}
    if not header:
        return result
    for pair in header.split(","):
        parts = pair.strip().split(" ")
        key = parts[0]
        if not key or len(parts) > 2 or key in result:
            raise Problem(
                400,
                "invalid_metadata",
                f"Upload-Metadata pair {pair.strip()!r} is malformed or repeated.",
                fix="Send comma-separated `key base64(value)` pairs, each key once.",
                field="Upload-Metadata",
            )
        try:
            value = base64.b64decode(parts[1], validate=True).decode() if len(parts) == 2 else ""
        except (binascii.Error, UnicodeDecodeError) as exc:
            raise Problem(
                400,
                "invalid_metadata",
                f"Upload-Metadata value of {key!r} is not base64 of UTF-8 text.",
                fix="Base64-encode each metadata value.",
                field=f"Upload-Metadata.{key}",
            ) from exc
        # No metadata value needs a control character, and PostgreSQL cannot store NUL in
        # text or JSON: refused here rather than failing as a 500 in the database (issue 19).
        if _CONTROL_CHARS.search(value):
            raise Problem(
                400,
                "invalid_metadata",
                f"Upload-Metadata value of {key!r} contains control characters (NUL, newline...).",
                fix="Send plain text values: file names without control characters.",
                field=f"Upload-Metadata.{key}",
            )
        result[key] = value
    return result


def safe_filename(value: str) -> str:
    """The client's file name as a name only: its last path component, at most 255 chars.

    A phone may send a full path (`/storage/emulated/0/DCIM/VID_1.mp4`) or a hostile one
    (`../../etc/passwd`); the name is only ever metadata, but it is shown and exported, so it
    is kept without directories. A name that is nothing but separators or dots is refused.
    """
    name = re.split(r"[/\\]", value)[-1].strip()
    if name in ("", ".", ".."):
        raise Problem(
            400,
            "invalid_filename",
            f"Upload-Metadata filename {value[:80]!r} names no file.",
            fix="Send the file's own name, e.g. VID_20260601.mp4.",
            field="Upload-Metadata.filename",
        )
    return name[:255]


def check_sha256_hex(value: str, field: str) -> str:
    value = value.strip().lower()
    if not _SHA256_HEX.match(value):
        raise Problem(
            400,
            "invalid_sha256",
            f"{field} must be the whole file's SHA-256 as 64 hex digits.",
            fix="Compute sha256 over the whole file and send it hex-encoded in metadata `sha256`.",
            field=field,
        )
    return value


def parse_int_header(value: str | None, name: str) -> int:
    if value is None:
        raise Problem(
            400,
            f"missing_{name.lower().replace('-', '_')}",
            f"The {name} header is required.",
            fix=f"Send {name} as a non-negative integer.",
            field=name,
        )
    # ASCII only ("²".isdigit() is True) and at most 19 digits: anything longer cannot be a
    # byte count and int() refuses strings over 4300 digits.
    if not (value.isascii() and value.isdigit()) or len(value) > 19:
        raise Problem(
            400,
            f"invalid_{name.lower().replace('-', '_')}",
            f"{name} {value!r} is not a non-negative integer.",
            fix=f"Send {name} as a non-negative integer.",
            field=name,
        )
    return int(value)


@dataclass(frozen=True)
class Checksum:
    algorithm: str
    digest: bytes

    def new_hasher(self) -> Any:
        # hashlib's object type is private and renamed between typeshed releases.
        return hashlib.new(self.algorithm)


def parse_checksum(header: str | None) -> Checksum | None:
    if header is None:
        return None
    parts = header.strip().split(" ")
    if len(parts) != 2 or parts[0] not in CHECKSUM_ALGORITHMS:
        raise Problem(
            400,
            "unsupported_checksum",
            f"Upload-Checksum {header!r}: the algorithm must be sha1 or sha256.",
            fix="Send `Upload-Checksum: sha1|sha256 <base64 digest of this request's body>`.",
            field="Upload-Checksum",
        )
    try:
        digest = base64.b64decode(parts[1], validate=True)
    except binascii.Error as exc:
        raise Problem(
            400,
            "invalid_checksum",
            "Upload-Checksum digest is not base64.",
            fix="Base64-encode the raw digest bytes.",
            field="Upload-Checksum",
        ) from exc
    return Checksum(parts[0], digest)


def is_upload_id(value: str) -> bool:
    """Upload ids are uuid4 hex (app.models.new_id). Anything else names no upload and is
    never sent to the database: PostgreSQL refuses NUL in text, which was a 500 (issue 19)."""
    return _UPLOAD_ID.match(value) is not None


def partial_paths(root: str | Path, upload_id: str) -> list[Path]:
    """The partial data file and its lock file."""
    if not is_upload_id(upload_id):
        # Callers look the id up first; a path built from anything else could leave the root.
        raise ValueError(f"not an upload id: {upload_id[:40]!r}")
    base = Path(root) / upload_id[:2]
    return [base / f"{upload_id}.part", base / f"{upload_id}.lock"]


@contextmanager
def upload_lock(root: Path, upload_id: str) -> Iterator[None]:
    """Exclusive, non-blocking lock on one upload, across processes on this machine.

    A second concurrent PATCH is refused (423) rather than queued, so two writers can never
    interleave bytes in one file.
    """
    lock_path = partial_paths(root, upload_id)[1]
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise Problem(
                423,
                "upload_locked",
                "Another request is writing to this upload right now.",
                fix="Wait for the other PATCH to end, then HEAD for the offset and resume.",
                field="upload_id",
            ) from exc
        yield
    finally:
        os.close(fd)


@dataclass
class BodyResult:
    written_bytes: int
    disconnected: bool
    overflow: bool


SYNC_FILE_RANGE_WRITE = 2  # <linux/fs.h>: start writeback of the range's dirty pages


def _load_start_writeback() -> Callable[[int, int, int], None] | None:
    """sync_file_range(fd, offset, n, SYNC_FILE_RANGE_WRITE) where libc has it (Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        sync_file_range = ctypes.CDLL(None, use_errno=True).sync_file_range
    except (OSError, AttributeError):
        return None
    sync_file_range.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
    sync_file_range.restype = ctypes.c_int

    def start_writeback(fd: int, offset: int, length: int) -> None:
        # A hint only (errors ignored): the fsync that ends the PATCH is what makes it durable.
        sync_file_range(fd, offset, length, SYNC_FILE_RANGE_WRITE)

    return start_writeback


_start_writeback = _load_start_writeback()


async def stream_body_to_file(
    chunks: AsyncIterator[bytes],
    path: Path,
    offset: int,
    max_bytes: int,
    hashers: list[Any],
) -> BodyResult:
    """Append the request body to `path` at `offset`, at most `max_bytes`, updating hashers.

    Durable (fsync) when this returns. Chunks are gathered WRITE_BUFFER_BYTES at a time; each
    batch goes to two lanes, one thread each: one hashes it, the other writes it with one
    writev (no copy into a buffer of our own). One thread per lane keeps each lane's batches
    in order, and the two lanes and the event loop receiving the next batch all run at once
    (hashing and writing release the GIL). Up to BATCHES_IN_FLIGHT batches wait in the lanes,
    so a write held up by the disk stalls neither the hashing nor the socket. Every
    WRITEBACK_BYTES the kernel is told to start writing out, so the closing fsync waits for the
    tail only. Memory stays bounded: at most BATCHES_IN_FLIGHT + 1 batches, and uvicorn pauses
    reading the socket while its own buffer is full.
    """
    written = 0  # bytes of the batches handed to the lanes
    overflow = False
    disconnected = False
    batch: list[bytes] = []
    batch_bytes = 0
    writeback_from = offset
    loop = asyncio.get_running_loop()
    hash_lane = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="tus-hash")
    write_lane = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="tus-write")
    in_flight: deque[asyncio.Future[None]] = deque()

    async def hand_off(
        parts: list[bytes], size: int, writeback: tuple[int, int] | None = None
    ) -> None:
        in_flight.append(loop.run_in_executor(hash_lane, _hash_batch, parts, hashers))
        in_flight.append(loop.run_in_executor(write_lane, _write_batch, fd, parts, size, writeback))
        while len(in_flight) > 2 * BATCHES_IN_FLIGHT:
            await in_flight.popleft()

    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        os.ftruncate(fd, offset)  # drop bytes past the committed offset (a crash mid-PATCH)
        os.lseek(fd, offset, os.SEEK_SET)
        try:
            async for chunk in chunks:
                if written + batch_bytes + len(chunk) > max_bytes:
                    overflow = True
                    break
                batch.append(chunk)
                batch_bytes += len(chunk)
                if batch_bytes >= WRITE_BUFFER_BYTES or len(batch) >= WRITE_BATCH_CHUNKS:
                    writeback = None
                    if offset + written + batch_bytes - writeback_from >= WRITEBACK_BYTES:
                        writeback = (writeback_from, offset + written + batch_bytes)
                        writeback_from = offset + written + batch_bytes
                    await hand_off(batch, batch_bytes, writeback)
                    written += batch_bytes
                    batch, batch_bytes = [], 0
        except ClientDisconnect:
            disconnected = True
        if batch and not overflow:
            await hand_off(batch, batch_bytes)
            written += batch_bytes
        while in_flight:
            await in_flight.popleft()
        # Durable before we report the new offset; off the event loop, it can take a while.
        await anyio.to_thread.run_sync(os.fsync, fd)
    finally:
        # After an error, nothing may still be writing to fd when it is closed.
        await asyncio.gather(*in_flight, return_exceptions=True)
        hash_lane.shutdown()
        write_lane.shutdown()
        os.close(fd)
    return BodyResult(written, disconnected, overflow)


def _hash_batch(batch: list[bytes], hashers: list[Any]) -> None:
    for chunk in batch:
        for hasher in hashers:
            hasher.update(chunk)


def _write_batch(fd: int, batch: list[bytes], size: int, writeback: tuple[int, int] | None) -> None:
    _write_all(fd, batch, size)
    if writeback is not None and _start_writeback is not None:
        _start_writeback(fd, writeback[0], writeback[1] - writeback[0])


def _write_all(fd: int, batch: list[bytes], size: int) -> None:
    """One writev of the batch (a short write, rare on a regular file, is finished piecewise)."""
    done = os.writev(fd, batch) if batch else 0
    if done < size:
        with memoryview(b"".join(batch)) as rest:
            while done < size:
                done += os.write(fd, rest[done:])


class TusHeadersMiddleware:
    """Adds `Tus-Resumable` to every response under the uploads prefix, errors included."""

    def __init__(self, app: ASGIApp, prefix: str = "/v1/uploads") -> None:
        self.app = app
        self.prefix = prefix

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith(self.prefix):
            await self.app(scope, receive, send)
            return

        async def send_with_header(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                headers.append((b"tus-resumable", TUS_VERSION.encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_header)
