"""Issue 19 part 4: hostile files through the real upload path (uvicorn on a real port, tus).

Every item of tests/app/hostile_corpus.py is uploaded to a drive of its own and must get the
answer the corpus names for it: a 4xx problem+json naming the field and the fix, never a
5xx or a hang. After each one: the upload is rejected and its partial bytes are gone, no job
was queued for the drive, a drive uploaded before the corpus is untouched, and no file
appeared outside the storage root. The big items (50 MB of NMEA garbage, 10^6 CSV rows) are
streamed and measured: the server process (this one) grows by less than SERVER_RSS_GROWTH_MIB
and the parsing children stay under their address-space cap.
"""

import base64
import hashlib
import logging
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx
import pytest
from sqlalchemy import select

from app.config import Settings
from app.db import make_engine, make_sessionmaker, migrate, session_scope
from app.main import create_app
from app.models import Job
from app.server import serve_in_thread
from ml.sim.synthetic_video import write_test_video
from tests import tus_helpers as tus
from tests.app import hostile_corpus as hc
from tests.app.hostile_corpus import Item, expect
from tests.conftest import FleetKeys, drive_body, make_settings, new_fleet

MIB = 1 << 20
# The server process's peak RSS may grow by this much over one big hostile upload: the body
# streams to disk, and the file is parsed in a child process, never here.
SERVER_RSS_GROWTH_MIB = 160
PROBLEM_CT = "application/problem+json"
OFFSET_CT = "application/offset+octet-stream"


# --------------------------------------------------------------------------- the stack


@dataclass
class Stack:
    http: httpx.Client
    keys: FleetKeys
    settings: Settings
    root: Path  # holds the storage root (var/) and nothing else the server may write to
    good_drive: dict[str, Any]
    videos: dict[str, bytes]


def _good_gps() -> bytes:
    return hc.csv_rows(*(f"{hc.T0_S + i},{60.1 + i * 1e-5:.6f},24.9" for i in range(30)))


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, database_factory) -> Iterator[Stack]:  # type: ignore[no-untyped-def]
    root = tmp_path_factory.mktemp("hostile")
    settings = make_settings(root / "var", database_factory())
    migrate(settings)
    keys = new_fleet(settings)
    made = tmp_path_factory.mktemp("videos")
    videos = {
        "moov_last": write_test_video(made / "a.mp4", duration_s=1.0, seed=1).read_bytes(),
        "faststart": write_test_video(
            made / "b.mp4", duration_s=1.0, seed=2, faststart=True
        ).read_bytes(),
    }
    with (
        serve_in_thread(create_app(settings)) as url,
        httpx.Client(base_url=url, timeout=300) as http,
    ):
        # A drive uploaded before any hostile file: it must come through every item unchanged.
        drive = new_drive(http, keys)
        for kind, data in (("gps", _good_gps()), ("video", videos["moov_last"])):
            resp = tus.upload(http, keys.headers(), drive, kind, data, f"good.{kind}")
            assert resp.status_code == 204, resp.text
        good = http.get(f"/v1/drives/{drive}", headers=keys.headers()).json()
        assert good["state"] == "uploaded", good
        yield Stack(http, keys, settings, root, good, videos)


def new_drive(http: httpx.Client, keys: FleetKeys) -> str:
    resp = http.post("/v1/drives", json=drive_body(), headers=keys.headers())
    assert resp.status_code == 201, resp.text
    drive_id: str = resp.json()["id"]
    return drive_id


def meta(**values: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in values.items())


def send(
    stack: Stack, drive_id: str, item: Item, metadata: dict[str, str] | None = None
) -> tuple[httpx.Response, str | None]:
    """Create the upload and send the item in one PATCH; (the answer that ended it, url).

    `metadata` replaces or adds Upload-Metadata fields (drive_id, kind, filename, sha256)."""
    fields = {"drive_id": drive_id, "kind": item.kind, "filename": f"{item.name}.bin"}
    fields.update(metadata or {})
    fields.setdefault("sha256", item.sha256())
    headers = {**stack.keys.headers(), **tus.TUS}
    created = stack.http.post(
        "/v1/uploads",
        headers={**headers, "Upload-Length": str(item.length), "Upload-Metadata": meta(**fields)},
    )
    if created.status_code != 201:
        return created, None
    url = created.headers["Location"]
    body: bytes | Iterator[bytes] = item.data if item.chunks is None else item.body()
    patched = stack.http.patch(
        url,
        headers={**headers, "Upload-Offset": "0", "Content-Type": OFFSET_CT},
        content=body,
    )
    return patched, url


def assert_clear_problem(resp: httpx.Response, expected: frozenset[hc.Answer]) -> dict[str, Any]:
    """A 4xx problem+json with one of the expected (status, code), naming a field and a fix."""
    assert resp.status_code < 500, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM_CT), resp.headers
    body: dict[str, Any] = resp.json()
    assert (resp.status_code, body["code"]) in expected, body
    assert body["status"] == resp.status_code
    assert body.get("field"), body
    assert body.get("fix"), body
    return body


def files_outside_storage(stack: Stack) -> list[Path]:
    var = stack.settings.data_dir.resolve()
    return [p for p in stack.root.rglob("*") if p.is_file() and var not in p.resolve().parents]


def jobs_of(stack: Stack, drive_id: str) -> list[str]:
    engine = make_engine(stack.settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        kinds = [
            job.kind
            for job in session.scalars(select(Job))
            if (job.payload or {}).get("drive_id") == drive_id
        ]
    engine.dispose()
    return kinds


def assert_nothing_kept(stack: Stack, drive_id: str, url: str | None) -> None:
    """The refused file left no trace: no file on the drive, no partial, no job, no escape;
    and the drive uploaded before the corpus is exactly as it was."""
    headers = stack.keys.headers()
    drive = stack.http.get(f"/v1/drives/{drive_id}", headers=headers).json()
    assert drive["files"] == [], drive
    assert drive["state"] in ("created", "uploading"), drive
    if url is not None:
        upload = stack.http.get(url, headers=headers).json()
        assert upload["state"] == "rejected", upload
        assert upload["error"]["detail"] and upload["error"]["fix"], upload
        upload_id = url.rsplit("/", 1)[-1]
        assert not list(stack.settings.resolved_upload_dir.rglob(f"{upload_id}.*"))
    assert jobs_of(stack, drive_id) == []
    assert files_outside_storage(stack) == []
    good = stack.http.get(f"/v1/drives/{stack.good_drive['id']}", headers=headers).json()
    assert (good["state"], good["files"], good["track"]) == (
        stack.good_drive["state"],
        stack.good_drive["files"],
        stack.good_drive["track"],
    )


# --------------------------------------------------------------------------- the corpus


def small_corpus(videos: dict[str, bytes]) -> list[Item]:
    moov_last, faststart = videos["moov_last"], videos["faststart"]
    rnd = os.urandom
    csv = hc.csv_rows
    t = hc.T0_S
    malformed = expect((422, "malformed"))
    return [
        Item("empty_video", "video", expect((400, "empty_file"))),
        Item("empty_gps", "gps", expect((400, "empty_file"))),
        Item("moov_missing", "video", expect((422, "truncated")), hc.without_moov(moov_last)),
        Item("mdat_cut", "video", expect((422, "truncated")), hc.mdat_cut(faststart)),
        Item("random_bytes_mp4", "video", expect((415, "not_a_video")), rnd(256 * 1024)),
        Item(
            "ftyp_then_garbage",
            "video",
            expect((422, "truncated"), (422, "not_a_video"), (422, "undecodable")),
            moov_last[:32] + rnd(64 * 1024),
        ),
        # FFmpeg's H.264 decoder refuses a 10^10-pixel picture outright (undecodable); a
        # decoder that took it would meet the frame-size cap (too_large).
        Item(
            "claims_100000x100000",
            "video",
            expect((422, "too_large"), (422, "undecodable")),
            hc.claim_frame_size(moov_last, 100_000, 100_000),
        ),
        Item(
            "claims_4096x2304",
            "video",
            expect((422, "too_large")),
            hc.claim_frame_size(moov_last, 4096, 2304),
        ),
        Item(
            "claims_10_hours",
            "video",
            expect((422, "too_long")),
            hc.claim_duration(moov_last, 10 * 3600),
        ),
        Item("gps_named_video", "video", expect((415, "not_a_video")), _good_gps()),
        Item("video_named_gps", "gps", expect((415, "not_a_gps_file")), moov_last),
        Item("random_bytes_gps", "gps", expect((415, "not_a_gps_file")), rnd(64 * 1024)),
        Item("gpx_entity_bomb", "gps", malformed, hc.entity_bomb()),
        Item("gpx_external_entity", "gps", malformed, hc.external_entity("/etc/passwd")),
        Item("gpx_external_dtd", "gps", malformed, hc.external_dtd("/etc/passwd")),
        Item(
            "gpx_nested_1e5",
            "gps",
            expect((422, "malformed"), (422, "no_timestamps")),
            b'<gpx version="1.1">' + b"<a>" * 100_000 + b"</a>" * 100_000 + b"</gpx>",
        ),
        Item(
            "geojson_nested_1e5",
            "gps",
            malformed,
            b'{"type":"FeatureCollection","features":' + b"[" * 100_000 + b"]" * 100_000 + b"}",
        ),
        Item("csv_nan", "gps", malformed, csv(f"{t},nan,24.9", f"{t + 1},60.1,24.9")),
        Item("csv_inf", "gps", malformed, csv(f"{t},60.1,inf", f"{t + 1},60.1,24.9")),
        Item("csv_time_nan", "gps", malformed, csv("nan,60.1,24.9", f"{t + 1},60.1,24.9")),
        Item(
            "csv_lat_1000",
            "gps",
            expect((422, "coordinates_out_of_range")),
            csv(f"{t},1000,24.9", f"{t + 1},60.1,24.9"),
        ),
        Item(
            "csv_time_backwards",
            "gps",
            expect((422, "time_backwards")),
            csv(f"{t + 5},60.1,24.9", f"{t + 6},60.1001,24.9", f"{t + 1},60.1002,24.9"),
        ),
        Item(
            "csv_time_in_ms",
            "gps",
            expect((422, "time_out_of_range")),
            csv(f"{t * 1000},60.1,24.9", f"{t * 1000 + 1000},60.1001,24.9"),
        ),
        Item("nul_bytes_gps", "gps", expect((415, "not_a_gps_file")), b"t_s,lat,lon\n\0\0\0"),
        # Valid WGS84, but past the local metric frame: it used to crash the annotate job.
        Item(
            "csv_near_pole",
            "gps",
            expect((422, "coordinates_out_of_range")),
            csv(*(f"{t + i},89.9999,{i * 37 % 360 - 180}" for i in range(30))),
        ),
    ]


# Named here for the test ids; the corpus fixture checks the two lists agree.
SMALL_NAMES = [
    "empty_video",
    "empty_gps",
    "moov_missing",
    "mdat_cut",
    "random_bytes_mp4",
    "ftyp_then_garbage",
    "claims_100000x100000",
    "claims_4096x2304",
    "claims_10_hours",
    "gps_named_video",
    "video_named_gps",
    "random_bytes_gps",
    "gpx_entity_bomb",
    "gpx_external_entity",
    "gpx_external_dtd",
    "gpx_nested_1e5",
    "geojson_nested_1e5",
    "csv_nan",
    "csv_inf",
    "csv_time_nan",
    "csv_lat_1000",
    "csv_time_backwards",
    "csv_time_in_ms",
    "nul_bytes_gps",
    "csv_near_pole",
]


@pytest.fixture(scope="module")
def corpus(stack: Stack) -> dict[str, Item]:
    items = {i.name: i for i in small_corpus(stack.videos)}
    assert sorted(items) == sorted(SMALL_NAMES)
    return items


@pytest.mark.parametrize("name", SMALL_NAMES)
def test_hostile_file_gets_a_clear_4xx(
    stack: Stack,
    corpus: dict[str, Item],
    name: str,
    record_property: Callable[[str, object], None],
) -> None:
    item = corpus[name]
    drive_id = new_drive(stack.http, stack.keys)
    resp, url = send(stack, drive_id, item)
    record_property("status", resp.status_code)  # bench/harden.py counts the 5xx
    record_property("files_outside_root", len(files_outside_storage(stack)))
    body = assert_clear_problem(resp, item.expected)
    assert "root:" not in resp.text  # nothing of /etc/passwd comes back (XXE)
    assert body["detail"]
    assert_nothing_kept(stack, drive_id, url)


def test_gopro_video_with_corrupt_telemetry_gets_a_clear_4xx(
    stack: Stack, shared_data: Path
) -> None:
    """A real GoPro MP4 whose every GPMF packet header claims 256 KiB more than it holds: the
    video itself probes fine, its embedded GPS cannot be read."""
    data = bytearray((shared_data / "gopro_gpmf_walk" / "gopro_hero7_walk.mp4").read_bytes())
    at = data.find(b"DEVC")
    packets = 0
    while at >= 0:
        data[at + 4 : at + 8] = b"\x00\x04\xff\xff"  # nested, 4-byte samples, repeat 65535
        packets += 1
        at = data.find(b"DEVC", at + 4)
    assert packets >= 10
    item = Item("gpmf_corrupt", "video", expect((422, "malformed")), bytes(data))
    drive_id = new_drive(stack.http, stack.keys)
    resp, url = send(stack, drive_id, item)
    assert_clear_problem(resp, item.expected)
    assert_nothing_kept(stack, drive_id, url)


# --------------------------------------------------------------------------- the protocol


def _created(stack: Stack, data: bytes, kind: str = "gps") -> str:
    drive_id = new_drive(stack.http, stack.keys)
    resp = tus.create(stack.http, stack.keys.headers(), drive_id, kind, data, "p.csv")
    assert resp.status_code == 201, resp.text
    url: str = resp.headers["Location"]
    return url


def _patch(stack: Stack, url: str, offset: str, body: bytes, **extra: str) -> httpx.Response:
    headers = {
        **stack.keys.headers(),
        **tus.TUS,
        "Upload-Offset": offset,
        "Content-Type": OFFSET_CT,
        **extra,
    }
    return stack.http.patch(url, headers=headers, content=body)


def _offset(stack: Stack, url: str) -> int:
    resp = stack.http.head(url, headers={**stack.keys.headers(), **tus.TUS})
    assert resp.status_code == 200, resp.status_code
    return int(resp.headers["Upload-Offset"])


@pytest.mark.parametrize(
    ("length", "kind", "answer"),
    [
        ("TUS_MAX+1", "video", (413, "upload_too_large")),
        ("GPS_MAX+1", "gps", (413, "gps_file_too_large")),
        ("-1", "gps", (400, "invalid_upload_length")),
        ("1e9", "gps", (400, "invalid_upload_length")),
        ("9" * 40, "video", (400, "invalid_upload_length")),
        ("", "gps", (400, "invalid_upload_length")),
    ],
)
def test_upload_length_out_of_bounds(
    stack: Stack, length: str, kind: str, answer: hc.Answer
) -> None:
    limits = {
        "TUS_MAX+1": stack.settings.tus_max_size_bytes + 1,
        "GPS_MAX+1": stack.settings.gps_max_size_bytes + 1,
    }
    value = str(limits.get(length, length))
    fields = {"drive_id": new_drive(stack.http, stack.keys), "kind": kind, "filename": "x"}
    resp = stack.http.post(
        "/v1/uploads",
        headers={
            **stack.keys.headers(),
            **tus.TUS,
            "Upload-Length": value,
            "Upload-Metadata": meta(**fields, sha256="0" * 64),
        },
    )
    body = assert_clear_problem(resp, expect(answer))
    assert body["field"] == "Upload-Length"


def test_negative_overlapping_and_concurrent_offsets(stack: Stack) -> None:
    data = _good_gps()
    url = _created(stack, data)
    for offset in ("-1", "+0", "0x0", "1.5", "1_0"):
        resp = _patch(stack, url, offset, data[:10])
        assert_clear_problem(resp, expect((400, "invalid_upload_offset")))
    assert _patch(stack, url, "0", data[:100]).status_code == 204
    # Overlapping what is stored, a gap after it, and far past the end: all 409, offset kept.
    for offset in ("0", "50", "99", "101", str(len(data) + 10)):
        resp = _patch(stack, url, offset, data[int(offset) % len(data) :][:10])
        body = assert_clear_problem(resp, expect((409, "offset_mismatch")))
        assert resp.headers["Upload-Offset"] == "100", body
    assert _offset(stack, url) == 100

    # A second PATCH while the first still streams: 423, and the first one's bytes stand.
    first: list[httpx.Response] = []
    locked = None
    for _ in range(10):
        release = threading.Event()

        def slow_body(release: threading.Event = release) -> Iterator[bytes]:
            yield data[100:150]
            release.wait(30)
            yield data[150:200]

        first.clear()
        thread = threading.Thread(
            target=lambda: first.append(_patch_stream(stack, url, "100", slow_body()))
        )
        thread.start()
        locked = _wait_locked(stack, url, data, first)
        release.set()
        thread.join(30)
        if locked is not None:
            break
        # The first PATCH came while a probe held the lock (423 to it): once more.
    assert locked is not None, "the first PATCH never held the lock"
    assert_clear_problem(locked, expect((423, "upload_locked")))
    assert first[0].status_code == 204, first[0].text
    assert _offset(stack, url) == 200
    assert _patch(stack, url, "200", data[200:]).status_code == 204
    upload = stack.http.get(url, headers=stack.keys.headers()).json()
    assert upload["state"] == "complete", upload


def _patch_stream(stack: Stack, url: str, offset: str, body: Iterator[bytes]) -> httpx.Response:
    headers = {
        **stack.keys.headers(),
        **tus.TUS,
        "Upload-Offset": offset,
        "Content-Type": OFFSET_CT,
    }
    with httpx.Client(base_url=str(stack.http.base_url), timeout=60) as other:
        return other.patch(url, headers=headers, content=body)


def _wait_locked(
    stack: Stack, url: str, data: bytes, first: list[httpx.Response]
) -> httpx.Response | None:
    """PATCH at the same offset until one answers 423 while the first request streams.

    Each try carries a wrong checksum, so one that gets in before the first keeps nothing
    (460). None when the first request did not get the lock (it met a try's: 423)."""
    wrong = base64.b64encode(hashlib.sha256(b"no").digest()).decode()
    # A head start for the first request: each try holds the lock while it runs (fsync
    # included), and a first request arriving then loses the race. Speed only, not a timing
    # the test relies on: a lost race is retried.
    threading.Event().wait(0.3)
    for _ in range(50):
        resp = _patch(stack, url, "100", data[100:150], **{"Upload-Checksum": f"sha256 {wrong}"})
        if resp.status_code != 460:
            return resp if not first else None
        if first:
            return None
        threading.Event().wait(0.02)
    return None


def test_wrong_checksum_keeps_nothing(stack: Stack) -> None:
    data = _good_gps()
    url = _created(stack, data)
    wrong = base64.b64encode(hashlib.sha256(b"something else").digest()).decode()
    resp = _patch(stack, url, "0", data[:64], **{"Upload-Checksum": f"sha256 {wrong}"})
    assert_clear_problem(resp, expect((460, "checksum_mismatch")))
    assert _offset(stack, url) == 0
    for header in ("md5 AAAA", "sha256", "sha256 not-base64!", "sha256 " + "A" * 5000):
        resp = _patch(stack, url, "0", data[:64], **{"Upload-Checksum": header})
        assert_clear_problem(
            resp,
            expect(
                (400, "unsupported_checksum"), (400, "invalid_checksum"), (460, "checksum_mismatch")
            ),
        )
        assert _offset(stack, url) == 0
    right = base64.b64encode(hashlib.sha256(data).digest()).decode()
    resp = _patch(stack, url, "0", data, **{"Upload-Checksum": f"sha256 {right}"})
    assert resp.status_code == 204, resp.text


def test_body_past_upload_length_keeps_nothing(stack: Stack) -> None:
    data = _good_gps()
    url = _created(stack, data)
    resp = _patch(stack, url, "0", data + b"1780000099,60.2,24.9\n")
    assert_clear_problem(resp, expect((413, "body_exceeds_length")))
    assert _offset(stack, url) == 0


def test_whole_file_hash_mismatch_is_refused(stack: Stack) -> None:
    data = _good_gps()
    drive_id = new_drive(stack.http, stack.keys)
    item = Item("lying_sha256", "gps", expect((422, "sha256_mismatch")), data)
    resp, url = send(stack, drive_id, item, {"sha256": hashlib.sha256(b"other").hexdigest()})
    assert_clear_problem(resp, item.expected)
    assert_nothing_kept(stack, drive_id, url)


# --------------------------------------------------------------------------- names and ids


TRAVERSAL_NAMES = [
    "../../etc/passwd",
    "../../../../../../../../tmp/navloc-escape",
    "/etc/passwd",
    "..\\..\\windows\\win.ini",
    "a/../../b.csv",
    "OUTSIDE",  # replaced by an absolute path into the test's root, outside the storage
]


@pytest.mark.parametrize("name", TRAVERSAL_NAMES)
def test_path_in_filename_stays_a_name(stack: Stack, name: str) -> None:
    """A filename is metadata, never a path: the upload is judged on its bytes, the name is
    kept as its last component only, and nothing is written where it points."""
    target = stack.root / "outside" / "escape.csv"
    filename = str(target) if name == "OUTSIDE" else name
    drive_id = new_drive(stack.http, stack.keys)
    # Bytes of its own per name (one more fix), so each upload stores a blob of its own.
    extra = f"{hc.T0_S + 100 + TRAVERSAL_NAMES.index(name)},60.2,24.9\n".encode()
    item = Item("traversal", "gps", expect(), _good_gps() + extra)
    resp, _ = send(stack, drive_id, item, {"filename": filename})
    assert resp.status_code == 204, resp.text
    drive = stack.http.get(f"/v1/drives/{drive_id}", headers=stack.keys.headers()).json()
    stored = drive["files"][0]["filename"]
    assert "/" not in stored and "\\" not in stored and stored not in ("", ".", ".."), stored
    assert not target.exists()
    assert not Path("/tmp/navloc-escape").exists()
    assert files_outside_storage(stack) == []


@pytest.mark.parametrize(
    ("field", "value", "answer"),
    [
        ("filename", "a\0b.csv", (400, "invalid_metadata")),
        ("filename", "\0", (400, "invalid_metadata")),
        ("filename", "..", (400, "invalid_filename")),
        ("filename", "../", (400, "invalid_filename")),
        ("drive_id", "../../etc/passwd", (404, "drive_not_found")),
        ("drive_id", "/etc/passwd", (404, "drive_not_found")),
        ("drive_id", "abc\0def", (400, "invalid_metadata")),
        ("kind", "video\0", (400, "invalid_metadata")),
    ],
)
def test_hostile_metadata_gets_a_clear_4xx(
    stack: Stack, field: str, value: str, answer: hc.Answer
) -> None:
    drive_id = new_drive(stack.http, stack.keys)
    item = Item("metadata", "gps", expect(answer), _good_gps())
    resp, url = send(stack, drive_id, item, {field: value})
    assert url is None  # refused at creation
    body = assert_clear_problem(resp, item.expected)
    assert body["field"].startswith("Upload-Metadata"), body
    assert_nothing_kept(stack, drive_id, None)


@pytest.mark.parametrize(
    "upload_id",
    ["../../etc/passwd", "..", "/etc/passwd", "abc\0def", "%00", "a" * 5000, "ZZ" + "0" * 30],
)
def test_hostile_upload_id_is_not_found(stack: Stack, upload_id: str) -> None:
    url = "/v1/uploads/" + quote(upload_id, safe="")
    headers = {**stack.keys.headers(), **tus.TUS}
    answers = [
        stack.http.head(url, headers=headers),
        stack.http.get(url, headers=headers),
        stack.http.delete(url, headers=headers),
        _patch(stack, url, "0", b"x"),
    ]
    for resp in answers:
        assert resp.status_code == 404, (resp.request.method, resp.status_code, resp.text)
        if resp.request.method != "HEAD":
            # A path that is no upload route at all gets the router's plain not_found.
            assert resp.headers["content-type"].startswith(PROBLEM_CT), resp.headers
            assert resp.json()["code"] in ("upload_not_found", "not_found"), resp.text
    assert files_outside_storage(stack) == []
    # Nothing was created for the id, not even a lock file.
    assert not [p for p in stack.settings.resolved_upload_dir.rglob("*") if "etc" in p.name]


# --------------------------------------------------------------------------- big items


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise LookupError(field)


def _reset_peak_rss() -> None:
    """VmHWM back to the current RSS (Linux clear_refs 5), so the peak is this item's."""
    Path("/proc/self/clear_refs").write_text("5")


BIG_ITEMS = {
    "nmea_garbage_50mb": lambda: Item(
        "nmea_garbage_50mb",
        "gps",
        expect((422, "malformed"), (422, "too_few_points"), (422, "too_complex")),
        chunks=hc.garbage_nmea(50 * MIB, seed=19),
        size_bytes=50 * MIB,
    ),
    "csv_1e6_identical_rows": lambda: Item(
        "csv_1e6_identical_rows",
        "gps",
        expect((422, "too_few_points"), (422, "too_complex")),
        chunks=hc.identical_rows(10**6)[0],
        size_bytes=hc.identical_rows(10**6)[1],
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BIG_ITEMS))
def test_big_hostile_file_is_refused_in_bounded_memory(
    stack: Stack,
    name: str,
    record_property: Callable[[str, object], None],
    caplog: pytest.LogCaptureFixture,
) -> None:
    item = BIG_ITEMS[name]()
    drive_id = new_drive(stack.http, stack.keys)
    _reset_peak_rss()
    rss_before_kib = _status_kib("VmRSS")
    with caplog.at_level(logging.DEBUG, logger="ml.gps.sandbox"):
        resp, url = send(stack, drive_id, item)
    growth_mib = (_status_kib("VmHWM") - rss_before_kib) / 1024
    # Each parsing child reports its own peak: RUSAGE_CHILDREN would mix in every child this
    # test process ever waited for (a training run of another test, say).
    child_peaks_mib = [
        float(r.getMessage().split()[-2])  # "GPS parse child peak RSS 659.4 MiB"
        for r in caplog.records
        if r.name == "ml.gps.sandbox" and r.getMessage().startswith("GPS parse child peak RSS")
    ]
    print(f"{name}: server RSS growth {growth_mib:.0f} MiB, parse children {child_peaks_mib} MiB")
    record_property("status", resp.status_code)
    record_property("rss_growth_mib", round(growth_mib, 1))
    record_property("children_peak_mib", max(child_peaks_mib, default=0.0))
    record_property("files_outside_root", len(files_outside_storage(stack)))
    assert_clear_problem(resp, item.expected)
    assert_nothing_kept(stack, drive_id, url)
    assert growth_mib < SERVER_RSS_GROWTH_MIB
    # The parse ran in a child (it replied), under RLIMIT_AS = probe_memory_mb.
    assert child_peaks_mib
    assert max(child_peaks_mib) < stack.settings.probe_memory_mb
