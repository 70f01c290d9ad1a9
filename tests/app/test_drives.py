"""/v1/drives over real HTTP: create, validate, list and page, read, upload state, delete."""

import base64
import hashlib
import json
import random
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import urlparse
from urllib.request import url2pathname

import httpx
import pytest

from app.config import Settings
from app.storage import blob_key
from app.tus import partial_paths
from ml.sim.synthetic_video import write_test_video
from tests.conftest import CAMERA, FleetKeys, drive_body
from tests.tus_helpers import assert_problem

TUS = {"Tus-Resumable": "1.0.0"}
OFFSET_CT = "application/offset+octet-stream"


# --------------------------------------------------------------------------- helpers


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def b64(value: str) -> str:
    return base64.b64encode(value.encode()).decode()


def unique_gpx(points: int = 15) -> bytes:
    """A GPX 1.1 track whose points (and so its file and track blobs) no other test shares."""
    rng = random.Random()
    start = datetime(2026, 6, 1, 6, 0, tzinfo=UTC) + timedelta(seconds=rng.randrange(10**7))
    lat0, lon0 = 60.0 + rng.random(), 24.0 + rng.random()
    rows = []
    for i in range(points):
        t = (start + timedelta(seconds=i)).strftime("%Y-%m-%dT%H:%M:%SZ")
        rows.append(
            f'<trkpt lat="{lat0 + i * 1e-5:.7f}" lon="{lon0 + i * 1e-5:.7f}">'
            f"<ele>8.0</ele><time>{t}</time></trkpt>"
        )
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<gpx version="1.1" creator="navloc-tests" xmlns="http://www.topografix.com/GPX/1/1">'
        "<trk><trkseg>\n" + "\n".join(rows) + "\n</trkseg></trk></gpx>\n"
    ).encode()


def storage_path(settings: Settings, sha256: str) -> Path:
    root = Path(url2pathname(urlparse(settings.resolved_storage_url).path))
    return root / blob_key(sha256)


def instant(value: str) -> datetime:
    return datetime.fromisoformat(value.replace("Z", "+00:00"))


def create(http: httpx.Client, fleet: FleetKeys, **overrides: object) -> dict[str, Any]:
    resp = http.post("/v1/drives", json=drive_body(**overrides), headers=fleet.headers("device"))
    assert resp.status_code == 201, resp.text
    data: dict[str, Any] = resp.json()
    return data


def read(http: httpx.Client, fleet: FleetKeys, drive_id: str) -> dict[str, Any]:
    resp = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers("device"))
    assert resp.status_code == 200, resp.text
    data: dict[str, Any] = resp.json()
    return data


def listing(http: httpx.Client, fleet: FleetKeys, **params: Any) -> dict[str, Any]:
    resp = http.get("/v1/drives", params=params, headers=fleet.headers("device"))
    assert resp.status_code == 200, resp.text
    data: dict[str, Any] = resp.json()
    return data


def listed_ids(http: httpx.Client, fleet: FleetKeys, **params: Any) -> list[str]:
    return [d["id"] for d in listing(http, fleet, **params)["items"]]


def start_upload(
    http: httpx.Client, fleet: FleetKeys, drive_id: str, data: bytes, kind: str, filename: str
) -> str:
    meta = ",".join(
        f"{k} {b64(v)}"
        for k, v in {
            "drive_id": drive_id,
            "kind": kind,
            "filename": filename,
            "sha256": sha256_hex(data),
        }.items()
    )
    headers = {**TUS, **fleet.headers("device"), "Upload-Length": str(len(data))}
    resp = http.post("/v1/uploads", headers={**headers, "Upload-Metadata": meta})
    assert resp.status_code == 201, resp.text
    url: str = resp.headers["Location"]
    return url


def patch(http: httpx.Client, fleet: FleetKeys, url: str, offset: int, body: bytes) -> None:
    headers = {
        **TUS,
        **fleet.headers("device"),
        "Content-Type": OFFSET_CT,
        "Upload-Offset": str(offset),
    }
    resp = http.patch(url, headers=headers, content=body)
    assert resp.status_code == 204, resp.text
    assert resp.headers["Upload-Offset"] == str(offset + len(body))


def upload(
    http: httpx.Client,
    fleet: FleetKeys,
    drive_id: str,
    data: bytes,
    kind: str,
    filename: str,
    chunk: int = 4096,
) -> str:
    """A whole tus upload in chunks; its URL, once complete."""
    url = start_upload(http, fleet, drive_id, data, kind, filename)
    for offset in range(0, len(data), chunk):
        patch(http, fleet, url, offset, data[offset : offset + chunk])
    resp = http.get(url, headers=fleet.headers("device"))
    assert resp.status_code == 200 and resp.json()["state"] == "complete", resp.text
    return url


@pytest.fixture
def video(tmp_path: Path) -> bytes:
    """A real H.264 MP4 no other test uploads."""
    seed = random.randrange(1 << 30)
    return write_test_video(tmp_path / "drive.mp4", duration_s=1.0, seed=seed).read_bytes()


# --------------------------------------------------------------------------- create


def test_create_drive(http: httpx.Client, fleet: FleetKeys) -> None:
    labels = {"city": "helsinki", "road": "ring 1"}
    resp = http.post("/v1/drives", json=drive_body(labels=labels), headers=fleet.headers("device"))
    assert resp.status_code == 201, resp.text
    drive = resp.json()
    assert len(drive["id"]) == 32
    assert drive["fleet_id"] == fleet.id
    assert drive["device_id"] == "phone-1"
    assert drive["state"] == "created"
    assert {k: v for k, v in drive["camera"].items() if v is not None} == CAMERA
    assert drive["labels"] == labels
    assert drive["files"] == [] and drive["uploads"] == [] and drive["track"] is None
    assert instant(drive["created_at"]) <= instant(drive["updated_at"])
    again = read(http, fleet, drive["id"])
    assert instant(again.pop("started_at")) == instant(drive.pop("started_at"))
    assert again == drive


@pytest.mark.parametrize(
    "started_at",
    [
        "2026-06-01T08:00:00+02:00",
        "2026-06-01T06:00:00Z",
        "2026-01-31T23:59:59.123456-05:30",
        "2026-12-31T23:30:00+14:00",
    ],
)
def test_started_at_round_trip_keeps_the_instant(
    http: httpx.Client, fleet: FleetKeys, started_at: str
) -> None:
    drive = create(http, fleet, started_at=started_at)
    sent = instant(started_at)
    assert instant(drive["started_at"]) == sent
    assert instant(read(http, fleet, drive["id"])["started_at"]) == sent
    listed = listing(http, fleet)["items"]
    assert [instant(d["started_at"]) for d in listed] == [sent]


INTRINSICS = {"fx_px": 300.0, "fy_px": 300.0, "cx_px": 160.0, "cy_px": 90.0}
CAMERA_NO_FOV = {k: v for k, v in CAMERA.items() if k != "hfov_deg"}


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"started_at": "2026-06-01T08:00:00"}, "body.started_at"),
        ({"camera": {**CAMERA, "intrinsics": INTRINSICS}}, "body.camera"),
        ({"camera": CAMERA_NO_FOV}, "body.camera"),
        ({"camera": {**CAMERA, "fps": 0}}, "body.camera.fps"),
        ({"colour": "red"}, "body.colour"),
        ({"camera": {**CAMERA, "zoom": 2}}, "body.camera.zoom"),
    ],
    ids=["naive-started-at", "hfov-and-intrinsics", "neither-fov", "fps-0", "extra", "extra-cam"],
)
def test_invalid_drive_is_422_naming_the_field(
    http: httpx.Client, fleet: FleetKeys, overrides: dict[str, object], field: str
) -> None:
    resp = http.post("/v1/drives", json=drive_body(**overrides), headers=fleet.headers("device"))
    body = assert_problem(resp, 422, "invalid_request", field)
    assert field in [e["field"] for e in body["errors"]]
    assert listing(http, fleet)["items"] == []


def test_intrinsics_alone_are_accepted(http: httpx.Client, fleet: FleetKeys) -> None:
    drive = create(http, fleet, camera={**CAMERA_NO_FOV, "intrinsics": INTRINSICS})
    assert drive["camera"]["intrinsics"] == INTRINSICS
    assert drive["camera"].get("hfov_deg") is None


# --------------------------------------------------------------------------- list


def test_list_is_newest_first_and_only_this_fleets(
    http: httpx.Client, fleet: FleetKeys, other_fleet: FleetKeys
) -> None:
    ids = [create(http, fleet)["id"] for _ in range(3)]
    create(http, other_fleet)
    page = listing(http, fleet)
    assert [d["id"] for d in page["items"]] == ids[::-1]
    assert page["next_cursor"] is None


def test_list_filters_by_state(http: httpx.Client, fleet: FleetKeys) -> None:
    idle = create(http, fleet)["id"]
    busy = create(http, fleet)["id"]
    start_upload(http, fleet, busy, b"partial bytes", "gps", "t.gpx")
    assert listed_ids(http, fleet, state="created") == [idle]
    assert listed_ids(http, fleet, state="uploading") == [busy]
    assert listed_ids(http, fleet, state="uploaded") == []
    resp = http.get("/v1/drives", params={"state": "parked"}, headers=fleet.headers("device"))
    assert_problem(resp, 422, "invalid_request", "query.state")


def test_list_filters_by_device_id(http: httpx.Client, fleet: FleetKeys) -> None:
    a = create(http, fleet, device_id="phone-a")["id"]
    b1 = create(http, fleet, device_id="phone-b")["id"]
    b2 = create(http, fleet, device_id="phone-b")["id"]
    assert listed_ids(http, fleet, device_id="phone-a") == [a]
    assert listed_ids(http, fleet, device_id="phone-b") == [b2, b1]
    assert listed_ids(http, fleet, device_id="phone") == []


def test_list_filters_by_labels_anded(http: httpx.Client, fleet: FleetKeys) -> None:
    ring = create(http, fleet, labels={"city": "helsinki", "road": "ring"})["id"]
    main = create(http, fleet, labels={"city": "helsinki", "road": "main"})["id"]
    espoo = create(http, fleet, labels={"city": "espoo", "road": "ring"})["id"]
    create(http, fleet, labels={})
    assert listed_ids(http, fleet, label="city:helsinki") == [main, ring]
    assert listed_ids(http, fleet, label="road:ring") == [espoo, ring]
    assert listed_ids(http, fleet, label=["city:helsinki", "road:ring"]) == [ring]
    assert listed_ids(http, fleet, label=["city:espoo", "road:main"]) == []
    resp = http.get("/v1/drives", params={"label": "city"}, headers=fleet.headers("device"))
    assert_problem(resp, 400, "invalid_label_filter", "label")


@pytest.mark.parametrize(
    "key",
    ["a.b", "it's", "$", 'say"hi', "back\\slash", "k:v"],
    ids=["dot", "apostrophe", "dollar", "double-quote", "backslash", "colon"],
)
def test_a_label_key_the_api_accepts_can_be_filtered(
    http: httpx.Client, fleet: FleetKeys, key: str
) -> None:
    """A label is either refused at creation (422) or found again by `label=key:value`."""
    resp = http.post(
        "/v1/drives", json=drive_body(labels={key: "v1"}), headers=fleet.headers("device")
    )
    if resp.status_code == 422:
        assert resp.json()["field"].startswith("body.labels")
        return
    assert resp.status_code == 201, resp.text
    create(http, fleet, labels={"other": "v1"})
    assert listed_ids(http, fleet, label=f"{key}:v1") == [resp.json()["id"]]


def test_list_filters_by_start_time(http: httpx.Client, fleet: FleetKeys) -> None:
    early = create(http, fleet, started_at="2026-06-01T08:00:00+02:00")["id"]  # 06:00Z
    mid = create(http, fleet, started_at="2026-06-01T07:30:00Z")["id"]
    late = create(http, fleet, started_at="2026-06-01T12:00:00Z")["id"]
    # 08:00+01:00 is 07:00Z: a naive comparison of the wall time would drop `mid`.
    assert listed_ids(http, fleet, started_after="2026-06-01T08:00:00+01:00") == [late, mid]
    assert listed_ids(http, fleet, started_after="2026-06-01T07:30:00Z") == [late, mid]
    assert listed_ids(http, fleet, started_before="2026-06-01T07:30:00Z") == [early]
    assert listed_ids(
        http,
        fleet,
        started_after="2026-06-01T06:00:01Z",
        started_before="2026-06-01T14:00:00+02:00",
    ) == [mid]


@pytest.mark.parametrize("name", ["started_after", "started_before"])
def test_list_with_a_naive_time_filter_is_400(
    http: httpx.Client, fleet: FleetKeys, name: str
) -> None:
    create(http, fleet)
    resp = http.get(
        "/v1/drives", params={name: "2026-06-01T07:00:00"}, headers=fleet.headers("device")
    )
    assert_problem(resp, 400, "naive_datetime", name)


def test_cursor_pagination(http: httpx.Client, fleet: FleetKeys) -> None:
    ids = [create(http, fleet, labels={"n": str(i)})["id"] for i in range(7)]
    seen: list[str] = []
    sizes = []
    cursor = None
    for _ in range(10):
        params: dict[str, Any] = {"limit": 3}
        if cursor is not None:
            params["cursor"] = cursor
        page = listing(http, fleet, **params)
        sizes.append(len(page["items"]))
        seen += [d["id"] for d in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert sizes == [3, 3, 1]
    assert len(set(seen)) == len(seen) == 7
    assert seen == ids[::-1]


def test_cursor_pagination_keeps_filters(http: httpx.Client, fleet: FleetKeys) -> None:
    ids = [create(http, fleet, device_id=f"phone-{i % 2}")["id"] for i in range(6)]
    first = listing(http, fleet, device_id="phone-0", limit=2)
    second = listing(http, fleet, device_id="phone-0", limit=2, cursor=first["next_cursor"])
    got = [d["id"] for d in first["items"] + second["items"]]
    assert got == [ids[4], ids[2], ids[0]]
    assert second["next_cursor"] is None


def _cursor(raw: object) -> str:
    return base64.urlsafe_b64encode(json.dumps(raw).encode()).decode().rstrip("=")


@pytest.mark.parametrize(
    "cursor",
    [
        "not-a-cursor",
        "@@@@",
        _cursor({"a": 1}),
        _cursor([1, 2]),
        _cursor(None),
        _cursor(["yesterday", "x"]),
        _cursor(["2026-06-01T00:00:00+00:00", "x", 3]),
        _cursor(["2026-06-01T00:00:00", "0" * 32]),  # a time without a zone
    ],
    ids=["text", "symbols", "object", "numbers", "null", "bad-time", "three", "naive-time"],
)
def test_bad_cursor_is_400(http: httpx.Client, fleet: FleetKeys, cursor: str) -> None:
    create(http, fleet)
    resp = http.get("/v1/drives", params={"cursor": cursor}, headers=fleet.headers("device"))
    assert_problem(resp, 400, "invalid_cursor", "cursor")


# --------------------------------------------------------------------------- get


def test_unknown_drive_is_404(http: httpx.Client, fleet: FleetKeys) -> None:
    resp = http.get("/v1/drives/" + "0" * 32, headers=fleet.headers("device"))
    assert_problem(resp, 404, "drive_not_found", "drive_id")


def test_another_fleets_drive_is_404(
    http: httpx.Client, fleet: FleetKeys, other_fleet: FleetKeys
) -> None:
    theirs = create(http, other_fleet)["id"]
    for role in ("device", "admin"):
        resp = http.get(f"/v1/drives/{theirs}", headers=fleet.headers(role))
        assert_problem(resp, 404, "drive_not_found", "drive_id")
    resp = http.delete(f"/v1/drives/{theirs}", headers=fleet.headers("admin"))
    assert_problem(resp, 404, "drive_not_found", "drive_id")
    assert read(http, other_fleet, theirs)["id"] == theirs


# --------------------------------------------------------------------------- upload state


def test_upload_progress_is_visible_while_unfinished(
    http: httpx.Client, fleet: FleetKeys, video: bytes
) -> None:
    drive_id = create(http, fleet)["id"]
    url = start_upload(http, fleet, drive_id, video, "video", "drive.mp4")
    half = len(video) // 2
    patch(http, fleet, url, 0, video[:half])

    drive = read(http, fleet, drive_id)
    assert drive["state"] == "uploading"
    assert drive["files"] == []
    [entry] = drive["uploads"]
    assert entry["url"] == url
    assert entry["kind"] == "video" and entry["filename"] == "drive.mp4"
    assert entry["state"] == "receiving"
    assert entry["offset_bytes"] == half
    assert entry["length_bytes"] == len(video)
    assert entry["progress"] == pytest.approx(half / len(video))
    assert entry["expires_at"] is not None
    listed = listing(http, fleet)["items"]
    assert listed[0]["uploads"][0]["offset_bytes"] == half


def test_drive_is_uploaded_after_video_and_gps(
    http: httpx.Client, fleet: FleetKeys, video: bytes
) -> None:
    drive_id = create(http, fleet)["id"]
    upload(http, fleet, drive_id, video, "video", "drive.mp4")
    assert read(http, fleet, drive_id)["state"] == "uploading"
    gps = unique_gpx(20)
    upload(http, fleet, drive_id, gps, "gps", "track.gpx")

    drive = read(http, fleet, drive_id)
    assert drive["state"] == "uploaded"
    kinds = {f["kind"]: f for f in drive["files"]}
    assert set(kinds) == {"video", "gps"}
    assert kinds["video"]["sha256"] == sha256_hex(video)
    assert kinds["gps"]["sha256"] == sha256_hex(gps)
    assert kinds["gps"]["info"]["points"] == 20
    assert drive["track"]["points"] == 20 and drive["track"]["source"] == "gpx"
    assert [u["state"] for u in drive["uploads"]] == ["complete", "complete"]
    assert [u["progress"] for u in drive["uploads"]] == [1.0, 1.0]
    assert listed_ids(http, fleet, state="uploaded") == [drive_id]


def test_same_file_twice_is_one_drive_file_and_one_blob(
    http: httpx.Client, fleet: FleetKeys, settings: Settings
) -> None:
    drive_id = create(http, fleet)["id"]
    gps = unique_gpx(12)
    first = upload(http, fleet, drive_id, gps, "gps", "track.gpx")
    second = upload(http, fleet, drive_id, gps, "gps", "again.gpx")
    assert first != second

    drive = read(http, fleet, drive_id)
    assert [(f["kind"], f["sha256"]) for f in drive["files"]] == [("gps", sha256_hex(gps))]
    assert [u["state"] for u in drive["uploads"]] == ["complete", "complete"]
    blob = storage_path(settings, sha256_hex(gps))
    assert blob.read_bytes() == gps
    assert sorted(p.name for p in blob.parent.iterdir() if sha256_hex(gps) in p.name) == [blob.name]


# --------------------------------------------------------------------------- delete


@pytest.mark.parametrize("role", ["device", "driver"])
def test_delete_needs_an_admin_key(http: httpx.Client, fleet: FleetKeys, role: str) -> None:
    drive_id = create(http, fleet)["id"]
    resp = http.delete(f"/v1/drives/{drive_id}", headers=fleet.headers(role))
    assert_problem(resp, 403, "forbidden_role")
    assert read(http, fleet, drive_id)["state"] == "created"


def test_delete_removes_the_drive_its_blobs_and_partials(
    http: httpx.Client, fleet: FleetKeys, settings: Settings, video: bytes
) -> None:
    drive_id = create(http, fleet)["id"]
    gps = unique_gpx(15)
    upload(http, fleet, drive_id, video, "video", "drive.mp4")
    gps_url = upload(http, fleet, drive_id, gps, "gps", "track.gpx")
    partial_data = unique_gpx(30)
    partial_url = start_upload(http, fleet, drive_id, partial_data, "gps", "more.gpx")
    patch(http, fleet, partial_url, 0, partial_data[:100])

    drive = read(http, fleet, drive_id)
    blobs = [storage_path(settings, f["sha256"]) for f in drive["files"]]
    blobs.append(storage_path(settings, drive["track"]["sha256"]))
    assert all(b.is_file() for b in blobs)
    partial_id = partial_url.rsplit("/", 1)[1]
    partial_files = partial_paths(settings.resolved_upload_dir, partial_id)
    assert partial_files[0].read_bytes() == partial_data[:100]

    resp = http.delete(f"/v1/drives/{drive_id}", headers=fleet.headers("admin"))
    assert resp.status_code == 204, resp.text
    assert resp.content == b""

    resp = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers("device"))
    assert_problem(resp, 404, "drive_not_found", "drive_id")
    resp = http.delete(f"/v1/drives/{drive_id}", headers=fleet.headers("admin"))
    assert_problem(resp, 404, "drive_not_found", "drive_id")
    assert listing(http, fleet)["items"] == []
    for url in (gps_url, partial_url):
        assert http.get(url, headers=fleet.headers("device")).status_code == 404
    assert [b for b in blobs if b.exists()] == []
    assert [p for p in partial_files if p.exists()] == []


def test_delete_keeps_a_blob_another_drive_references(
    http: httpx.Client, fleet: FleetKeys, settings: Settings
) -> None:
    gps = unique_gpx(18)
    doomed = create(http, fleet)["id"]
    kept = create(http, fleet)["id"]
    upload(http, fleet, doomed, gps, "gps", "a.gpx")
    upload(http, fleet, kept, gps, "gps", "b.gpx")
    track_sha = read(http, fleet, kept)["track"]["sha256"]
    assert read(http, fleet, doomed)["track"]["sha256"] == track_sha

    resp = http.delete(f"/v1/drives/{doomed}", headers=fleet.headers("admin"))
    assert resp.status_code == 204, resp.text

    drive = read(http, fleet, kept)
    assert [(f["sha256"], f["filename"]) for f in drive["files"]] == [(sha256_hex(gps), "b.gpx")]
    assert drive["track"]["sha256"] == track_sha
    assert storage_path(settings, sha256_hex(gps)).read_bytes() == gps
    track = storage_path(settings, track_sha).read_bytes()
    assert sha256_hex(track) == track_sha

    # and once the last drive goes, so do the blobs
    resp = http.delete(f"/v1/drives/{kept}", headers=fleet.headers("admin"))
    assert resp.status_code == 204, resp.text
    assert not storage_path(settings, sha256_hex(gps)).exists()
    assert not storage_path(settings, track_sha).exists()
