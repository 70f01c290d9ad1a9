"""One behaviour suite for every Storage backend: the local filesystem and S3 against a real
S3-compatible server (moto's standalone server on a free port), plus the app end to end on S3.

The shared contract: a missing key raises FileNotFoundError on get_bytes and open_read, exists()
is False and delete() is a no-op; a key that escapes the store raises ValueError on every call.
"""

import hashlib
import random
import tempfile
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import boto3
import httpx
import pytest
from moto.server import ThreadedMotoServer

from app.config import Settings
from app.db import migrate
from app.main import create_app
from app.server import free_port, serve_in_thread
from app.storage import LocalStorage, Storage, blob_key
from app.storage_s3 import S3Storage, StorageObjectChangedError
from tests import tus_helpers as tus
from tests.app.test_ingest import GOOD_GPX
from tests.conftest import drive_body, new_fleet

if TYPE_CHECKING:
    from mypy_boto3_s3 import S3Client

MIB = 1024**2
REGION = "us-east-1"
# moto accepts any credentials; passing them explicitly keeps the tests off ~/.aws and AWS_*.
CREDS = {"access_key_id": "testing", "secret_access_key": "testing"}


@pytest.fixture(scope="module")
def s3_endpoint() -> Iterator[str]:
    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()


@pytest.fixture(scope="module")
def s3_client(s3_endpoint: str) -> "S3Client":
    return boto3.client(
        "s3",
        endpoint_url=s3_endpoint,
        region_name=REGION,
        aws_access_key_id=CREDS["access_key_id"],
        aws_secret_access_key=CREDS["secret_access_key"],
    )


@pytest.fixture
def bucket(s3_client: "S3Client") -> str:
    """A fresh bucket per test, so no test sees another's objects."""
    name = f"navloc-test-{uuid.uuid4().hex[:12]}"
    s3_client.create_bucket(Bucket=name)
    return name


def _s3_storage(endpoint: str, bucket: str, prefix: str = "blobs") -> S3Storage:
    return S3Storage.from_url(f"s3://{bucket}/{prefix}", endpoint, REGION, **CREDS)


@pytest.fixture(params=["local", "s3"])
def storage(request: pytest.FixtureRequest, tmp_path: Path) -> Storage:
    if request.param == "local":
        return LocalStorage(tmp_path / "blobs")
    endpoint = request.getfixturevalue("s3_endpoint")
    return _s3_storage(endpoint, request.getfixturevalue("bucket"))


@pytest.fixture(scope="module")
def big_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """~20 MB of incompressible bytes: three 8 MiB multipart parts on S3."""
    path = tmp_path_factory.mktemp("big") / "video.bin"
    path.write_bytes(random.Random(0).randbytes(20 * 1000 * 1000))
    return path


def _streamed_sha256(storage: Storage, key: str, chunk_bytes: int = MIB) -> str:
    digest = hashlib.sha256()
    with storage.open_read(key) as f:
        while chunk := f.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def test_put_get_bytes_roundtrip_and_overwrite(storage: Storage) -> None:
    storage.put_bytes("a.txt", b"first")
    assert storage.get_bytes("a.txt") == b"first"
    storage.put_bytes("a.txt", b"second, longer")
    assert storage.get_bytes("a.txt") == b"second, longer"
    storage.put_bytes("empty", b"")
    assert storage.get_bytes("empty") == b""
    with storage.open_read("empty") as f:
        assert f.read() == b""


def test_put_file_large_streams_back_equal(storage: Storage, big_file: Path) -> None:
    key = blob_key(hashlib.sha256(big_file.read_bytes()).hexdigest())
    storage.put_file(key, big_file)
    assert storage.exists(key)
    assert _streamed_sha256(storage, key) == hashlib.sha256(big_file.read_bytes()).hexdigest()


def test_put_file_uses_multipart_on_s3(s3_endpoint: str, bucket: str, big_file: Path) -> None:
    storage = _s3_storage(s3_endpoint, bucket)
    storage.put_file("video.bin", big_file)
    head = storage.client.head_object(Bucket=bucket, Key="blobs/video.bin")
    # A multipart object's ETag is md5-of-part-md5s followed by "-<part count>".
    assert head["ETag"].strip('"').endswith("-3")
    assert head["ContentLength"] == big_file.stat().st_size


def test_open_read_seeks(storage: Storage) -> None:
    data = bytes(range(256)) * 1000
    storage.put_bytes("seek.bin", data)
    with storage.open_read("seek.bin") as f:
        assert f.seekable()
        f.seek(-10, 2)
        assert f.read() == data[-10:]
        f.seek(1000)
        assert f.read(5) == data[1000:1005]
        assert f.tell() == 1005
        f.seek(0)
        assert f.read() == data


def test_exists_and_delete(storage: Storage) -> None:
    assert not storage.exists("gone.bin")
    storage.put_bytes("gone.bin", b"x")
    assert storage.exists("gone.bin")
    storage.delete("gone.bin")
    assert not storage.exists("gone.bin")
    storage.delete("gone.bin")  # deleting a missing key is a no-op: deletes are idempotent


def test_missing_key_raises_file_not_found(storage: Storage) -> None:
    with pytest.raises(FileNotFoundError):
        storage.get_bytes("nope/missing.bin")
    with pytest.raises(FileNotFoundError):
        storage.open_read("nope/missing.bin")
    assert not storage.exists("nope/missing.bin")


def test_nested_keys_are_independent(storage: Storage) -> None:
    keys = [blob_key("ab" * 32), blob_key("abcd" + "0" * 60), "maps/area-1/v3/map.json"]
    for i, key in enumerate(keys):
        storage.put_bytes(key, f"value {i}".encode())
    for i, key in enumerate(keys):
        assert storage.get_bytes(key) == f"value {i}".encode()
    storage.delete(keys[0])
    assert not storage.exists(keys[0])
    assert storage.exists(keys[1])


@pytest.mark.parametrize("key", ["../escape", "a/../../escape", "/etc/passwd", ".."])
def test_escaping_keys_are_rejected(storage: Storage, key: str, tmp_path: Path) -> None:
    src = tmp_path / "src.bin"
    src.write_bytes(b"x")
    calls: list[Callable[[], object]] = [
        lambda: storage.put_bytes(key, b"x"),
        lambda: storage.put_file(key, src),
        lambda: storage.get_bytes(key),
        lambda: storage.open_read(key),
        lambda: storage.exists(key),
        lambda: storage.delete(key),
    ]
    for call in calls:
        with pytest.raises(ValueError, match="escapes the store"):
            call()


def test_s3_keys_live_under_the_prefix(
    s3_endpoint: str, bucket: str, s3_client: "S3Client"
) -> None:
    _s3_storage(s3_endpoint, bucket, prefix="fleet/blobs/").put_bytes("sha256/ab/x", b"x")
    listed = s3_client.list_objects_v2(Bucket=bucket)
    assert [o["Key"] for o in listed.get("Contents", [])] == ["fleet/blobs/sha256/ab/x"]


def test_s3_reader_refuses_an_object_replaced_mid_read(s3_endpoint: str, bucket: str) -> None:
    storage = _s3_storage(s3_endpoint, bucket)
    storage.read_buffer_bytes = 1024  # small buffer: the second read needs a second GET
    storage.put_bytes("model.pt", b"A" * 4096)
    with storage.open_read("model.pt") as f:
        assert f.read(1024) == b"A" * 1024
        storage.put_bytes("model.pt", b"B" * 4096)
        with pytest.raises(StorageObjectChangedError):
            f.read(1024)


def test_s3_missing_bucket_fails_at_startup(s3_endpoint: str) -> None:
    with pytest.raises(RuntimeError, match="not usable"):
        _s3_storage(s3_endpoint, f"no-such-bucket-{uuid.uuid4().hex[:8]}")


def test_s3_credentials_from_the_standard_aws_env(
    s3_endpoint: str, bucket: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Only the env vars can supply credentials here: no files, no instance metadata lookup.
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "from-env")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "from-env-secret")
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    # Without credentials boto3 would raise NoCredentialsError before any request is sent.
    storage = S3Storage.from_url(f"s3://{bucket}", s3_endpoint, REGION)
    storage.put_bytes("k", b"v")
    assert storage.get_bytes("k") == b"v"


@pytest.mark.parametrize(
    "url", ["s3://", "s3:///prefix", "file:///tmp/x", "s3://bucket/p?x=1", "s3://bucket/p#f"]
)
def test_s3_bad_urls_are_rejected(url: str) -> None:
    with pytest.raises(ValueError, match="NAVLOC_STORAGE_URL"):
        S3Storage.from_url(url, None, REGION)


def test_app_stores_uploads_in_s3(
    tmp_path: Path, database_factory: Callable[[], str], s3_endpoint: str, bucket: str
) -> None:
    """The real app, configured only through Settings, puts a tus upload into the bucket."""
    settings = Settings(
        data_dir=tmp_path / "var",
        database_url=database_factory(),
        storage_url=f"s3://{bucket}/blobs",
        s3_endpoint_url=s3_endpoint,
        s3_region=REGION,
        s3_access_key_id=CREDS["access_key_id"],
        s3_secret_access_key=CREDS["secret_access_key"],
    )
    migrate(settings)
    fleet = new_fleet(settings)
    with (
        serve_in_thread(create_app(settings)) as base_url,
        httpx.Client(base_url=base_url, timeout=60) as http,
    ):
        drive = http.post("/v1/drives", json=drive_body(), headers=fleet.headers())
        assert drive.status_code == 201, drive.text
        resp = tus.upload(http, fleet.headers(), drive.json()["id"], "gps", GOOD_GPX, "t.gpx")
        assert resp.status_code == 204, resp.text

    s3 = _s3_storage(s3_endpoint, bucket)
    key = f"blobs/{blob_key(hashlib.sha256(GOOD_GPX).hexdigest())}"
    listed = s3.client.list_objects_v2(Bucket=bucket, Prefix="blobs/sha256/")
    assert key in [o["Key"] for o in listed.get("Contents", [])]
    assert s3.client.get_object(Bucket=bucket, Key=key)["Body"].read() == GOOD_GPX
    assert not list((tmp_path / "var").glob("blobs/**/*")), "no blob may land on local disk"


def test_local_delete_removes_the_folders_it_empties(tmp_path: Path) -> None:
    store = LocalStorage(tmp_path / "blobs")
    store.put_bytes("drives/d1/frames/0001.jpg", b"a")
    store.put_bytes("drives/d1/report.json", b"b")
    store.put_bytes("drives/d2/report.json", b"c")
    store.delete("drives/d1/frames/0001.jpg")
    assert not (store.root / "drives/d1/frames").exists()
    assert (store.root / "drives/d1/report.json").is_file()  # d1 still holds a file
    store.delete("drives/d1/report.json")
    assert not (store.root / "drives/d1").exists()
    assert (store.root / "drives/d2/report.json").is_file()
    store.delete("drives/d2/report.json")
    assert store.root.is_dir() and not any(store.root.iterdir())  # the root itself stays
    store.delete("drives/d2/report.json")  # deleting again is still a no-op


def test_local_write_survives_its_folder_being_pruned_midway(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Another drive's delete empties and removes the fan-out folder between the writer's
    # mkdir and its temp file: the write makes the folder again instead of failing.
    store = LocalStorage(tmp_path / "blobs")
    real_mkstemp = tempfile.mkstemp
    pruned: list[str] = []

    def mkstemp_after_a_prune(*args: Any, **kwargs: Any) -> tuple[int, str]:
        folder = Path(kwargs["dir"])
        if not pruned:
            folder.rmdir()
            pruned.append(str(folder))
        return real_mkstemp(*args, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp_after_a_prune)
    store.put_bytes("sha256/ab/cd/abcd", b"payload")
    assert pruned and store.get_bytes("sha256/ab/cd/abcd") == b"payload"


def test_local_put_file_of_a_missing_source_still_raises(tmp_path: Path) -> None:
    store = LocalStorage(tmp_path / "blobs")
    with pytest.raises(FileNotFoundError):
        store.put_file("a/b", tmp_path / "no-such-file")
