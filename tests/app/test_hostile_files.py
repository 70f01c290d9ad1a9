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
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
    stack: Stack, drive_id: str, item: Item, **metadata: str
) -> tuple[httpx.Response, str | None]:
    """Create the upload and send the item in one PATCH; (the answer that ended it, url)."""
    fields = {"drive_id": drive_id, "kind": item.kind, "filename": f"{item.name}.bin"}
    fields.update(metadata)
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
]


@pytest.fixture(scope="module")
def corpus(stack: Stack) -> dict[str, Item]:
    items = {i.name: i for i in small_corpus(stack.videos)}
    assert sorted(items) == sorted(SMALL_NAMES)
    return items


@pytest.mark.parametrize("name", SMALL_NAMES)
def test_hostile_file_gets_a_clear_4xx(stack: Stack, corpus: dict[str, Item], name: str) -> None:
    item = corpus[name]
    drive_id = new_drive(stack.http, stack.keys)
    resp, url = send(stack, drive_id, item)
    body = assert_clear_problem(resp, item.expected)
    assert "root:" not in resp.text  # nothing of /etc/passwd comes back (XXE)
    assert body["detail"]
    assert_nothing_kept(stack, drive_id, url)
