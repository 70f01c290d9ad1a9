"""API keys: hashed at rest, shown once, revocable; another fleet's objects stay its own.

Every route against every role and fleet is tests/app/test_roles.py, built from the OpenAPI
document and the access table next to the routes (app/access.py).
"""

import base64
import hashlib
import uuid
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import ApiKey, Job
from tests.conftest import FleetKeys, drive_body

TUS = {"Tus-Resumable": "1.0.0"}


def _job(settings: Settings, fleet: FleetKeys) -> str:
    engine = make_engine(settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        job = Job(fleet_id=fleet.id, kind="test.write", status="failed")
        session.add(job)
        session.flush()
        job_id = job.id
    engine.dispose()
    return job_id


def _objects(http: httpx.Client, fleet: FleetKeys, settings: Settings) -> dict[str, str]:
    """One object of each kind in `fleet`, to fill path parameters."""
    drive = http.post("/v1/drives", json=drive_body(), headers=fleet.headers()).json()
    meta = ",".join(
        f"{k} {base64.b64encode(v.encode()).decode()}"
        for k, v in {
            "drive_id": drive["id"],
            "kind": "gps",
            "filename": "a.gpx",
            "sha256": hashlib.sha256(b"x").hexdigest(),
        }.items()
    )
    resp = http.post(
        "/v1/uploads",
        headers={**fleet.headers(), **TUS, "Upload-Length": "10", "Upload-Metadata": meta},
    )
    assert resp.status_code == 201, resp.text
    keys = http.get("/v1/keys", headers=fleet.headers("admin")).json()
    area = http.post("/v1/areas", json=_area_body(), headers=fleet.headers("admin"))
    assert area.status_code == 201, area.text
    return {
        "area_id": area.json()["id"],
        "version": "1",
        "name": "map.json",
        "drive_id": drive["id"],
        "upload_id": resp.headers["Location"].rsplit("/", 1)[1],
        "key_id": next(k["id"] for k in keys if k["role"] == "driver"),
        "job_id": _job(settings, fleet),
    }


def _area_body() -> dict[str, Any]:
    bounds = {"min_lat": 60.16, "min_lon": 24.93, "max_lat": 60.18, "max_lon": 24.96}
    return {"name": f"area-{uuid.uuid4().hex[:8]}", "bounds": bounds}


def test_another_fleet_cannot_see_or_delete_a_drive(
    settings: Settings, http: httpx.Client, fleet: FleetKeys, other_fleet: FleetKeys
) -> None:
    params = _objects(http, fleet, settings)
    listing = http.get("/v1/drives", headers=other_fleet.headers()).json()
    assert params["drive_id"] not in {d["id"] for d in listing["items"]}
    assert (
        http.delete(
            f"/v1/drives/{params['drive_id']}", headers=other_fleet.headers("admin")
        ).status_code
        == 404
    )
    assert http.get(f"/v1/drives/{params['drive_id']}", headers=fleet.headers()).status_code == 200


def test_keys_are_stored_hashed_and_shown_once(http: httpx.Client, fleet: FleetKeys, db) -> None:  # type: ignore[no-untyped-def]
    resp = http.post(
        "/v1/keys", json={"role": "driver", "name": "car 7"}, headers=fleet.headers("admin")
    )
    assert resp.status_code == 201
    created = resp.json()
    plaintext = created["key"]
    row = db.scalar(select(ApiKey).where(ApiKey.id == created["id"]))
    assert row is not None and plaintext not in (row.secret_sha256, row.prefix)
    assert row.secret_sha256 == hashlib.sha256(plaintext.split("_", 2)[2].encode()).hexdigest()
    listed = http.get("/v1/keys", headers=fleet.headers("admin")).json()
    assert all("key" not in k for k in listed)
    me = http.get("/v1/me", headers={"Authorization": f"Bearer {plaintext}"})
    assert me.json()["role"] == "driver" and me.json()["fleet_name"] == fleet.name


def test_revoked_key_is_refused(http: httpx.Client, fleet: FleetKeys) -> None:
    created = http.post("/v1/keys", json={"role": "device"}, headers=fleet.headers("admin")).json()
    auth = {"Authorization": f"Bearer {created['key']}"}
    assert http.get("/v1/drives", headers=auth).status_code == 200
    assert (
        http.delete(f"/v1/keys/{created['id']}", headers=fleet.headers("admin")).status_code == 204
    )
    resp = http.get("/v1/drives", headers=auth)
    assert resp.status_code == 401 and resp.json()["code"] == "invalid_api_key"


@pytest.mark.parametrize(
    "header",
    [
        {"Authorization": "Bearer nvl_nothere_abc"},
        {"Authorization": "Bearer garbage"},
        {"X-API-Key": "nvl_x_y"},
        {"Authorization": "Basic dXNlcjpwYXNz"},
    ],
)
def test_bad_keys_get_401(http: httpx.Client, header: dict[str, str]) -> None:
    resp = http.get("/v1/drives", headers=header)
    assert resp.status_code == 401
    assert resp.headers["www-authenticate"].startswith("Bearer")


def test_x_api_key_header_works(http: httpx.Client, fleet: FleetKeys) -> None:
    assert http.get("/v1/me", headers={"X-API-Key": fleet.driver}).json()["role"] == "driver"


def test_admin_cannot_revoke_its_own_key(http: httpx.Client, fleet: FleetKeys) -> None:
    me = http.get("/v1/me", headers=fleet.headers("admin")).json()
    resp = http.delete(f"/v1/keys/{me['key_id']}", headers=fleet.headers("admin"))
    assert resp.status_code == 409
