"""The audit log: record() commits with the action it records, and GET /v1/audit shows an
admin their own fleet's entries (issue 19 #8)."""

from collections.abc import Iterator

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.audit import record
from app.auth import Principal
from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import ApiKey, AuditEntry, Fleet, Role
from tests.conftest import FleetKeys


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
