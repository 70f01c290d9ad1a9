"""Deleting drives removes everything made from them (issue 19 #7), and the storage listing
and the database prove it.

Real parts throughout: the API on a real port, a real worker building the map (and, with
../shared/data, annotating a real GoPro video into frames), tus uploads, the local blob store.
As in test_areas.py, the GPS drives' annotations are the artifacts a finished annotate job
stores (annotation needs video; the video test runs the real job). Models are registry rows, as
in test_models.py.
"""

import hashlib
from collections.abc import Callable, Iterable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from urllib.parse import urlparse
from urllib.request import url2pathname

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import Base, make_engine, make_sessionmaker, session_scope
from app.deletion import TRAIN_CACHE_PARTS
from app.models import (
    Blob,
    Drive,
    DriveAnnotation,
    DriveFile,
    Job,
    JobArtifact,
    JobStatus,
    MapVersion,
    ModelState,
    ModelVersion,
)
from app.tus import partial_paths
from ml.data.cache import FileCache
from ml.track import write_track_csv
from tests import tus_helpers as tus
from tests.app.test_annotate_job import GOPRO_CAMERA
from tests.app.test_areas import BOUNDS, ROUTES, _build, _mark_annotated, gps_track
from tests.conftest import FleetKeys, drive_body
from tests.jobs_helpers import api_and_worker, wait_for

GONE, KEPT, TWIN = "phone-gone", "phone-kept", "phone-twin"
# Where a deleted drive's id may still be named: lineage that says what was deleted.
ALLOWED = {
    ("map_versions", "drive_ids"),
    ("map_versions", "rebuild_reason"),
    ("model_versions", "drive_ids"),
    ("model_versions", "trained_on_deleted_drives"),
    ("model_versions", "annotation_versions"),
    ("audit_log", "target_id"),
    ("audit_log", "detail"),
}

Stack = tuple[httpx.Client, FleetKeys, Settings]
Record = Callable[[str, object], None]


@pytest.fixture
def stack(tmp_path: Path, database_factory) -> Iterator[Stack]:  # type: ignore[no-untyped-def]
    with api_and_worker(tmp_path, database_factory(), "deletion") as (http, keys, settings):
        yield http, keys, settings


def _factory(settings: Settings) -> Any:
    return make_sessionmaker(make_engine(settings.resolved_database_url))


def _blob_root(settings: Settings) -> Path:
    return Path(url2pathname(urlparse(settings.resolved_storage_url).path))


def _listing(root: Path) -> set[str]:
    """Every stored object (temp files start with '.': not objects)."""
    return {
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and not p.name.startswith(".")
    }


def _mentions(settings: Settings, ids: Iterable[str]) -> list[tuple[str, str, str]]:
    """(table, column, id) for every cell of the database that names one of the ids."""
    ids = list(ids)
    found = []
    with session_scope(_factory(settings)) as session:
        for table in Base.metadata.sorted_tables:
            for row in session.execute(select(table)).mappings():
                for column, value in row.items():
                    found += [(table.name, column, i) for i in ids if i in str(value)]
    return found


def _stored_keys(session: Session, drive_ids: list[str]) -> dict[str, str]:
    """storage key -> sha256 of everything stored for the drives, from the rows that name it."""
    keys: dict[str, str] = {}
    shas = set(
        session.scalars(select(DriveFile.blob_sha256).where(DriveFile.drive_id.in_(drive_ids)))
    )
    shas |= set(session.scalars(select(Drive.track_sha256).where(Drive.id.in_(drive_ids)))) - {None}
    keys |= {
        b.storage_key: b.sha256 for b in session.scalars(select(Blob).where(Blob.sha256.in_(shas)))
    }
    job_ids = set(
        session.scalars(
            select(DriveAnnotation.job_id).where(DriveAnnotation.drive_id.in_(drive_ids))
        )
    )
    job_ids |= set(session.scalars(select(Job.id).where(Job.drive_id.in_(drive_ids))))
    artifacts = session.scalars(select(JobArtifact).where(JobArtifact.job_id.in_(job_ids)))
    keys |= {a.storage_key: a.sha256 for a in artifacts}
    for version in session.scalars(select(MapVersion)):
        for drive_id in drive_ids:
            entry = version.files.get(f"labels-{drive_id}.npz")
            if entry is not None:
                keys[entry["storage_key"]] = entry["sha256"]
    return keys


def _state_keys(session: Session, drive_ids: list[str]) -> set[str]:
    """The build state of every map version built from one of the drives: it holds their
    passes (what the next build would update), so it goes with any of them."""
    keys = set()
    for version in session.scalars(select(MapVersion)):
        if set(drive_ids) & set(version.drive_ids):
            state = [e for name, e in version.files.items() if name.startswith("build/")]
            assert state, "a map version keeps its build state"
            keys |= {e["storage_key"] for e in state}
    return keys


def _new_drive(http: httpx.Client, keys: FleetKeys, device_id: str, minute: int) -> str:
    started = datetime(2026, 5, 1, 8, minute, tzinfo=UTC).isoformat()
    body = drive_body(device_id=device_id, started_at=started)
    resp = http.post("/v1/drives", json=body, headers=keys.headers())
    assert resp.status_code == 201, resp.text
    drive_id: str = resp.json()["id"]
    return drive_id


def _wait_annotated(http: httpx.Client, keys: FleetKeys, drive_id: str) -> dict[str, Any]:
    # A bound, not a timing: the 2 shared cores may be busy with other tests' jobs.
    def done() -> dict[str, Any] | None:
        drive: dict[str, Any] = http.get(f"/v1/drives/{drive_id}", headers=keys.headers()).json()
        return drive if drive["state"] in ("annotated", "failed") else None

    return wait_for(done, 600, 0.5, "the drive to be annotated")


def _model(
    settings: Settings, keys: FleetKeys, version: MapVersion, n: int, drive_ids: list[str]
) -> str:
    with session_scope(_factory(settings)) as session:
        model = ModelVersion(
            fleet_id=keys.id,
            area_id=version.area_id,
            kind="localizer",
            config_name="ours2",
            version=n,
            state=ModelState.candidate.value,
            map_version_id=version.id,
            map_version=version.version,
            train_config={"task": "localizer"},
            drive_ids=drive_ids,
            annotation_versions={d: {"split": "train"} for d in drive_ids},
            files={},
            metrics={},
        )
        session.add(model)
        session.flush()
        return model.id


def _leftovers(
    after: set[str], removed: set[str], mentions: list[tuple[str, str, str]], record: Record
) -> list[str]:
    """What of the deleted drives remains: stored objects, and database cells outside
    ALLOWED; recorded for bench/harden.py (its `deletion.leftover_objects`)."""
    left = sorted(after & removed) + [f"{t}.{c}" for t, c, _ in mentions if (t, c) not in ALLOWED]
    record("leftover_objects", len(left))
    return left


def test_deleting_a_devices_drives_leaves_nothing_of_them(
    stack: Stack, record_property: Record
) -> None:
    http, keys, settings = stack
    admin = keys.headers("admin")
    area = http.post("/v1/areas", json={"name": "block", "bounds": BOUNDS}, headers=admin)
    assert area.status_code == 201, area.text
    # Twelve GPS drives; the device to delete drove two of them (the same route twice).
    drives, csvs = [], []
    for i, route in enumerate(ROUTES * 2):
        drive_id = _new_drive(http, keys, GONE if i in (0, len(ROUTES)) else KEPT, i)
        track = gps_track(route, i, datetime(2026, 5, 1, 8, i, tzinfo=UTC).timestamp())
        csvs.append(write_track_csv(track))
        resp = tus.upload(http, keys.headers(), drive_id, "gps", csvs[-1], f"d{i}.csv")
        assert resp.status_code == 204, resp.text
        _mark_annotated(settings, drive_id, track)
        drives.append(drive_id)
    gone, kept = (
        [drives[0], drives[len(ROUTES)]],
        [d for i, d in enumerate(drives) if i not in (0, len(ROUTES))],
    )
    # Another device uploaded byte for byte the first deleted drive's file: one shared blob.
    twin = _new_drive(http, keys, TWIN, 30)
    assert tus.upload(http, keys.headers(), twin, "gps", csvs[0], "same.csv").status_code == 204
    # A partial upload of a deleted drive, left half sent.
    partial = tus.create(http, keys.headers(), gone[0], "gps", b"x" * 100, "half.csv")
    assert partial.status_code == 201, partial.text
    parts = partial_paths(
        settings.resolved_upload_dir, partial.headers["Location"].rsplit("/", 1)[-1]
    )
    assert parts[0].exists()

    job = _build(http, keys, area.json()["id"])
    assert job["status"] == "succeeded", job
    factory = _factory(settings)
    with session_scope(factory) as session:
        [version] = session.scalars(select(MapVersion).where(MapVersion.fleet_id == keys.id)).all()
        assert set(gone) <= set(version.drive_ids)
        assert f"labels-{gone[0]}.npz" in version.files  # the map refined its labels
        doomed = _stored_keys(session, gone)
        survivors = _stored_keys(session, [*kept, twin])
        state = _state_keys(session, gone)
        shared = {
            b.storage_key
            for b in session.scalars(
                select(Blob).where(Blob.sha256 == hashlib.sha256(csvs[0]).hexdigest())
            )
        }
    on_gone = _model(settings, keys, version, 1, [gone[0], kept[0]])
    on_kept = _model(settings, keys, version, 2, kept[:2])
    # The trainer's local cache holds a copy of one deleted and one kept file.
    cache = FileCache(settings.data_dir.joinpath(*TRAIN_CACHE_PARTS), 1 << 30, lambda k, d: None)
    cached = {}
    for key, sha in (next(iter(sorted(doomed.items()))), next(iter(sorted(survivors.items())))):
        cached[key] = cache.path_for(key, sha)
        cached[key].write_bytes(b"cached")

    root = _blob_root(settings)
    before = _listing(root)
    assert shared and shared <= set(doomed) & set(survivors)
    removable = (set(doomed) - set(survivors)) | state
    assert removable and removable <= before and set(survivors) <= before
    assert any("/frames" in k or k.endswith("labels.npz") for k in removable)

    resp = http.delete(f"/v1/devices/{GONE}/drives", headers=admin)
    assert resp.status_code == 200, resp.text
    body = resp.json()
    assert set(body["drive_ids"]) == set(gone)
    assert body["maps_marked"] == [version.id]
    assert body["models_marked"] == [on_gone]
    # The twin's file (a canonical CSV: its parsed track is the same bytes, the same blob).
    assert body["blobs_kept_shared"] == len(shared) == 1
    assert body["objects_deleted"] == len(removable)

    # Storage: exactly the deleted drives' objects went; everything else is intact.
    after = _listing(root)
    mentions = _mentions(settings, gone)
    assert _leftovers(after, removable, mentions, record_property) == []
    assert after == before - removable
    assert not [k for k in after for d in gone if d in k]
    folders = [p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_dir()]
    assert not [f for f in folders if not any(root.joinpath(f).iterdir())]  # no empty folder
    assert not parts[0].exists() and not parts[1].exists()
    assert not cached[next(iter(sorted(doomed)))].exists()
    assert cached[next(iter(sorted(survivors)))].exists()
    # The database names the drives only where it says what was deleted.
    assert ("audit_log", "target_id") in {(t, c) for t, c, _ in mentions}
    with session_scope(factory) as session:
        assert session.scalars(select(Drive.id).where(Drive.id.in_(gone))).all() == []
        assert session.scalar(select(Drive.id).where(Drive.id == twin)) == twin
        assert (
            len(session.scalars(select(Drive).where(Drive.fleet_id == keys.id)).all())
            == len(kept) + 1
        )

    # The map is marked for a rebuild; the model trained on a deleted drive says so.
    area_id = area.json()["id"]
    read = http.get(f"/v1/areas/{area_id}/maps/{version.version}", headers=admin).json()
    assert read["needs_rebuild"] is True
    assert all(d in read["rebuild_reason"] for d in gone)
    marked = http.get(f"/v1/models/{on_gone}", headers=admin).json()
    assert marked["trained_on_deleted_drives"] == [gone[0]]
    assert (
        http.get(f"/v1/models/{on_kept}", headers=admin).json()["trained_on_deleted_drives"] == []
    )
    # Kept drives still serve their labels (the map's refinement of them included).
    labels = http.get(f"/v1/drives/{kept[0]}/labels", headers=keys.headers())
    assert labels.status_code == 200 and labels.headers["Navloc-Labels-Source"].startswith("map")

    audit = http.get("/v1/audit", params={"action": "drive.delete"}, headers=admin).json()["items"]
    assert sorted(e["target_id"] for e in audit) == sorted(gone)
    [bulk] = http.get("/v1/audit", params={"target_id": GONE}, headers=admin).json()["items"]
    assert bulk["action"] == "device.drives.delete" and set(bulk["detail"]["drive_ids"]) == set(
        gone
    )
    # Nothing of that device is left to delete.
    again = http.delete(f"/v1/devices/{GONE}/drives", headers=admin)
    assert again.status_code == 404 and again.json()["code"] == "device_not_found"


def test_a_running_annotate_job_refuses_the_deletion_and_nothing_changes(
    http: httpx.Client, settings: Settings, fleet: FleetKeys
) -> None:
    drive_id = _new_drive(http, fleet, "phone-busy", 0)
    with session_scope(_factory(settings)) as session:
        job = Job(
            kind="annotate.drive",
            fleet_id=fleet.id,
            drive_id=drive_id,
            payload={"drive_id": drive_id},
            status=JobStatus.running.value,
        )
        session.add(job)
        session.flush()
        job_id = job.id
    for url in (f"/v1/drives/{drive_id}", "/v1/devices/phone-busy/drives"):
        resp = http.delete(url, headers=fleet.headers("admin"))
        assert resp.status_code == 409, resp.text
        assert resp.headers["content-type"] == "application/problem+json"
        assert resp.json()["code"] == "drive_busy" and job_id in resp.json()["fix"]
    assert http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).status_code == 200
    audit = http.get("/v1/audit", headers=fleet.headers("admin")).json()["items"]
    assert [e for e in audit if e["action"].endswith("delete")] == []


def test_a_running_map_build_over_the_drive_refuses_its_deletion(
    http: httpx.Client, settings: Settings, fleet: FleetKeys
) -> None:
    """It read the drive at its start; the version it records would be built from it."""
    area = http.post(
        "/v1/areas", json={"name": "block", "bounds": BOUNDS}, headers=fleet.headers("admin")
    ).json()
    inside = {"min_lat": 60.169, "min_lon": 24.939, "max_lat": 60.171, "max_lon": 24.941}
    outside = {"min_lat": 10.0, "min_lon": 10.0, "max_lat": 10.1, "max_lon": 10.1}
    drives = {}
    with session_scope(_factory(settings)) as session:
        for name, bounds in (("inside", inside), ("outside", outside)):
            drive_id = _new_drive(http, fleet, f"phone-{name}", 0)
            drive = session.get_one(Drive, drive_id)
            drive.state, drive.annotation = "annotated", {"job_id": "j", "bounds": bounds}
            drives[name] = drive_id
        build = Job(
            kind="map.build",
            fleet_id=fleet.id,
            payload={"area_id": area["id"]},
            status=JobStatus.running.value,
        )
        session.add(build)
        session.flush()
        build_id = build.id
    refused = http.delete(f"/v1/drives/{drives['inside']}", headers=fleet.headers("admin"))
    assert refused.status_code == 409, refused.text
    assert refused.json()["code"] == "map_build_running" and build_id in refused.json()["fix"]
    # A drive the area's build never reads goes at once.
    done = http.delete(f"/v1/drives/{drives['outside']}", headers=fleet.headers("admin"))
    assert done.status_code == 204, done.text
    with session_scope(_factory(settings)) as session:
        session.get_one(Job, build_id).status = JobStatus.succeeded.value
    done = http.delete(f"/v1/drives/{drives['inside']}", headers=fleet.headers("admin"))
    assert done.status_code == 204, done.text


def test_deleting_an_annotated_video_drive_removes_its_frames(
    stack: Stack, shared_data: Path, record_property: Record
) -> None:
    http, keys, settings = stack
    # About deletion, not privacy (test_privacy_setting.py): blurring 115 GoPro frames would
    # cost minutes of CPU in each database's pass.
    off = http.patch(
        "/v1/fleet/settings", json={"blur_frames": False}, headers=keys.headers("admin")
    )
    assert off.status_code == 200, off.text
    drive_id = http.post(
        "/v1/drives",
        json=drive_body(camera=GOPRO_CAMERA, started_at="2019-05-06T18:15:07Z"),
        headers=keys.headers(),
    ).json()["id"]
    video = (shared_data / "gopro_gpmf_walk" / "gopro_hero7_walk.mp4").read_bytes()
    assert (
        tus.upload(http, keys.headers(), drive_id, "video", video, "hero7.mp4").status_code == 204
    )
    annotated = _wait_annotated(http, keys, drive_id)
    assert annotated["state"] == "annotated", annotated["annotation"]
    with session_scope(_factory(settings)) as session:
        doomed = _stored_keys(session, [drive_id])
        [job_id] = session.scalars(select(Job.id).where(Job.drive_id == drive_id)).all()
    root = _blob_root(settings)
    before = _listing(root)
    frames = [k for k in before if k.startswith(f"jobs/{job_id}/frames/")]
    assert len(frames) > 1 and set(doomed) <= before
    assert {f"jobs/{job_id}/labels.npz", f"jobs/{job_id}/annotation.png"} <= set(doomed)

    resp = http.delete(f"/v1/drives/{drive_id}", headers=keys.headers("admin"))
    assert resp.status_code == 204, resp.text
    after = _listing(root)
    mentions = _mentions(settings, [drive_id, job_id])
    assert _leftovers(after, set(doomed), mentions, record_property) == []
    assert after == before - set(doomed)
    assert not [k for k in after if job_id in k]
    assert not (root / "jobs" / job_id).exists()  # not even its empty folders stay
    [entry] = http.get(
        "/v1/audit", params={"target_id": drive_id}, headers=keys.headers("admin")
    ).json()["items"]
    assert entry["action"] == "drive.delete" and entry["detail"]["objects_deleted"] == len(doomed)
