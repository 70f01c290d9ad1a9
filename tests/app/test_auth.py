"""Every route of the app: 401 without a key, 403 for a wrong role, 404 for another fleet."""

import base64
import hashlib
import re
import uuid
from typing import Any

import httpx
import pytest
from fastapi.routing import APIRoute
from sqlalchemy import select

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.deps import RequireRole
from app.main import PUBLIC_ROUTES, create_app, iter_api_routes
from app.models import ApiKey, Job, Role
from tests.conftest import FleetKeys, drive_body

TUS = {"Tus-Resumable": "1.0.0"}


def _roles(route: APIRoute) -> frozenset[Role] | None:
    found = []
    stack = list(route.dependant.dependencies)
    while stack:
        dep = stack.pop()
        if isinstance(dep.call, RequireRole):
            found.append(dep.call.roles)
        stack.extend(dep.dependencies)
    assert len(found) <= 1, f"{route.path} declares its roles more than once"
    return found[0] if found else None


def _routes(settings: Settings) -> list[tuple[str, str, APIRoute]]:
    app = create_app(settings)
    return [
        (method, route.path, route)
        for route in iter_api_routes(app.routes)
        for method in sorted(route.methods)
    ]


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


# Valid bodies and queries, so that a caller with the right role meets the fleet check (404)
# rather than request validation (422).
BODIES: dict[tuple[str, str], dict[str, Any]] = {
    ("POST", "/v1/drives"): drive_body(),
    ("POST", "/v1/keys"): {"role": "device"},
    ("PUT", "/v1/areas/{area_id}/nodes"): {"nodes": []},
    ("POST", "/v1/areas/{area_id}/node-proposals/accept"): {"node_ids": None},
    ("POST", "/v1/areas/{area_id}/collection-plan"): {"budget_m": 1000.0},
}
QUERIES: dict[tuple[str, str], dict[str, str]] = {
    ("GET", "/v1/areas/{area_id}/route"): {"from": "60.17,24.94", "heading": "0", "to": "n1"},
}


def _call(
    http: httpx.Client, method: str, path: str, params: dict[str, str], key: str | None
) -> httpx.Response:
    url = re.sub(r"\{(\w+):\w+\}", r"{\1}", path).format(**params)  # {name:path} -> {name}
    headers: dict[str, str] = {**TUS, "Upload-Offset": "0"}
    if key:
        headers["Authorization"] = f"Bearer {key}"
    body = _area_body() if (method, path) == ("POST", "/v1/areas") else BODIES.get((method, path))
    if method == "PATCH":
        headers["Content-Type"] = "application/offset+octet-stream"
        return http.request(method, url, headers=headers, content=b"")
    query = QUERIES.get((method, path))
    return http.request(method, url, headers=headers, json=body, params=query)


def test_every_route_checks_key_role_and_fleet(
    settings: Settings, http: httpx.Client, fleet: FleetKeys, other_fleet: FleetKeys
) -> None:
    params = _objects(http, fleet, settings)
    walked = 0
    for method, path, route in _routes(settings):
        roles = _roles(route)
        if (method, path) in PUBLIC_ROUTES:
            assert roles is None, f"{method} {path} is public but declares roles"
            continue
        assert roles is not None, f"{method} {path} declares no role"
        walked += 1

        resp = _call(http, method, path, params, None)
        assert resp.status_code == 401, (method, path, resp.text)
        if method != "HEAD":
            assert resp.headers["content-type"] == "application/problem+json"
            assert resp.json()["field"] == "Authorization"

        for role in set(Role) - roles:
            resp = _call(http, method, path, params, getattr(fleet, role.value))
            assert resp.status_code == 403, (method, path, role, resp.text)

        if route.dependant.path_params:
            for role in roles:
                resp = _call(http, method, path, params, getattr(other_fleet, role.value))
                assert resp.status_code == 404, (method, path, role, resp.text)
    assert walked >= 10


def test_fleet_objects_stay_after_the_walk(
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
