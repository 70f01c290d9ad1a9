"""The tus 1.0.0 protocol at /v1/uploads, over real HTTP against the real server.

Each status of the tus table is its own test: the status code, the problem+json `code` and
`field`, and that nothing stored changed where a request was refused (HEAD offset, the upload's
JSON state, the partial file on disk).
"""

import base64
import errno
import hashlib
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from email.utils import parsedate_to_datetime
from pathlib import Path
from typing import Any
from urllib.parse import urlparse
from urllib.request import url2pathname

import httpx
import pytest

from app.config import Settings
from app.db import migrate
from app.main import create_app
from app.server import serve_in_thread
from app.storage import blob_key
from app.tus import WRITE_BUFFER_BYTES, partial_paths
from ml.sim.synthetic_video import write_test_video
from tests.conftest import FleetKeys, drive_body, make_settings, new_fleet
from tests.tus_helpers import assert_problem

TUS_VERSION = "1.0.0"
OFFSET_CT = "application/offset+octet-stream"
GIB = 1024**3


# --------------------------------------------------------------------------- helpers


def b64(value: str | bytes) -> str:
    raw = value.encode() if isinstance(value, str) else value
    return base64.b64encode(raw).decode()


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def encode_metadata(fields: dict[str, str | None]) -> str:
    """`key b64(value)` pairs; a None value sends the key alone."""
    return ",".join(k if v is None else f"{k} {b64(v)}" for k, v in fields.items())


def checksum_header(algorithm: str, body: bytes) -> str:
    return f"{algorithm} {b64(hashlib.new(algorithm, body).digest())}"


def gpx_bytes(points: int = 12, *, start: datetime | None = None, lat0: float = 60.17) -> bytes:
    """A GPX 1.1 track: one timed trkpt a second, moving north-east."""
    start = start or datetime(2026, 6, 1, 6, 0, tzinfo=UTC)
    rows = []
    for i in range(points):
        t = (start + timedelta(seconds=i)).strftime("%Y-%m-%dT%H:%M:%SZ")
        rows.append(
            f'<trkpt lat="{lat0 + i * 1e-5:.7f}" lon="{24.94 + i * 1e-5:.7f}">'
            f"<ele>12.5</ele><time>{t}</time></trkpt>"
        )
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<gpx version="1.1" creator="navloc-tests" xmlns="http://www.topografix.com/GPX/1/1">'
        "<trk><name>test drive</name><trkseg>\n" + "\n".join(rows) + "\n</trkseg></trk></gpx>\n"
    ).encode()


def wait_until(predicate: Callable[[], bool], what: str, limit_s: float = 30.0) -> None:
    """Poll; the limit only stops a broken server from hanging the run."""
    deadline = time.monotonic() + limit_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"gave up waiting for: {what}")
        time.sleep(0.05)


def storage_root(settings: Settings) -> Path:
    return Path(url2pathname(urlparse(settings.resolved_storage_url).path))


def upload_id_of(url: str) -> str:
    return url.rsplit("/", 1)[1]


@dataclass
class Tus:
    """Raw tus requests with httpx; every response must carry Tus-Resumable."""

    http: httpx.Client
    auth: dict[str, str]

    def send(
        self,
        method: str,
        url: str,
        headers: dict[str, Any] | None = None,
        content: Any = None,
        *,
        tus: str | None = TUS_VERSION,
        auth: dict[str, str] | None = None,
    ) -> httpx.Response:
        merged: dict[str, Any] = dict(self.auth if auth is None else auth)
        if tus is not None:
            merged["Tus-Resumable"] = tus
        merged.update(headers or {})
        resp = self.http.request(method, url, headers=merged, content=content)
        assert resp.headers.get("Tus-Resumable") == TUS_VERSION, (
            f"{method} {url} -> {resp.status_code} without Tus-Resumable: {resp.text[:300]}"
        )
        return resp

    def create(
        self,
        drive_id: str | None,
        length: int | str | None,
        *,
        kind: str | None = "gps",
        filename: str | None = "track.gpx",
        sha256: str | None = "0" * 64,
        metadata: str | None = None,
        body: bytes | None = None,
        headers: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> httpx.Response:
        fields = {"drive_id": drive_id, "kind": kind, "filename": filename, "sha256": sha256}
        meta = (
            metadata
            if metadata is not None
            else encode_metadata({k: v for k, v in fields.items() if v is not None})
        )
        h: dict[str, Any] = {"Upload-Metadata": meta}
        if length is not None:
            h["Upload-Length"] = str(length)
        if body is not None:
            h["Content-Type"] = OFFSET_CT
        h.update(headers or {})
        return self.send("POST", "/v1/uploads", h, body, **kwargs)

    def new(self, drive_id: str, data: bytes, **kwargs: Any) -> str:
        """Create an upload for `data`; its URL."""
        resp = self.create(drive_id, len(data), sha256=sha256_hex(data), **kwargs)
        assert resp.status_code == 201, resp.text
        return resp.headers["Location"]

    def patch(
        self,
        url: str,
        offset: int | str | bytes | None,
        body: Any,
        *,
        checksum: str | None = None,
        content_type: str | None = OFFSET_CT,
        headers: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> httpx.Response:
        h: dict[str, Any] = {}
        if content_type is not None:
            h["Content-Type"] = content_type
        if offset is not None:
            h["Upload-Offset"] = offset if isinstance(offset, bytes) else str(offset)
        if checksum is not None:
            h["Upload-Checksum"] = checksum
        h.update(headers or {})
        return self.send("PATCH", url, h, body, **kwargs)

    def head(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.send("HEAD", url, **kwargs)

    def delete(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.send("DELETE", url, **kwargs)

    def get(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.send("GET", url, **kwargs)

    def offset(self, url: str) -> int:
        resp = self.head(url)
        assert resp.status_code == 200, resp.status_code
        return int(resp.headers["Upload-Offset"])

    def state(self, url: str) -> dict[str, Any]:
        resp = self.get(url)
        assert resp.status_code == 200, resp.text
        data: dict[str, Any] = resp.json()
        return data

    def upload(self, url: str, data: bytes, chunk: int, *, start: int = 0) -> httpx.Response:
        """PATCH data[start:] in chunks; the last response."""
        offset = start
        resp: httpx.Response | None = None
        while offset < len(data):
            part = data[offset : offset + chunk]
            resp = self.patch(url, offset, part)
            assert resp.status_code == 204, resp.text
            offset += len(part)
            assert int(resp.headers["Upload-Offset"]) == offset
        assert resp is not None
        return resp


def create_drive(http: httpx.Client, fleet: FleetKeys, **overrides: object) -> str:
    resp = http.post("/v1/drives", json=drive_body(**overrides), headers=fleet.headers("device"))
    assert resp.status_code == 201, resp.text
    drive_id: str = resp.json()["id"]
    return drive_id


def get_drive(http: httpx.Client, fleet: FleetKeys, drive_id: str) -> dict[str, Any]:
    resp = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers("device"))
    assert resp.status_code == 200, resp.text
    data: dict[str, Any] = resp.json()
    return data


# --------------------------------------------------------------------------- fixtures


@pytest.fixture
def tus(http: httpx.Client, fleet: FleetKeys) -> Tus:
    return Tus(http, fleet.headers("device"))


@pytest.fixture
def drive_id(http: httpx.Client, fleet: FleetKeys) -> str:
    return create_drive(http, fleet)


@pytest.fixture(scope="module")
def video_bytes(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = write_test_video(tmp_path_factory.mktemp("video") / "drive.mp4", duration_s=2.0)
    return path.read_bytes()


@pytest.fixture
def partial(settings: Settings) -> Callable[[str], Path]:
    """The partial data file of an upload URL."""

    def path(url: str) -> Path:
        return partial_paths(settings.resolved_upload_dir, upload_id_of(url))[0]

    return path


DATA = bytes(range(256)) * 4  # 1024 bytes for uploads that are never completed


@pytest.fixture
def receiving(tus: Tus, drive_id: str) -> str:
    """An upload of DATA (never completed here) with its first 100 bytes written."""
    url = tus.new(drive_id, DATA, kind="gps", filename="part.gpx")
    resp = tus.patch(url, 0, DATA[:100])
    assert resp.status_code == 204, resp.text
    return url


def assert_unchanged(tus: Tus, url: str, partial: Callable[[str], Path], offset: int) -> None:
    """The upload still receives at `offset`, with exactly DATA[:offset] on disk."""
    assert tus.offset(url) == offset
    state = tus.state(url)
    assert state["state"] == "receiving"
    assert state["offset_bytes"] == offset
    assert partial(url).read_bytes() == DATA[:offset]


# --------------------------------------------------------------------------- OPTIONS, POST


@pytest.mark.parametrize("path", ["/v1/uploads", "/v1/uploads/0123456789abcdef0123456789abcdef"])
def test_options_advertises_capabilities_without_a_key(
    http: httpx.Client, settings: Settings, path: str
) -> None:
    resp = http.options(path)
    assert resp.status_code == 204, resp.text
    assert resp.headers["Tus-Version"] == TUS_VERSION
    assert resp.headers["Tus-Resumable"] == TUS_VERSION
    extensions = {e.strip() for e in resp.headers["Tus-Extension"].split(",")}
    assert {
        "creation",
        "creation-with-upload",
        "termination",
        "checksum",
        "expiration",
    } <= extensions
    assert "creation-defer-length" not in extensions  # refused with 400, so not advertised
    assert int(resp.headers["Tus-Max-Size"]) == settings.tus_max_size_bytes == 8 * GIB
    algorithms = [a.strip() for a in resp.headers["Tus-Checksum-Algorithm"].split(",")]
    assert sorted(algorithms) == ["sha1", "sha256"]


def test_post_creates_an_upload_with_location_and_expiry(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str, partial: Callable[[str], Path]
) -> None:
    before = datetime.now(UTC).replace(microsecond=0)
    resp = tus.create(drive_id, len(DATA), sha256=sha256_hex(DATA), filename="a.gpx")
    assert resp.status_code == 201, resp.text
    url = resp.headers["Location"]
    assert re.fullmatch(r"/v1/uploads/[0-9a-f]{32}", url), url
    expires = parsedate_to_datetime(resp.headers["Upload-Expires"])
    assert expires > before
    assert "Upload-Offset" not in resp.headers  # no body: not creation-with-upload

    head = tus.head(url)
    assert head.status_code == 200
    assert head.headers["Upload-Offset"] == "0"
    assert head.headers["Upload-Length"] == str(len(DATA))
    state = tus.state(url)
    assert state["state"] == "receiving"
    assert state["id"] == upload_id_of(url)
    assert state["url"] == url
    assert (state["kind"], state["filename"]) == ("gps", "a.gpx")
    assert state["sha256"] == sha256_hex(DATA)
    assert (state["offset_bytes"], state["length_bytes"], state["progress"]) == (0, 1024, 0.0)
    assert partial(url).is_file() and partial(url).stat().st_size == 0
    drive = get_drive(http, fleet, drive_id)
    assert drive["state"] == "uploading"
    assert [u["id"] for u in drive["uploads"]] == [upload_id_of(url)]


def test_every_response_under_uploads_carries_tus_resumable(
    http: httpx.Client, tus: Tus, drive_id: str
) -> None:
    url = tus.new(drive_id, DATA)
    unknown = "/v1/uploads/" + "f" * 32
    responses = {
        "options": http.options("/v1/uploads"),
        "head": tus.head(url),
        "patch": tus.patch(url, 0, DATA[:10]),
        "get": tus.get(url),
        "409": tus.patch(url, 0, DATA[:10]),
        "404": tus.get(unknown),
        "401": tus.head(url, auth={}),
        "412": tus.head(url, tus=None),
        "400": tus.create(drive_id, None),
        "405": http.put(url, headers=tus.auth),
        "delete": tus.delete(url),
        "410": tus.head(url),
    }
    statuses = {name: r.status_code for name, r in responses.items()}
    assert statuses == {
        "options": 204,
        "head": 200,
        "patch": 204,
        "get": 200,
        "409": 409,
        "404": 404,
        "401": 401,
        "412": 412,
        "400": 400,
        "405": 405,
        "delete": 204,
        "410": 410,
    }
    for name, resp in responses.items():
        assert resp.headers.get("Tus-Resumable") == TUS_VERSION, name


def test_creation_with_upload_returns_the_offset(
    tus: Tus, drive_id: str, partial: Callable[[str], Path]
) -> None:
    resp = tus.create(drive_id, len(DATA), sha256=sha256_hex(DATA), body=DATA[:300])
    assert resp.status_code == 201, resp.text
    url = resp.headers["Location"]
    assert resp.headers["Upload-Offset"] == "300"
    assert "Upload-Expires" in resp.headers
    assert_unchanged(tus, url, partial, 300)
    # and it resumes from there like any other upload
    assert tus.patch(url, 300, DATA[300:500]).status_code == 204
    assert_unchanged(tus, url, partial, 500)


def test_creation_with_upload_of_the_whole_file_completes_it(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str
) -> None:
    data = gpx_bytes(20)
    resp = tus.create(drive_id, len(data), sha256=sha256_hex(data), body=data)
    assert resp.status_code == 201, resp.text
    assert resp.headers["Upload-Offset"] == str(len(data))
    state = tus.state(resp.headers["Location"])
    assert state["state"] == "complete" and state["progress"] == 1.0
    files = get_drive(http, fleet, drive_id)["files"]
    assert [(f["kind"], f["sha256"]) for f in files] == [("gps", sha256_hex(data))]


# --------------------------------------------------------------------------- HEAD, PATCH


def test_head_reports_the_offset_after_partial_patches(
    tus: Tus, drive_id: str, partial: Callable[[str], Path]
) -> None:
    url = tus.new(drive_id, DATA)
    offset = 0
    for size in (1, 99, 400):
        resp = tus.patch(url, offset, DATA[offset : offset + size])
        assert resp.status_code == 204, resp.text
        offset += size
        assert resp.headers["Upload-Offset"] == str(offset)
        assert parsedate_to_datetime(resp.headers["Upload-Expires"]) > datetime.now(UTC)
        head = tus.head(url)
        assert head.status_code == 200
        assert head.content == b""
        assert head.headers["Upload-Offset"] == str(offset)
        assert head.headers["Upload-Length"] == str(len(DATA))
        assert head.headers["Cache-Control"] == "no-store"
        assert "Upload-Expires" in head.headers
        state = tus.state(url)
        assert state["offset_bytes"] == offset
        assert state["progress"] == pytest.approx(offset / len(DATA))
    assert partial(url).read_bytes() == DATA[:500]


@pytest.mark.parametrize("sent", [0, 50, 101, 2000])
def test_patch_at_the_wrong_offset_is_409(
    tus: Tus, receiving: str, partial: Callable[[str], Path], sent: int
) -> None:
    resp = tus.patch(receiving, sent, DATA[sent : sent + 10] or b"x")
    assert_problem(resp, 409, "offset_mismatch", "Upload-Offset")
    assert resp.headers["Upload-Offset"] == "100"
    assert_unchanged(tus, receiving, partial, 100)


def test_upload_length_over_the_max_is_413(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str
) -> None:
    resp = tus.create(drive_id, 9 * GIB, kind="video", filename="huge.mp4")
    assert_problem(resp, 413, "upload_too_large", "Upload-Length")
    assert resp.headers["Tus-Max-Size"] == str(8 * GIB)
    drive = get_drive(http, fleet, drive_id)
    assert drive["uploads"] == [] and drive["state"] == "created"


def test_upload_length_at_the_max_is_accepted(tus: Tus, drive_id: str) -> None:
    resp = tus.create(drive_id, 8 * GIB, kind="video", filename="big.mp4")
    assert resp.status_code == 201, resp.text
    assert tus.state(resp.headers["Location"])["length_bytes"] == 8 * GIB


@pytest.mark.parametrize("start", [0, 100])
def test_body_longer_than_upload_length_is_413(
    tus: Tus, drive_id: str, partial: Callable[[str], Path], start: int
) -> None:
    url = tus.new(drive_id, DATA)
    if start:
        assert tus.patch(url, 0, DATA[:start]).status_code == 204
    resp = tus.patch(url, start, DATA[start:] + b"one byte too many")
    assert_problem(resp, 413, "body_exceeds_length", "body")
    assert_unchanged(tus, url, partial, start)


@pytest.mark.parametrize(
    "content_type", [None, "application/octet-stream", "text/plain", "multipart/form-data"]
)
def test_patch_with_a_wrong_content_type_is_400(
    tus: Tus, receiving: str, partial: Callable[[str], Path], content_type: str | None
) -> None:
    resp = tus.patch(receiving, 100, DATA[100:200], content_type=content_type)
    assert_problem(resp, 400, "wrong_content_type", "Content-Type")
    assert_unchanged(tus, receiving, partial, 100)


def test_patch_without_upload_offset_is_400(
    tus: Tus, receiving: str, partial: Callable[[str], Path]
) -> None:
    resp = tus.patch(receiving, None, DATA[100:200])
    assert_problem(resp, 400, "missing_upload_offset", "Upload-Offset")
    assert_unchanged(tus, receiving, partial, 100)


@pytest.mark.parametrize(
    "offset",
    ["abc", "-1", "1.5", "0x64", "1e2", b"\xb2"],  # b"\xb2" is '²' in latin-1: isdigit() is True
    ids=["letters", "negative", "fraction", "hex", "exponent", "superscript-two"],
)
def test_patch_with_a_non_numeric_upload_offset_is_400(
    tus: Tus, receiving: str, partial: Callable[[str], Path], offset: str | bytes
) -> None:
    resp = tus.patch(receiving, offset, DATA[100:200])
    assert_problem(resp, 400, "invalid_upload_offset", "Upload-Offset")
    assert_unchanged(tus, receiving, partial, 100)


def test_patch_with_a_5000_digit_upload_offset_is_a_client_error(
    tus: Tus, receiving: str, partial: Callable[[str], Path]
) -> None:
    # A non-negative integer, but past Python's int() digit limit: never a 500.
    resp = tus.patch(receiving, "9" * 5000, DATA[100:200])
    assert resp.status_code in (400, 409), resp.text
    assert resp.json()["field"] == "Upload-Offset"
    assert_unchanged(tus, receiving, partial, 100)


@pytest.mark.parametrize(
    "length", ["abc", "-5", "1.5", b"\xb2"], ids=["letters", "negative", "fraction", "sup-two"]
)
def test_post_with_a_non_numeric_upload_length_is_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str, length: str | bytes
) -> None:
    resp = tus.create(drive_id, None, headers={"Upload-Length": length})
    assert_problem(resp, 400, "invalid_upload_length", "Upload-Length")
    assert get_drive(http, fleet, drive_id)["uploads"] == []


def test_post_with_a_5000_digit_upload_length_is_a_client_error(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str
) -> None:
    resp = tus.create(drive_id, "9" * 5000)
    assert resp.status_code in (400, 413), resp.text
    assert resp.json()["field"] == "Upload-Length"
    assert get_drive(http, fleet, drive_id)["uploads"] == []


def test_post_without_upload_length_is_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str
) -> None:
    resp = tus.create(drive_id, None)
    assert_problem(resp, 400, "missing_upload_length", "Upload-Length")
    assert get_drive(http, fleet, drive_id)["uploads"] == []


# --------------------------------------------------------------------------- checksums


@pytest.mark.parametrize("algorithm", ["sha1", "sha256"])
def test_checksum_mismatch_is_460_and_writes_nothing(
    tus: Tus, receiving: str, partial: Callable[[str], Path], algorithm: str
) -> None:
    body = DATA[100:300]
    wrong = checksum_header(algorithm, body[:-1] + b"\x00")
    resp = tus.patch(receiving, 100, body, checksum=wrong)
    assert_problem(resp, 460, "checksum_mismatch", "Upload-Checksum")
    assert_unchanged(tus, receiving, partial, 100)
    # the same bytes with their real checksum then go in at the same offset
    resp = tus.patch(receiving, 100, body, checksum=checksum_header(algorithm, body))
    assert resp.status_code == 204, resp.text
    assert_unchanged(tus, receiving, partial, 300)


def test_a_full_disk_is_507_and_keeps_the_upload_resumable(
    tus: Tus, receiving: str, partial: Callable[[str], Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    def disk_full(fd: int, batch: list[bytes], size: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    # The server runs in this process: its disk writes fail as on a full disk.
    monkeypatch.setattr("app.tus._write_all", disk_full)
    resp = tus.patch(receiving, 100, DATA[100:300])
    assert_problem(resp, 507, "insufficient_storage", "body")
    assert resp.headers["Upload-Offset"] == "100"
    assert resp.headers["Retry-After"] == "60"
    monkeypatch.undo()
    assert_unchanged(tus, receiving, partial, 100)
    # Space is back: the client resumes where the server said.
    resp = tus.patch(receiving, 100, DATA[100:300])
    assert resp.status_code == 204, resp.text
    assert_unchanged(tus, receiving, partial, 300)


@pytest.mark.parametrize("algorithm", ["sha1", "sha256"])
def test_correct_checksums_are_accepted_through_completion(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str, algorithm: str
) -> None:
    data = gpx_bytes(40)
    url = tus.new(drive_id, data)
    step = len(data) // 3 + 1
    for offset in range(0, len(data), step):
        body = data[offset : offset + step]
        resp = tus.patch(url, offset, body, checksum=checksum_header(algorithm, body))
        assert resp.status_code == 204, resp.text
        assert resp.headers["Upload-Offset"] == str(offset + len(body))
    assert tus.state(url)["state"] == "complete"
    files = get_drive(http, fleet, drive_id)["files"]
    assert [f["sha256"] for f in files] == [sha256_hex(data)]


@pytest.mark.parametrize(
    ("header", "code"),
    [
        (f"md5 {b64(hashlib.md5(DATA[100:200]).digest())}", "unsupported_checksum"),
        (f"crc32 {b64(b'1234')}", "unsupported_checksum"),
        ("sha1", "unsupported_checksum"),
        ("sha256 not*base64!", "invalid_checksum"),
    ],
    ids=["md5", "crc32", "no-digest", "bad-base64"],
)
def test_unusable_checksum_header_is_400(
    tus: Tus, receiving: str, partial: Callable[[str], Path], header: str, code: str
) -> None:
    resp = tus.patch(receiving, 100, DATA[100:200], checksum=header)
    assert_problem(resp, 400, code, "Upload-Checksum")
    assert_unchanged(tus, receiving, partial, 100)


# --------------------------------------------------------------------------- 404, 410


def test_unknown_upload_is_404(tus: Tus) -> None:
    url = "/v1/uploads/" + "0" * 32
    assert tus.head(url).status_code == 404
    assert_problem(tus.get(url), 404, "upload_not_found", "upload_id")
    assert_problem(tus.patch(url, 0, b"abc"), 404, "upload_not_found", "upload_id")
    assert_problem(tus.delete(url), 404, "upload_not_found", "upload_id")


def test_another_fleets_upload_is_404(
    http: httpx.Client,
    tus: Tus,
    receiving: str,
    other_fleet: FleetKeys,
    partial: Callable[[str], Path],
) -> None:
    other = Tus(http, other_fleet.headers("device"))
    assert other.head(receiving).status_code == 404
    assert_problem(other.get(receiving), 404, "upload_not_found", "upload_id")
    assert_problem(other.patch(receiving, 100, DATA[100:200]), 404, "upload_not_found")
    assert_problem(other.delete(receiving), 404, "upload_not_found", "upload_id")
    assert_unchanged(tus, receiving, partial, 100)


def test_terminated_upload_is_gone_410(
    tus: Tus, receiving: str, settings: Settings, partial: Callable[[str], Path]
) -> None:
    assert partial(receiving).stat().st_size == 100
    resp = tus.delete(receiving)
    assert resp.status_code == 204, resp.text
    assert resp.content == b""

    assert tus.head(receiving).status_code == 410
    body = assert_problem(tus.patch(receiving, 100, DATA[100:200]), 410, "upload_gone")
    assert body["upload_state"] == "terminated"
    assert_problem(tus.delete(receiving), 410, "upload_gone", "upload_id")
    assert tus.state(receiving)["state"] == "terminated"
    assert not partial(receiving).exists()


def test_finished_uploads_leave_no_files_in_the_upload_dir(
    tus: Tus, drive_id: str, settings: Settings
) -> None:
    """Neither completion, termination nor a refused PATCH leaves a file for the upload."""

    def left(url: str) -> list[str]:
        pattern = upload_id_of(url) + "*"
        return sorted(p.name for p in settings.resolved_upload_dir.rglob(pattern))

    data = gpx_bytes(15)
    complete = tus.new(drive_id, data)
    tus.upload(complete, data, 100)
    assert left(complete) == []
    terminated = tus.new(drive_id, DATA)
    assert tus.patch(terminated, 0, DATA[:10]).status_code == 204
    assert tus.delete(terminated).status_code == 204
    assert left(terminated) == []
    # refused PATCHes to finished uploads must not create files again
    assert tus.patch(terminated, 10, DATA[10:20]).status_code == 410
    assert tus.patch(complete, len(data), b"").status_code == 204
    assert left(complete) == []
    assert left(terminated) == []


def test_completed_upload_cannot_be_terminated(tus: Tus, drive_id: str) -> None:
    data = gpx_bytes(15)
    url = tus.new(drive_id, data)
    tus.upload(url, data, len(data))
    assert_problem(tus.delete(url), 409, "upload_complete", "upload_id")
    assert tus.state(url)["state"] == "complete"


@pytest.fixture
def short_expiry_server(
    tmp_path: Path, database_factory: Callable[[], str]
) -> Iterator[tuple[str, Settings, FleetKeys]]:
    s = make_settings(tmp_path, database_factory(), upload_expiry_s=1, sweep_interval_s=0.5)
    migrate(s)
    keys = new_fleet(s)
    with serve_in_thread(create_app(s)) as url:
        yield url, s, keys


def test_expired_upload_is_gone_410_and_swept(
    short_expiry_server: tuple[str, Settings, FleetKeys],
) -> None:
    base_url, s, keys = short_expiry_server
    with httpx.Client(base_url=base_url, timeout=60) as client:
        tus = Tus(client, keys.headers("device"))
        drive = create_drive(client, keys)
        url = tus.new(drive, DATA)
        assert tus.patch(url, 0, DATA[:100]).status_code == 204
        data_path, lock_path = partial_paths(s.resolved_upload_dir, upload_id_of(url))
        assert data_path.read_bytes() == DATA[:100]

        wait_until(lambda: tus.state(url)["state"] == "expired", "the sweeper to expire it")

        assert not data_path.exists()
        assert not lock_path.exists()
        state = tus.state(url)
        assert state["offset_bytes"] == 100 and state["expires_at"] is None
        assert tus.head(url).status_code == 410
        body = assert_problem(tus.patch(url, 100, DATA[100:200]), 410, "upload_gone", "upload_id")
        assert body["upload_state"] == "expired"
        assert not data_path.exists()  # the refused PATCH wrote nothing
        assert tus.state(url)["state"] == "expired"


# --------------------------------------------------------------------------- 412


@pytest.mark.parametrize("version", [None, "0.2.2", "1.0", "2.0.0"], ids=str)
@pytest.mark.parametrize("method", ["POST", "HEAD", "PATCH", "DELETE"])
def test_wrong_or_missing_tus_resumable_is_412(
    http: httpx.Client,
    tus: Tus,
    fleet: FleetKeys,
    drive_id: str,
    receiving: str,
    partial: Callable[[str], Path],
    method: str,
    version: str | None,
) -> None:
    if method == "POST":
        resp = tus.create(drive_id, len(DATA), tus=version)
    elif method == "PATCH":
        resp = tus.patch(receiving, 100, DATA[100:200], tus=version)
    else:
        resp = tus.send(method, receiving, tus=version)
    assert resp.status_code == 412
    assert resp.headers["Tus-Version"] == TUS_VERSION
    if method != "HEAD":
        assert_problem(resp, 412, "tus_version_unsupported", "Tus-Resumable")
    assert_unchanged(tus, receiving, partial, 100)
    assert len(get_drive(http, fleet, drive_id)["uploads"]) == 1


# --------------------------------------------------------------------------- completion


def test_video_in_several_patches_completes(
    http: httpx.Client,
    tus: Tus,
    fleet: FleetKeys,
    drive_id: str,
    settings: Settings,
    partial: Callable[[str], Path],
    video_bytes: bytes,
) -> None:
    url = tus.new(drive_id, video_bytes, kind="video", filename="drive.mp4")
    chunk = len(video_bytes) // 4 + 1
    tus.upload(url, video_bytes, chunk)

    state = tus.state(url)
    assert state["state"] == "complete"
    assert state["progress"] == 1.0
    assert state["offset_bytes"] == state["length_bytes"] == len(video_bytes)
    assert state["error"] is None
    head = tus.head(url)
    assert head.status_code == 200 and head.headers["Upload-Offset"] == str(len(video_bytes))

    drive = get_drive(http, fleet, drive_id)
    assert len(drive["files"]) == 1
    file = drive["files"][0]
    assert file["kind"] == "video"
    assert file["filename"] == "drive.mp4"
    assert file["sha256"] == sha256_hex(video_bytes)
    assert file["size_bytes"] == len(video_bytes)
    assert file["media_type"] == "video/mp4"
    assert file["info"]["width_px"] == 320 and file["info"]["height_px"] == 180
    assert drive["state"] == "uploading"  # a video, but no GPS yet
    blob = storage_root(settings) / blob_key(sha256_hex(video_bytes))
    assert blob.read_bytes() == video_bytes
    assert not partial(url).exists()


def test_repeated_final_patch_is_harmless(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str
) -> None:
    data = gpx_bytes(25)
    url = tus.new(drive_id, data)
    tus.upload(url, data, 500)
    before = get_drive(http, fleet, drive_id)

    for body in (b"", data[-(len(data) % 500 or 500) :]):  # empty, and the last chunk again
        resp = tus.patch(url, len(data), body)
        assert resp.status_code == 204, resp.text
        assert resp.headers["Upload-Offset"] == str(len(data))

    state = tus.state(url)
    assert state["state"] == "complete" and state["offset_bytes"] == len(data)
    after = get_drive(http, fleet, drive_id)
    assert after["files"] == before["files"]
    assert after["track"] == before["track"]
    # an earlier offset on a complete upload is still a conflict
    assert_problem(tus.patch(url, 0, data[:10]), 409, "offset_mismatch", "Upload-Offset")


def test_concurrent_patches_on_one_upload_are_423(
    base_url: str,
    http: httpx.Client,
    tus: Tus,
    fleet: FleetKeys,
    drive_id: str,
    settings: Settings,
    partial: Callable[[str], Path],
) -> None:
    data = gpx_bytes(25_000)  # ~2.4 MB: the first PATCH flushes its first MiB to disk
    assert len(data) > 2 * WRITE_BUFFER_BYTES
    url = tus.new(drive_id, data)
    first_part = data[: WRITE_BUFFER_BYTES + 4096]
    second_part = data[len(first_part) : len(first_part) + 65536]
    release = threading.Event()
    result: dict[str, Any] = {}

    def slow_body() -> Iterator[bytes]:
        yield first_part
        release.wait(60)
        yield second_part

    def first_patch() -> None:
        with httpx.Client(base_url=base_url, timeout=120) as client:
            try:
                result["resp"] = Tus(client, fleet.headers("device")).patch(url, 0, slow_body())
            except Exception as exc:  # reported by the assertions below
                result["error"] = exc

    thread = threading.Thread(target=first_patch, daemon=True)
    thread.start()
    try:
        # The first MiB reaches the file only under the upload's lock: now it is held.
        wait_until(
            lambda: partial(url).stat().st_size >= WRITE_BUFFER_BYTES or not thread.is_alive(),
            "the first PATCH to write its first MiB",
        )
        assert thread.is_alive(), result
        second = tus.patch(url, 0, data[:1000])
        assert_problem(second, 423, "upload_locked", "upload_id")
        second_b = tus.patch(url, WRITE_BUFFER_BYTES, data[WRITE_BUFFER_BYTES:][:1000])
        assert second_b.status_code in (409, 423), second_b.text
    finally:
        release.set()
        thread.join(120)
    assert "error" not in result, result
    first = result["resp"]
    assert first.status_code == 204, first.text
    sent = len(first_part) + len(second_part)
    assert first.headers["Upload-Offset"] == str(sent)
    assert tus.offset(url) == sent
    assert partial(url).read_bytes() == data[:sent]

    tus.upload(url, data, 1 << 20, start=sent)
    assert tus.state(url)["state"] == "complete"
    files = get_drive(http, fleet, drive_id)["files"]
    assert [f["sha256"] for f in files] == [sha256_hex(data)]
    blob = storage_root(settings) / blob_key(sha256_hex(data))
    assert sha256_hex(blob.read_bytes()) == sha256_hex(data)


# --------------------------------------------------------------------------- metadata


def assert_no_upload(http: httpx.Client, fleet: FleetKeys, drive_id: str) -> None:
    drive = get_drive(http, fleet, drive_id)
    assert drive["uploads"] == [] and drive["state"] == "created"


@pytest.mark.parametrize("key", ["drive_id", "kind", "filename", "sha256"])
def test_missing_metadata_key_is_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str, key: str
) -> None:
    fields: dict[str, Any] = {
        "drive_id": drive_id,
        "kind": "gps",
        "filename": "t.gpx",
        "sha256": sha256_hex(DATA),
    }
    fields[key] = None
    resp = tus.create(**fields, length=len(DATA))
    assert_problem(resp, 400, "missing_metadata", f"Upload-Metadata.{key}")
    assert_no_upload(http, fleet, drive_id)


@pytest.mark.parametrize("key", ["drive_id", "kind", "filename", "sha256"])
def test_metadata_key_without_a_value_is_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str, key: str
) -> None:
    fields: dict[str, str | None] = {
        "drive_id": drive_id,
        "kind": "gps",
        "filename": "t.gpx",
        "sha256": sha256_hex(DATA),
    }
    fields[key] = None  # sent as the bare key
    resp = tus.create(drive_id, len(DATA), metadata=encode_metadata(fields))
    assert_problem(resp, 400, "missing_metadata", f"Upload-Metadata.{key}")
    assert_no_upload(http, fleet, drive_id)


def test_missing_upload_metadata_header_is_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str
) -> None:
    resp = tus.send("POST", "/v1/uploads", {"Upload-Length": "10"})
    assert_problem(resp, 400, "missing_metadata", "Upload-Metadata.drive_id")
    assert_no_upload(http, fleet, drive_id)


@pytest.mark.parametrize("kind", ["audio", "VIDEO", "gpx", " gps"])
def test_invalid_kind_is_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str, kind: str
) -> None:
    resp = tus.create(drive_id, len(DATA), kind=kind)
    assert_problem(resp, 400, "invalid_kind", "Upload-Metadata.kind")
    assert_no_upload(http, fleet, drive_id)


@pytest.mark.parametrize(
    ("value", "field"),
    [
        ("not*base64!", "Upload-Metadata.drive_id"),
        ("YWJ", "Upload-Metadata.drive_id"),  # incomplete padding
        (b64(b"\xff\xfe\x00"), "Upload-Metadata.drive_id"),  # base64, but not UTF-8
    ],
    ids=["alphabet", "padding", "not-utf8"],
)
def test_bad_base64_metadata_is_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str, value: str, field: str
) -> None:
    meta = f"drive_id {value},kind {b64('gps')},filename {b64('t.gpx')},sha256 {b64('0' * 64)}"
    resp = tus.create(drive_id, len(DATA), metadata=meta)
    assert_problem(resp, 400, "invalid_metadata", field)
    assert_no_upload(http, fleet, drive_id)


@pytest.mark.parametrize(
    "meta",
    ["drive_id a b", "kind Z3Bz,kind Z3Bz", "kind Z3Bz,,drive_id YWJj"],
    ids=["three-parts", "repeated-key", "empty-pair"],
)
def test_malformed_metadata_pairs_are_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str, meta: str
) -> None:
    resp = tus.create(drive_id, len(DATA), metadata=meta)
    assert_problem(resp, 400, "invalid_metadata", "Upload-Metadata")
    assert_no_upload(http, fleet, drive_id)


@pytest.mark.parametrize(
    "sha256",
    ["abc", "0" * 63, "0" * 65, "g" * 64, sha256_hex(b"x")[:-1] + " "],
    ids=["short", "63", "65", "non-hex", "space"],
)
def test_sha256_that_is_not_64_hex_digits_is_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str, sha256: str
) -> None:
    resp = tus.create(drive_id, len(DATA), sha256=sha256)
    assert_problem(resp, 400, "invalid_sha256", "Upload-Metadata.sha256")
    assert_no_upload(http, fleet, drive_id)


def test_unknown_drive_is_404(tus: Tus, http: httpx.Client, fleet: FleetKeys) -> None:
    resp = tus.create("0" * 32, len(DATA))
    assert_problem(resp, 404, "drive_not_found", "Upload-Metadata.drive_id")


def test_another_fleets_drive_is_404(http: httpx.Client, tus: Tus, other_fleet: FleetKeys) -> None:
    theirs = create_drive(http, other_fleet)
    resp = tus.create(theirs, len(DATA))
    assert_problem(resp, 404, "drive_not_found", "Upload-Metadata.drive_id")
    assert_no_upload(http, other_fleet, theirs)


def test_upload_length_zero_is_400_empty_file(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str
) -> None:
    resp = tus.create(drive_id, 0, sha256=sha256_hex(b""))
    assert_problem(resp, 400, "empty_file", "Upload-Length")
    assert_no_upload(http, fleet, drive_id)


def test_upload_defer_length_is_400(
    http: httpx.Client, tus: Tus, fleet: FleetKeys, drive_id: str
) -> None:
    resp = tus.create(drive_id, None, headers={"Upload-Defer-Length": "1"})
    assert_problem(resp, 400, "defer_length_unsupported", "Upload-Defer-Length")
    assert_no_upload(http, fleet, drive_id)
