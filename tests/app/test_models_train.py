"""Retrain through the API on a real worker (issue 17): POST /v1/areas/{id}/train trains a
localizer and a navigator on the area's drives, exports ONNX, records the candidates with
their lineage, and the chained evaluation scores each beside the active model.

The drives are the served world's (tests/app/serving_world.py), stored as the annotate and
map jobs store them: each drive's frames, GPS-only labels and report as a succeeded
annotate.drive job's artifacts with its DriveAnnotation row, and the map-refined labels as the
active map version's `labels-<drive>.npz`, so the train job's best labels are the refined ones.
"""

import json
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import onnx as onnx_lib
import pytest

from app.config import Settings
from app.db import migrate, session_scope
from app.main import create_app
from app.models import (
    Drive,
    DriveAnnotation,
    DriveState,
    Job,
    JobArtifact,
    JobStatus,
)
from app.server import serve_in_thread
from ml.data.record import read_manifest
from ml.roadmap.mapjson import road_map_from_json
from tests.app.serving_world import (
    Served,
    add_map_version,
    area_around,
    db,
)
from tests.app.serving_world import file_entry as _entry
from tests.conftest import CAMERA, FleetKeys, new_fleet
from tests.jobs_helpers import fast_settings, make_worker, wait_for

pytestmark = pytest.mark.slow


def store_area(settings: Settings, fleet: FleetKeys, prepared: Path) -> str:
    """The prepared drives and map as a fleet's annotated drives and active map version."""
    doc = json.loads((prepared / "map.json").read_text())
    road_map, frame = road_map_from_json(doc)
    with session_scope(db(settings)) as session:
        area = area_around(session, fleet.id, road_map, frame)
        files = {
            "map.json": _entry(
                settings, f"t/{area.id}/map.json", json.dumps(doc).encode(), "application/json"
            )
        }
        drive_ids = []
        for record in read_manifest(prepared / "manifest.json"):
            drive = Drive(
                fleet_id=fleet.id,
                device_id="sim",
                started_at=datetime(2026, 6, 1, tzinfo=UTC),
                camera=CAMERA,
                state=DriveState.annotated.value,
            )
            session.add(drive)
            session.flush()
            job = Job(
                kind="annotate.drive",
                fleet_id=fleet.id,
                status=JobStatus.succeeded.value,
                payload={"drive_id": drive.id},
            )
            session.add(job)
            session.flush()
            annotated = prepared / "drives" / record.drive_id
            keys = {}
            for path in sorted(annotated.rglob("*")):
                if not path.is_file():
                    continue
                name = path.relative_to(annotated).as_posix()
                entry = _entry(settings, f"jobs/{job.id}/{name}", path.read_bytes(), "x")
                keys[name] = entry
                session.add(
                    JobArtifact(
                        job_id=job.id,
                        name=name,
                        storage_key=entry["storage_key"],
                        sha256=entry["sha256"],
                        size_bytes=entry["size_bytes"],
                    )
                )
            drive.annotation = {"job_id": job.id}
            session.add(
                DriveAnnotation(
                    drive_id=drive.id,
                    version=1,
                    job_id=job.id,
                    frames_key=f"jobs/{job.id}/frames",
                    labels_key=keys["labels.npz"]["storage_key"],
                    labels_sha256=keys["labels.npz"]["sha256"],
                    report_key=keys["report.json"]["storage_key"],
                    frame_count=1,
                    sample_fps=5.0,
                    sizes={},
                    input_key=keys["labels.npz"]["sha256"],
                )
            )
            refined = (prepared / "labels" / f"{record.drive_id}.npz").read_bytes()
            files[f"labels-{drive.id}.npz"] = {
                **_entry(settings, f"t/{area.id}/labels-{drive.id}.npz", refined, "x"),
                "source_sha256": keys["labels.npz"]["sha256"],
                "frames_refined": 100,
            }
            drive_ids.append(drive.id)
        add_map_version(session, area, 1, files, drive_ids)
        return area.id


# A training step can take seconds on 2 busy cores; the short test lease (3 s) would count
# the worker as lost mid-step. Production's default lease is 30 s.
LEASE_S = 120.0


@pytest.fixture
def stack(
    tmp_path: Path, database_factory: Any
) -> Iterator[tuple[httpx.Client, FleetKeys, Settings]]:
    settings = fast_settings(tmp_path / "var", database_factory(), job_lease_s=LEASE_S)
    migrate(settings)
    keys = new_fleet(settings)
    worker = make_worker(
        "train",
        settings.data_dir,
        settings.resolved_database_url,
        tmp_path,
        extra_env={"NAVLOC_JOB_LEASE_S": str(LEASE_S)},
    )
    with (
        serve_in_thread(create_app(settings)) as url,
        httpx.Client(base_url=url, timeout=60) as http,
    ):
        worker.start()
        try:  # stopped also when it never gets ready: a slow start must not leak a worker
            worker.wait_ready()
            yield http, keys, settings
        finally:
            worker.stop()


# Tiny and short (2 shared cores): this tests the flow, not what the nets learn.
SMALL_SEG = {
    "method": "seg",
    "out_width_px": 64,
    "out_height_px": 64,
    "dot_radius_px": 8.0,
    "width": 8,
}
LOCALIZER = {"kind": "localizer", "name": "seg", "task_options": SMALL_SEG, "steps": 4}
NAVIGATOR = {"kind": "navigator", "name": "ours", "task_options": {"method": "ours"}, "steps": 2}


def _train(
    http: httpx.Client, keys: FleetKeys, area_id: str, *configs: dict[str, Any]
) -> dict[str, Any]:
    r = http.post(
        f"/v1/areas/{area_id}/train",
        json={"configs": [{**c, "batch_size": 8} for c in configs]},
        headers=keys.headers("admin"),
    )
    assert r.status_code == 202, r.text
    body: dict[str, Any] = r.json()
    return body


def _settled(http: httpx.Client, keys: FleetKeys, model_id: str) -> dict[str, Any]:
    """The model once trained and evaluated (or failed)."""

    def done() -> dict[str, Any] | None:
        m: dict[str, Any] = http.get(f"/v1/models/{model_id}", headers=keys.headers("admin")).json()
        return m if m["state"] == "failed" or m["evaluation"] is not None else None

    try:
        return wait_for(done, 900, 1.0, f"model {model_id} to be trained and evaluated")
    except TimeoutError:
        jobs = http.get("/v1/jobs", headers=keys.headers("admin")).json()["items"]
        raise AssertionError(
            f"jobs: {[(j['kind'], j['status'], j['error']) for j in jobs]}"
        ) from None


def test_retrain_evaluate_promote_through_the_api(
    stack: tuple[httpx.Client, FleetKeys, Settings],
    served: Served,
) -> None:
    http, keys, settings = stack
    area_id = store_area(settings, keys, served.prepared)
    queued = _train(http, keys, area_id, LOCALIZER, NAVIGATOR)
    assert [j["kind"] for j in queued["jobs"]] == ["train.localizer", "train.navigator"]
    assert [m["state"] for m in queued["models"]] == ["training", "training"]
    for model in queued["models"]:
        got = _settled(http, keys, model["id"])
        assert got["state"] == "candidate", got["error"]
        assert {f["name"] for f in got["files"]} >= {"checkpoint.pt", "config.json", "model.onnx"}
        assert got["metrics"]["onnx_max_abs_diff"] <= 1e-4
        assert got["metrics"]["step"] == got["train_config"]["steps"]
        lineage = got["annotation_versions"]
        assert set(lineage) == set(got["drive_ids"]) and len(lineage) == 3
        assert {v["split"] for v in lineage.values()} == {"train", "test"}
        assert all(v["labels_source"] == "map v1" for v in lineage.values())
        ev = got["evaluation"]
        assert ev["active"] is None and ev["active_model_id"] is None
        assert ev["test_drives"] == sorted(d for d, v in lineage.items() if v["split"] == "test")
        assert got["headline"]["candidate"] is None or got["headline"]["candidate"] >= 0
        onnx = http.get(f"/v1/models/{model['id']}/onnx", headers=keys.headers("driver"))
        assert onnx.status_code == 200
        onnx_lib.checker.check_model(onnx_lib.load_from_string(onnx.content))
    first = queued["models"][0]["id"]
    promoted = http.post(f"/v1/models/{first}/promote", json={}, headers=keys.headers("admin"))
    assert promoted.status_code == 200, promoted.text
    # A second localizer is evaluated beside the active one, on the same held-out drive.
    second = _train(http, keys, area_id, {**LOCALIZER, "steps": 2})["models"][0]["id"]
    got = _settled(http, keys, second)
    ev = got["evaluation"]
    assert ev["active_model_id"] == first and ev["active"] is not None
    head = got["headline"]
    r = http.post(f"/v1/models/{second}/promote", json={}, headers=keys.headers("admin"))
    if head["candidate"] is not None and head["active"] is not None:
        worse = head["candidate"] > head["active"]
        assert r.status_code == (409 if worse else 200), (head, r.text)


def test_bad_task_options_fail_the_model(
    stack: tuple[httpx.Client, FleetKeys, Settings],
    served: Served,
) -> None:
    http, keys, settings = stack
    area_id = store_area(settings, keys, served.prepared)
    bad = {**LOCALIZER, "task_options": {"method": "crystal-ball"}}
    model_id = _train(http, keys, area_id, bad)["models"][0]["id"]
    got = _settled(http, keys, model_id)
    assert got["state"] == "failed" and "method" in got["error"]
    r = http.post(
        f"/v1/models/{model_id}/promote", json={"force": True}, headers=keys.headers("admin")
    )
    assert r.status_code == 409 and r.json()["code"] == "model_not_promotable"
    # Too few drives and unknown drives are refused before anything is queued.
    r = http.post(
        f"/v1/areas/{area_id}/train",
        json={"configs": [LOCALIZER], "drive_ids": ["nope"]},
        headers=keys.headers("admin"),
    )
    assert r.status_code == 422 and r.json()["field"] == "drive_ids.0"
