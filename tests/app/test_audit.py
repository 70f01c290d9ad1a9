"""The audit log: record() commits with the action it records, and GET /v1/audit shows an
admin their own fleet's entries (issue 19 #8)."""

from collections.abc import Iterator
from datetime import datetime, timedelta
from typing import Any

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.audit import record
from app.auth import Principal
from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import ApiKey, AuditEntry, Drive, DriveState, Fleet, ModelState, Role
from tests.app import test_models
from tests.conftest import FleetKeys, drive_body


@pytest.fixture
def factory(settings: Settings) -> Iterator[sessionmaker[Session]]:
    engine = make_engine(settings.resolved_database_url)
    yield make_sessionmaker(engine)
    engine.dispose()


def _admin(factory: sessionmaker[Session], fleet: FleetKeys) -> Principal:
    with session_scope(factory) as session:
        key = session.scalars(
            select(ApiKey).where(ApiKey.fleet_id == fleet.id, ApiKey.role == Role.admin.value)
        ).one()
        return Principal(key_id=key.id, fleet_id=fleet.id, role=Role.admin)


def _entries(factory: sessionmaker[Session], fleet_id: str) -> list[AuditEntry]:
    with session_scope(factory) as session:
        return list(session.scalars(select(AuditEntry).where(AuditEntry.fleet_id == fleet_id)))


def test_record_commits_with_its_action_and_a_failed_action_leaves_none(
    factory: sessionmaker[Session], fleet: FleetKeys
) -> None:
    admin = _admin(factory, fleet)

    def failing_action() -> None:
        with session_scope(factory) as session:
            session.get_one(Fleet, fleet.id).blur_frames = False
            record(session, admin, "fleet.blur_frames", "fleet", fleet.id, {"blur_frames": False})
            raise RuntimeError("the action fails after recording")

    with pytest.raises(RuntimeError):
        failing_action()
    assert _entries(factory, fleet.id) == []
    with session_scope(factory) as session:
        assert session.get_one(Fleet, fleet.id).blur_frames is True  # the default

    with session_scope(factory) as session:
        session.get_one(Fleet, fleet.id).blur_frames = False
        record(session, admin, "fleet.blur_frames", "fleet", fleet.id, {"blur_frames": False})
    [entry] = _entries(factory, fleet.id)
    assert (entry.actor_key_id, entry.actor_role) == (admin.key_id, "admin")
    assert (entry.action, entry.target_type, entry.target_id) == (
        "fleet.blur_frames",
        "fleet",
        fleet.id,
    )
    assert entry.detail == {"blur_frames": False}
    assert entry.created_at.tzinfo is not None


def test_record_takes_the_api_key_row_too(factory: sessionmaker[Session], fleet: FleetKeys) -> None:
    with session_scope(factory) as session:
        key = session.scalars(
            select(ApiKey).where(ApiKey.fleet_id == fleet.id, ApiKey.role == Role.driver.value)
        ).one()
        record(session, key, "drive.delete", "drive", "d1")
        key_id = key.id
    [entry] = _entries(factory, fleet.id)
    assert (entry.actor_key_id, entry.actor_role, entry.detail) == (key_id, "driver", {})


def _audit(http: httpx.Client, keys: FleetKeys, **params: str) -> list[dict[str, Any]]:
    resp = http.get("/v1/audit", params=params, headers=keys.headers("admin"))
    assert resp.status_code == 200, resp.text
    items: list[dict[str, Any]] = resp.json()["items"]
    return items


def _annotated_drives(
    http: httpx.Client, factory: sessionmaker[Session], fleet: FleetKeys
) -> list[str]:
    """Two drives in the `annotated` state, which is all a queued retrain checks."""
    ids = []
    for _ in range(2):
        resp = http.post("/v1/drives", json=drive_body(), headers=fleet.headers())
        assert resp.status_code == 201, resp.text
        ids.append(resp.json()["id"])
    with session_scope(factory) as session:
        for drive_id in ids:
            session.get_one(Drive, drive_id).state = DriveState.annotated.value
    return ids


def test_admin_actions_are_logged_and_only_the_fleets_admin_reads_them(
    http: httpx.Client,
    settings: Settings,
    factory: sessionmaker[Session],
    fleet: FleetKeys,
    other_fleet: FleetKeys,
) -> None:
    admin = fleet.headers("admin")
    made = http.post("/v1/keys", json={"role": "driver", "name": "van 7"}, headers=admin)
    assert made.status_code == 201, made.text
    key_id = made.json()["id"]
    assert http.delete(f"/v1/keys/{key_id}", headers=admin).status_code == 204
    assert http.delete(f"/v1/keys/{key_id}", headers=admin).status_code == 204  # no-op

    world = test_models.make_area(settings, fleet)
    area_id = world.area_id
    nodes = {"nodes": [{"lat": 60.17, "lon": 24.94, "radius_m": 15}]}
    assert http.put(f"/v1/areas/{area_id}/nodes", json=nodes, headers=admin).status_code == 200
    build = http.post(f"/v1/areas/{area_id}/maps", headers=admin)
    assert build.status_code == 202, build.text
    activate = http.post(f"/v1/areas/{area_id}/maps/1/activate", headers=admin)
    assert activate.status_code == 200, activate.text
    drive_ids = _annotated_drives(http, factory, fleet)
    train = http.post(
        f"/v1/areas/{area_id}/train",
        json={
            "configs": [{"kind": "localizer", "name": "ours2", "steps": 1}],
            "drive_ids": drive_ids,
        },
        headers=admin,
    )
    assert train.status_code == 202, train.text
    first, second = (
        test_models.make_model(
            settings, fleet, world, version=100 + i, state=ModelState.candidate, kind="navigator"
        )
        for i in range(2)
    )
    for model_id in (first, second):
        resp = http.post(
            f"/v1/models/{model_id}/promote", json={"force": True, "reason": "r"}, headers=admin
        )
        assert resp.status_code == 200, resp.text
    assert http.post(f"/v1/models/{second}/rollback", headers=admin).status_code == 200
    # Refused actions leave no entry: a promote of a retired model, a revoke of one's own key.
    own_key = _admin(factory, fleet).key_id
    assert http.delete(f"/v1/keys/{own_key}", headers=admin).status_code == 409

    entries = _audit(http, fleet)
    me = _admin(factory, fleet).key_id
    assert {(e["actor_key_id"], e["actor_role"]) for e in entries} == {(me, "admin")}
    newest_first = [(e["action"], e["target_id"]) for e in entries]
    assert newest_first == [
        ("model.rollback", second),
        ("model.promote", second),
        ("model.promote", first),
        ("model.train", area_id),
        ("map.activate", world.map_ids[0]),
        ("map.build", area_id),
        ("area.nodes.replace", area_id),
        ("key.revoke", key_id),
        ("key.create", key_id),
    ]
    by_action = {e["action"]: e for e in reversed(entries)}
    assert by_action["key.create"]["detail"] == {"role": "driver", "name": "van 7"}
    assert by_action["map.build"]["detail"] == {"job_id": build.json()["id"]}
    assert by_action["model.train"]["detail"]["drive_ids"] == drive_ids
    assert by_action["model.train"]["detail"]["models"] == [m["id"] for m in train.json()["models"]]
    assert by_action["model.rollback"]["detail"] == {"restored_id": first}
    assert by_action["model.promote"]["detail"]["force"] is True

    # Another fleet's admin sees none of it; a driver may not read the log at all.
    assert _audit(http, other_fleet) == []
    driver = http.get("/v1/audit", headers=fleet.headers("driver"))
    assert driver.status_code == 403
    assert driver.headers["content-type"] == "application/problem+json"


def test_audit_filters_and_pages(
    http: httpx.Client, factory: sessionmaker[Session], fleet: FleetKeys
) -> None:
    admin = fleet.headers("admin")
    made = [
        http.post("/v1/keys", json={"role": "device"}, headers=admin).json()["id"] for _ in range(3)
    ]
    http.delete(f"/v1/keys/{made[0]}", headers=admin)
    assert [e["target_id"] for e in _audit(http, fleet, action="key.create")] == made[::-1]
    assert [e["action"] for e in _audit(http, fleet, target_id=made[0])] == [
        "key.revoke",
        "key.create",
    ]
    assert len(_audit(http, fleet, target_type="key")) == 4
    assert _audit(http, fleet, target_type="model") == []

    # since / until bound created_at; a page of one at a time walks all four, none twice.
    entries = _audit(http, fleet)
    oldest = datetime.fromisoformat(entries[-1]["created_at"])
    newest = datetime.fromisoformat(entries[0]["created_at"])
    assert len(_audit(http, fleet, since=oldest.isoformat())) == 4
    assert _audit(http, fleet, since=(newest + timedelta(seconds=1)).isoformat()) == []
    assert _audit(http, fleet, until=oldest.isoformat()) == []
    seen, cursor = [], None
    while True:
        params = {"limit": "1", **({"cursor": cursor} if cursor else {})}
        page = http.get("/v1/audit", params=params, headers=admin).json()
        seen += [e["id"] for e in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == [e["id"] for e in entries]

    for params, field in (
        ({"since": "2026-01-01T00:00:00"}, "since"),
        ({"cursor": "nope"}, "cursor"),
    ):
        bad = http.get("/v1/audit", params=params, headers=admin)
        assert bad.status_code == 400, bad.text
        assert bad.headers["content-type"] == "application/problem+json"
        body = bad.json()
        assert body["field"] == field and body["fix"] and body["code"]
    assert http.get("/v1/audit", params={"limit": "0"}, headers=admin).status_code == 422
