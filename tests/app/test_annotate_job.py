"""annotate.drive end to end: upload -> outbox job -> a real worker -> annotated drive."""

import hashlib
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.drives import find_annotation, latest_annotations
from app.models import Drive, DriveAnnotation, Fleet, new_id
from app.storage import make_storage
from app.tasks.annotate import StoredAnnotation, add_annotation_row
from ml.data.frames import FrameStore
from ml.data.labels import LabelsRef
from ml.gps import track_from_mp4
from tests import tus_helpers as tus
from tests.conftest import FleetKeys, drive_body
from tests.jobs_helpers import api_and_worker, wait_for

GOPRO_CAMERA = {
    "fps": 29.97,
    "width_px": 848,
    "height_px": 480,
    "hfov_deg": 118,
    "mount_height_m": 1.3,
}


@pytest.fixture
def stack(tmp_path: Path, database_factory) -> Iterator[tuple[httpx.Client, FleetKeys, Settings]]:  # type: ignore[no-untyped-def]
    with api_and_worker(tmp_path, database_factory(), "annotate") as (http, keys, settings):
        yield http, keys, settings


def _wait_annotated(http: httpx.Client, keys: FleetKeys, drive_id: str) -> dict[str, object]:
    def done() -> dict[str, object] | None:
        drive: dict[str, object] = http.get(f"/v1/drives/{drive_id}", headers=keys.headers()).json()
        return drive if drive["state"] in ("annotated", "failed") else None

    # Generous: a 2-core machine shared with other tests (and a fleet that blurs faces and
    # plates, ~0.1-0.25 s of CPU per sampled frame, when a test leaves it on).
    return wait_for(done, 600, 0.5, "the drive to be annotated")


def test_gopro_drive_is_annotated_by_a_worker(
    stack: tuple[httpx.Client, FleetKeys, Settings], shared_data: Path
) -> None:
    http, keys, settings = stack
    data_dir = settings.data_dir
    # About annotation, not privacy (test_privacy_setting.py has a real worker blur a drive):
    # blurring its 115 frames would cost minutes of CPU in each database's pass.
    off = http.patch(
        "/v1/fleet/settings", json={"blur_frames": False}, headers=keys.headers("admin")
    )
    assert off.status_code == 200, off.text
    drive = http.post(
        "/v1/drives",
        json=drive_body(camera=GOPRO_CAMERA, started_at="2019-05-06T18:15:07Z"),
        headers=keys.headers(),
    ).json()
    video = (shared_data / "gopro_gpmf_walk" / "gopro_hero7_walk.mp4").read_bytes()
    # An area around the walk, and one far away: only the first gets a map build chained.
    walk = track_from_mp4(shared_data / "gopro_gpmf_walk" / "gopro_hero7_walk.mp4")
    assert walk is not None
    near = {
        "min_lat": float(walk.lat_deg.min()) - 0.001,
        "min_lon": float(walk.lon_deg.min()) - 0.001,
        "max_lat": float(walk.lat_deg.max()) + 0.001,
        "max_lon": float(walk.lon_deg.max()) + 0.001,
    }
    far = {"min_lat": 10.0, "min_lon": 10.0, "max_lat": 10.1, "max_lon": 10.1}
    areas = [
        http.post("/v1/areas", json={"name": n, "bounds": b}, headers=keys.headers("admin"))
        for n, b in (("walk", near), ("far", far))
    ]
    assert [a.status_code for a in areas] == [201, 201]
    assert (
        tus.upload(http, keys.headers(), drive["id"], "video", video, "hero7.mp4").status_code
        == 204
    )

    annotated = _wait_annotated(http, keys, drive["id"])
    assert annotated["state"] == "annotated", annotated["annotation"]
    summary = annotated["annotation"]
    assert isinstance(summary, dict)
    assert 110 <= summary["frames"] <= 120
    assert {"labels.npz", "report.json", "annotation.png"} <= set(summary["artifacts"])

    # The drive's state is written inside the job; the job's own record (and the map builds
    # it chains) are written as it ends, a moment later.
    def finished() -> list[dict[str, object]] | None:
        items: list[dict[str, object]] = http.get(
            "/v1/jobs", params={"drive_id": drive["id"]}, headers=keys.headers("admin")
        ).json()["items"]
        return items if all(j["status"] in ("succeeded", "failed") for j in items) else None

    [job] = wait_for(finished, 60, 0.2, "the annotate job to end")
    builds = http.get(
        "/v1/jobs", params={"kind": "map.build"}, headers=keys.headers("admin")
    ).json()["items"]
    assert [(b["payload"]["area_id"], b["parent_id"]) for b in builds] == [
        (areas[0].json()["id"], job["id"])
    ]
    assert (job["kind"], job["status"], job["progress"]) == ("annotate.drive", "succeeded", 1.0)
    assert job["result"]["frames"] == summary["frames"]
    storage = make_storage((data_dir / "blobs").resolve().as_uri())
    assert storage.get_bytes(f"jobs/{job['id']}/annotation.png")[:4] == b"\x89PNG"
    _assert_annotation_row(http, keys, settings, drive["id"], job["id"], summary)


def _assert_annotation_row(
    http: httpx.Client,
    keys: FleetKeys,
    settings: Settings,
    drive_id: str,
    job_id: str,
    summary: dict[str, Any],
) -> None:
    """The job's annotation is the drive's version 1 in drive_annotations, and the row names
    the stored frames and labels the API serves."""
    engine = make_engine(settings.resolved_database_url)
    try:
        with session_scope(make_sessionmaker(engine)) as session:
            [row] = session.scalars(
                select(DriveAnnotation).where(DriveAnnotation.drive_id == drive_id)
            ).all()
            session.expunge(row)
    finally:
        engine.dispose()
    assert (row.version, row.job_id, row.frame_count) == (1, job_id, summary["frames"])
    assert row.sample_fps == 10.0
    assert row.sizes == {"rgb_px": [[320, 180]], "gray_px": [160, 90]}
    report = http.get(f"/v1/drives/{drive_id}/annotation/report.json", headers=keys.headers())
    assert row.input_key == report.json()["input_key"]
    assert row.config == report.json()["config"]
    labels = http.get(f"/v1/drives/{drive_id}/labels", headers=keys.headers())
    assert labels.headers["navloc-labels-source"] == "gps"
    assert hashlib.sha256(labels.content).hexdigest() == row.labels_sha256
    storage = make_storage((settings.data_dir / "blobs").resolve().as_uri())
    assert storage.get_bytes(row.labels_key) == labels.content
    # The frames key is the folder a training reader opens (local storage: a path).
    frames = FrameStore((settings.data_dir / "blobs" / row.frames_key).resolve())
    assert len(frames) == row.frame_count
    rgb, _, _ = frames[0]
    assert rgb.shape == (180, 320, 3)


def _stored(input_key: str, labels_sha256: str) -> StoredAnnotation:
    config = {"frames": {"sample_fps": 10.0, "rgb_sizes_px": [[64, 36]], "gray_size_px": [32, 18]}}
    keys = {name: f"jobs/j/{name}" for name in ("frames/meta.json", "labels.npz", "report.json")}
    report = {"input_key": input_key, "config": config, "frames": {"frames_sampled": 5}}
    return StoredAnnotation(keys, labels_sha256, report)


def test_annotation_rows_grow_per_annotation_and_a_retry_adds_none(db: Session) -> None:
    fleet = Fleet(name=f"rows-{new_id()[:8]}")
    db.add(fleet)
    db.flush()
    drive = Drive(
        fleet_id=fleet.id, device_id="p", started_at=datetime.now(UTC), camera={}, labels={}
    )
    db.add(drive)
    db.flush()
    assert find_annotation(db, drive) is None
    add_annotation_row(db, "job-1", drive.id, _stored("k1", "s1"))
    add_annotation_row(db, "job-1", drive.id, _stored("k1", "s1"))  # the same job, retried
    [first] = db.scalars(select(DriveAnnotation).where(DriveAnnotation.drive_id == drive.id))
    assert (first.version, first.frames_key, first.frame_count) == (1, "jobs/j/frames", 5)
    assert first.sizes == {"rgb_px": [[64, 36]], "gray_px": [32, 18]}
    add_annotation_row(db, "job-2", drive.id, _stored("k2", "s2"))  # a re-annotation
    latest = latest_annotations(db, [drive.id])[drive.id]
    assert (latest.version, latest.input_key, latest.labels_sha256) == (2, "k2", "s2")
    drive.annotation = {"job_id": "job-2"}
    found = find_annotation(db, drive)
    assert found is not None and found.best_labels == LabelsRef("jobs/j/labels.npz", "s2")
    # A failed re-annotation: no annotation is served until one succeeds again.
    drive.annotation = {"job_id": "job-3", "error": "no_video_stream: ..."}
    assert find_annotation(db, drive) is None
