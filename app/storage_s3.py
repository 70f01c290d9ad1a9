"""S3-compatible blob storage (AWS S3, MinIO, Ceph, moto): the Storage protocol for many machines.

Keys are the same '/'-separated keys as LocalStorage, stored under the URL's prefix. A PUT (and a
completed multipart upload) is atomic on S3, so no temp name is needed: readers see the old
object or the new one, never half of one.
"""

import io
import posixpath
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO
from urllib.parse import urlparse

import boto3
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import ClientError

if TYPE_CHECKING:
    from _typeshed import ReadableBuffer, WriteableBuffer
    from mypy_boto3_s3 import S3Client

MIB = 1024**2
# 8 MiB parts, 4 at a time: an upload of any size holds about 32 MiB in memory. s3transfer
# enlarges the part size by itself when a file would need more than S3's 10,000 parts.
DEFAULT_PART_BYTES = 8 * MIB
DEFAULT_UPLOAD_CONCURRENCY = 4
# One ranged GET per buffer refill: big enough that a sequential read is not latency-bound,
# small enough that many open readers stay cheap.
DEFAULT_READ_BUFFER_BYTES = 8 * MIB

_MISSING_CODES = frozenset({"NoSuchKey", "404", "NotFound"})


class StorageObjectChangedError(OSError):
    """The object was replaced while a reader had it open; re-open it to read the new one."""


def normalize_key(key: str) -> str:
    """The key as LocalStorage resolves it ('a//b' -> 'a/b'); ValueError if it escapes the store.

    Both backends accept and reject the same keys, so code tested on one runs on the other.
    """
    if not key or key.startswith("/"):
        raise ValueError(f"storage key escapes the store: {key!r}")
    norm = posixpath.normpath(key)
    if norm in (".", "..") or norm.startswith("../"):
        raise ValueError(f"storage key escapes the store: {key!r}")
    return norm


def _is_missing(err: ClientError) -> bool:
    return err.response.get("Error", {}).get("Code", "") in _MISSING_CODES


def parse_s3_url(url: str) -> tuple[str, str]:
    """'s3://bucket/some/prefix' -> ('bucket', 'some/prefix'); the prefix may be empty."""
    parsed = urlparse(url)
    if parsed.scheme != "s3" or not parsed.netloc:
        raise ValueError(f"NAVLOC_STORAGE_URL {url!r}: expected s3://bucket/prefix")
    if parsed.query or parsed.fragment:
        raise ValueError(f"NAVLOC_STORAGE_URL {url!r}: no ?query or #fragment allowed")
    return parsed.netloc, parsed.path.strip("/")


class _RangeReader(io.RawIOBase):
    """A seekable read-only stream over one version of an object: each read is one ranged GET.

    Pinned to the ETag seen at open (If-Match), so a key overwritten mid-read raises instead of
    splicing two objects' bytes together.
    """

    def __init__(self, client: "S3Client", bucket: str, key: str, size: int, etag: str) -> None:
        super().__init__()
        self._client, self._bucket, self._key = client, bucket, key
        self._size, self._etag = size, etag
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET, /) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        if base + offset < 0:
            raise ValueError(f"negative seek position {base + offset}")
        self._pos = base + offset
        return self._pos

    def _get(self, first: int, last: int) -> bytes:
        try:
            resp = self._client.get_object(
                Bucket=self._bucket,
                Key=self._key,
                Range=f"bytes={first}-{last}",
                IfMatch=self._etag,
            )
        except ClientError as err:
            if err.response.get("Error", {}).get("Code") == "PreconditionFailed":
                raise StorageObjectChangedError(f"{self._key!r} changed while open") from err
            if _is_missing(err):
                raise FileNotFoundError(f"{self._key!r} was deleted while open") from err
            raise
        return resp["Body"].read()

    def readinto(self, buffer: "WriteableBuffer", /) -> int:
        view = memoryview(buffer).cast("B")
        if self._pos >= self._size or len(view) == 0:
            return 0
        data = self._get(self._pos, min(self._pos + len(view), self._size) - 1)
        view[: len(data)] = data
        self._pos += len(data)
        return len(data)

    def readall(self) -> bytes:
        # RawIOBase.readall would loop in 8 KiB reads: thousands of GETs for one video.
        if self._pos >= self._size:
            return b""
        data = self._get(self._pos, self._size - 1)
        self._pos += len(data)
        return data

    def write(self, b: "ReadableBuffer", /) -> int:
        raise io.UnsupportedOperation("read-only storage stream")


class S3Storage:
    """Blobs in one bucket under one prefix. The client is thread-safe; share one instance."""

    def __init__(
        self,
        client: "S3Client",
        bucket: str,
        prefix: str = "",
        *,
        part_bytes: int = DEFAULT_PART_BYTES,
        read_buffer_bytes: int = DEFAULT_READ_BUFFER_BYTES,
    ) -> None:
        self.client, self.bucket, self.prefix = client, bucket, prefix.strip("/")
        self.read_buffer_bytes = read_buffer_bytes
        self.transfer = TransferConfig(
            multipart_threshold=part_bytes,
            multipart_chunksize=part_bytes,
            max_concurrency=DEFAULT_UPLOAD_CONCURRENCY,
        )

    @classmethod
    def from_url(
        cls,
        url: str,
        endpoint_url: str | None,
        region: str,
        *,
        access_key_id: str | None = None,
        secret_access_key: str | None = None,
    ) -> "S3Storage":
        """Connect and check the bucket is reachable, so a bad setting fails at startup.

        Credentials left None come from boto3's usual chain (AWS_* env vars, ~/.aws, roles).
        """
        bucket, prefix = parse_s3_url(url)
        config = Config(
            region_name=region,
            retries={"mode": "standard", "max_attempts": 5},
            # MinIO and most self-hosted servers only route path-style URLs (no bucket DNS).
            s3={"addressing_style": "path"} if endpoint_url else {},
        )
        client = boto3.client(
            "s3",
            endpoint_url=endpoint_url or None,
            aws_access_key_id=access_key_id or None,
            aws_secret_access_key=secret_access_key or None,
            config=config,
        )
        storage = cls(client, bucket, prefix)
        storage.check()
        return storage

    def check(self) -> None:
        try:
            self.client.head_bucket(Bucket=self.bucket)
        except ClientError as err:
            raise RuntimeError(
                f"S3 bucket {self.bucket!r} is not usable ({err}); create it, or fix "
                "NAVLOC_STORAGE_URL / NAVLOC_S3_ENDPOINT_URL / the credentials"
            ) from err

    def _object_key(self, key: str) -> str:
        norm = normalize_key(key)
        return f"{self.prefix}/{norm}" if self.prefix else norm

    def put_file(self, key: str, src: Path) -> None:
        # upload_file streams the file in parts from disk: memory stays bounded for multi-GB
        # videos. The object appears only when the multipart upload completes; a failed one is
        # aborted (a crashed process leaves parts behind: give the bucket a lifecycle rule).
        self.client.upload_file(str(src), self.bucket, self._object_key(key), Config=self.transfer)

    def put_bytes(self, key: str, data: bytes) -> None:
        self.client.put_object(Bucket=self.bucket, Key=self._object_key(key), Body=data)

    def get_bytes(self, key: str) -> bytes:
        try:
            resp = self.client.get_object(Bucket=self.bucket, Key=self._object_key(key))
        except ClientError as err:
            if _is_missing(err):
                raise FileNotFoundError(f"no object under storage key {key!r}") from err
            raise
        return resp["Body"].read()

    def open_read(self, key: str) -> BinaryIO:
        """A seekable buffered stream: demuxers (PyAV) seek to an MP4's index, and only the
        bytes actually read are fetched; nothing is spooled to local disk."""
        object_key = self._object_key(key)
        try:
            head = self.client.head_object(Bucket=self.bucket, Key=object_key)
        except ClientError as err:
            if _is_missing(err):
                raise FileNotFoundError(f"no object under storage key {key!r}") from err
            raise
        raw = _RangeReader(
            self.client, self.bucket, object_key, head["ContentLength"], head["ETag"]
        )
        return io.BufferedReader(raw, buffer_size=self.read_buffer_bytes)

    def exists(self, key: str) -> bool:
        try:
            self.client.head_object(Bucket=self.bucket, Key=self._object_key(key))
        except ClientError as err:
            if _is_missing(err):
                return False
            raise
        return True

    def delete(self, key: str) -> None:
        # S3 DELETE of a missing key succeeds, matching LocalStorage's missing_ok.
        self.client.delete_object(Bucket=self.bucket, Key=self._object_key(key))
