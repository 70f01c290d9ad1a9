"""Completion: hostile files get a clear 4xx; good ones are stored once, by content."""

import hashlib
import io
import json
import zipfile
from datetime import datetime
from pathlib import Path

import gpxpy.gpx
import httpx
import numpy as np
import pytest
from sqlalchemy import func, select

from app.config import Settings
from app.db import migrate
from app.main import create_app
from app.models import Blob
from app.server import serve_in_thread
from ml.sim.synthetic_video import write_test_video
from tests import tus_helpers as tus
from tests.conftest import FleetKeys, drive_body, make_settings, new_fleet


def _gpx(points: list[tuple[float, float, str | None]]) -> bytes:
    gpx = gpxpy.gpx.GPX()
    track = gpxpy.gpx.GPXTrack()
    segment = gpxpy.gpx.GPXTrackSegment()
    gpx.tracks.append(track)
    track.segments.append(segment)
    for lat, lon, time in points:
        segment.points.append(gpxpy.gpx.GPXTrackPoint(lat, lon))
        if time:
            segment.points[-1].time = datetime.fromisoformat(time)
    return gpx.to_xml(version="1.1").encode()


GOOD_GPX = _gpx([(60.17 + i * 1e-4, 24.94, f"2026-06-01T06:00:{i:02d}+00:00") for i in range(10)])


@pytest.fixture(scope="module")
def small_mp4(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("video") / "drive.mp4"
    return write_test_video(path, duration_s=1.0).read_bytes()


def _new_drive(http: httpx.Client, fleet: FleetKeys) -> str:
    resp = http.post("/v1/drives", json=drive_body(), headers=fleet.headers())
    assert resp.status_code == 201
    drive_id: str = resp.json()["id"]
    return drive_id


def _assert_problem(resp: httpx.Response, status: int, code: str) -> dict[str, object]:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"] == "application/problem+json"
    body: dict[str, object] = resp.json()
    assert body["code"] == code
    assert body["detail"]
    assert body["fix"]
    assert body["field"]
    return body


def _truncated(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _corrupt_payload(data: bytes) -> bytes:
    # Overwrite the mdat payload (the coded frames) with noise; the index stays intact.
    start = data.index(b"mdat") + 4
    noise = np.random.default_rng(0).integers(0, 256, len(data) - start - 4096, dtype=np.uint8)
    return data[:start] + noise.tobytes() + data[start + len(noise) :]


@pytest.mark.parametrize(
    ("kind", "make", "status", "code"),
    [
        ("video", _truncated, 422, "truncated"),
        ("video", _corrupt_payload, 422, "undecodable"),
        ("video", lambda _: GOOD_GPX, 415, "not_a_video"),
        ("video", lambda _: b"\x89PNG\r\n\x1a\n" + bytes(2000), 415, "not_a_video"),
        ("gps", lambda mp4: mp4, 415, "not_a_gps_file"),
        ("gps", lambda _: bytes(range(256)) * 8, 415, "not_a_gps_file"),
        ("gps", lambda _: _gpx([(60.0, 24.0, None), (60.1, 24.0, None)]), 422, "no_timestamps"),
        (
            "gps",
            lambda _: _gpx(
                [(91.0, 24.0, "2026-06-01T06:00:00+00:00"), (60, 24, "2026-06-01T06:00:01+00:00")]
            ),
            422,
            "coordinates_out_of_range",
        ),
        (
            "gps",
            lambda _: _gpx(
                [
                    (60.0, 24.0, "2026-06-01T06:00:05+00:00"),
                    (60.001, 24.0, "2026-06-01T06:00:06+00:00"),
                    (60.002, 24.0, "2026-06-01T06:00:01+00:00"),
                ]
            ),
            422,
            "time_backwards",
        ),
    ],
    ids=[
        "truncated-video",
        "undecodable-video",
        "gpx-as-video",
        "png-as-video",
        "mp4-as-gps",
        "binary-as-gps",
        "gps-no-times",
        "gps-lat-91",
        "gps-time-backwards",
    ],
)
def test_hostile_files_get_a_4xx_and_change_nothing(
    http: httpx.Client,
    fleet: FleetKeys,
    small_mp4: bytes,
    settings: Settings,
    kind: str,
    make: object,
    status: int,
    code: str,
) -> None:
    drive_id = _new_drive(http, fleet)
    # A good GPS file first: the failed upload must leave it and the track untouched.
    assert (
        tus.upload(http, fleet.headers(), drive_id, "gps", GOOD_GPX, "good.gpx").status_code == 204
    )
    before = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()

    data = make(small_mp4)  # type: ignore[operator]
    resp = tus.upload(http, fleet.headers(), drive_id, kind, data, "bad")
    _assert_problem(resp, status, code)

    after = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()
    assert after["files"] == before["files"]
    assert after["track"] == before["track"]
    rejected = [u for u in after["uploads"] if u["state"] == "rejected"]
    assert len(rejected) == 1
    assert rejected[0]["error"]["code"] == code
    assert http.head(rejected[0]["url"], headers={**fleet.headers(), **tus.TUS}).status_code == 410


def test_whole_file_sha256_is_verified(http: httpx.Client, fleet: FleetKeys) -> None:
    drive_id = _new_drive(http, fleet)
    resp = tus.upload(
        http,
        fleet.headers(),
        drive_id,
        "gps",
        GOOD_GPX,
        "a.gpx",
        sha256=hashlib.sha256(b"x").hexdigest(),
    )
    _assert_problem(resp, 422, "sha256_mismatch")
    assert http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()["files"] == []


def test_video_caps(
    tmp_path: Path,
    database_factory,
    small_mp4: bytes,  # type: ignore[no-untyped-def]
) -> None:
    settings = make_settings(
        tmp_path, database_factory(), video_max_width_px=160, video_max_duration_s=0.5
    )
    migrate(settings)
    keys = new_fleet(settings)
    with serve_in_thread(create_app(settings)) as url, httpx.Client(base_url=url) as http:
        drive_id = _new_drive(http, keys)
        body = _assert_problem(
            tus.upload(http, keys.headers(), drive_id, "video", small_mp4), 422, "too_large"
        )
        assert "320" in str(body["detail"])
        long_video = write_test_video(
            tmp_path / "long.mp4", width_px=128, height_px=96, duration_s=1.0
        )
        _assert_problem(
            tus.upload(http, keys.headers(), drive_id, "video", long_video.read_bytes()),
            422,
            "too_long",
        )


def test_same_file_twice_is_stored_once(
    http: httpx.Client,
    fleet: FleetKeys,
    small_mp4: bytes,
    db,  # type: ignore[no-untyped-def]
) -> None:
    sha = hashlib.sha256(small_mp4).hexdigest()
    drive_id = _new_drive(http, fleet)
    for _ in range(2):
        assert (
            tus.upload(http, fleet.headers(), drive_id, "video", small_mp4, "v.mp4").status_code
            == 204
        )
    other = _new_drive(http, fleet)
    assert tus.upload(http, fleet.headers(), other, "video", small_mp4, "v.mp4").status_code == 204
    drive = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()
    assert [f["sha256"] for f in drive["files"]] == [sha]
    assert [u["state"] for u in drive["uploads"]] == ["complete", "complete"]
    assert db.scalar(select(func.count()).select_from(Blob).where(Blob.sha256 == sha)) == 1
    info = drive["files"][0]["info"]
    assert (info["width_px"], info["height_px"], info["codec"]) == (320, 180, "h264")


def test_gopro_mp4_with_gpmf_is_a_whole_drive(
    http: httpx.Client, fleet: FleetKeys, shared_data: Path
) -> None:
    expected = {"gopro_hero7_walk.mp4": 199, "gopro_max_heromode_walk.mp4": 191}
    for name, points in expected.items():
        drive_id = _new_drive(http, fleet)
        data = (shared_data / "gopro_gpmf_walk" / name).read_bytes()
        assert tus.upload(http, fleet.headers(), drive_id, "video", data, name).status_code == 204
        drive = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()
        assert drive["state"] == "uploaded"
        assert drive["track"]["points"] == points
        assert drive["track"]["source"] == "gpmf"
        assert drive["files"][0]["info"]["embedded_gps"]["points"] == points


def test_every_gps_format_uploads(http: httpx.Client, fleet: FleetKeys, shared_data: Path) -> None:
    """One real file per format, through the whole upload path; point counts from the sources."""
    misc = shared_data / "gps_traces_misc"
    barefoot = json.loads((misc / "barefoot_x0001-001.json").read_text())
    features = []
    for item in barefoot:
        lon, lat = item["point"].removeprefix("POINT(").removesuffix(")").split()
        stamp = item["time"]
        iso = stamp[:10] + "T" + stamp[11:19] + stamp[19:22] + ":" + stamp[22:]
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]},
                "properties": {"time": iso},
            }
        )
    geojson = json.dumps({"type": "FeatureCollection", "features": features}).encode()
    qcom = np.load(
        io.BytesIO(
            (
                shared_data / "comma2k19_example1_seg40/processed_log/GNSS/live_gnss_qcom/value"
            ).read_bytes()
        )
    )
    csv = "t_s,lat_deg,lon_deg,speed_mps,alt_m,bearing_deg\n" + "".join(
        f"{row[3] / 1000:.3f},{row[0]:.8f},{row[1]:.8f},{row[2]:.3f},{row[4]:.2f},{row[5]:.2f}\n"
        for row in qcom
    )
    with zipfile.ZipFile(shared_data / "mapconstruction" / "tracks_chicago.zip") as zf:
        trip = zf.read(next(n for n in zf.namelist() if n.endswith("trip_1.txt")))
    cases = [
        ((misc / "gpxpy_around-visnjan-with-car.gpx").read_bytes(), "gpx", 104),
        (geojson, "geojson", len(barefoot)),
        (csv.encode(), "csv", len(qcom)),
    ]
    for data, fmt, points in cases:
        drive_id = _new_drive(http, fleet)
        assert (
            tus.upload(http, fleet.headers(), drive_id, "gps", data, f"track.{fmt}").status_code
            == 204
        )
        drive = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()
        assert (drive["track"]["source"], drive["track"]["points"]) == (fmt, points)
        assert drive["files"][0]["info"]["points"] == points
    # The Chicago benchmark's x y t trips are benchmark input, not a phone format (issue 14).
    refused = tus.upload(http, fleet.headers(), _new_drive(http, fleet), "gps", trip, "trip_1.txt")
    _assert_problem(refused, 415, "not_a_gps_file")


def test_the_upload_that_completes_a_drive_records_its_annotation_job(
    http: httpx.Client, fleet: FleetKeys, small_mp4: bytes, settings: Settings
) -> None:
    import app.tasks  # noqa: F401  (registers the real handlers, as a worker does)
    from app.db import make_engine, make_sessionmaker, session_scope
    from app.jobs import JobQueue, JobRunner, make_celery
    from app.models import Job
    from app.storage import storage_from_settings

    factory = make_sessionmaker(make_engine(settings.resolved_database_url))

    def jobs_of_drive() -> list[tuple[str, dict[str, str]]]:
        with session_scope(factory) as session:
            rows = session.scalars(select(Job).where(Job.drive_id == drive_id)).all()
            return [(j.kind, j.payload) for j in rows]

    drive_id = _new_drive(http, fleet)
    assert (
        tus.upload(http, fleet.headers(), drive_id, "video", small_mp4, "v.mp4").status_code == 204
    )
    assert jobs_of_drive() == []
    assert tus.upload(http, fleet.headers(), drive_id, "gps", GOOD_GPX, "g.gpx").status_code == 204
    drive = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()
    assert drive["state"] == "uploaded"
    assert jobs_of_drive() == [("annotate.drive", {"drive_id": drive_id})]
    # The same GPS again changes nothing: no second annotation job.
    assert tus.upload(http, fleet.headers(), drive_id, "gps", GOOD_GPX, "g.gpx").status_code == 204
    assert len(jobs_of_drive()) == 1

    # The recorded job is the real one: a worker's runner takes it and annotates the drive.
    with session_scope(factory) as session:
        job_id = session.scalars(select(Job.id).where(Job.drive_id == drive_id)).one()
    queue = JobQueue(settings, factory, make_celery(settings))
    status = JobRunner(queue, storage_from_settings(settings)).run(job_id)
    drive = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()
    assert (status, drive["state"]) == ("succeeded", "annotated"), drive["annotation"]
    summary = drive["annotation"]
    # 1 s of video sampled at 10 fps, every frame inside the 10 s track with its 7 s future.
    assert (summary["frames"], summary["frames_labelled"], summary["frames_future_valid"]) == (
        10,
        10,
        10,
    )
    # Ten fixes cannot fix a clock offset: it is flagged, and nothing is applied.
    assert summary["clock_offset_confident"] is False
    assert summary["clock_offset_applied_s"] == 0.0
    assert {"labels.npz", "report.json", "annotation.png"} <= set(summary["artifacts"])
    labels = http.get(f"/v1/drives/{drive_id}/labels", headers=fleet.headers())
    assert labels.status_code == 200
    assert labels.headers["Navloc-Labels-Source"] == "gps"
    assert np.load(io.BytesIO(labels.content))["frame_index"].tolist() == list(range(10))
    # Delivered twice (a duplicate message): the second delivery finds nothing to claim.
    assert JobRunner(queue, storage_from_settings(settings)).run(job_id) is None
