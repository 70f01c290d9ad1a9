"""Shared fixtures: a real database (SQLite, or Postgres via NAVLOC_TEST_DATABASE_URL),
migrated once, and the app on uvicorn on a real port. Each test gets its own fleet, so tests
never see each other's rows."""

import os
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from sqlalchemy.orm import Session

from app.auth import create_key, get_or_create_fleet
from app.config import Settings
from app.db import make_engine, make_sessionmaker, migrate, session_scope
from app.main import create_app
from app.models import Role
from app.server import serve_in_thread
from tests.pg import create_pg_database, drop_pg_database

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def database_factory(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    """Call it for a fresh, empty database URL (SQLite file or a new Postgres database)."""
    server_url = os.environ.get("NAVLOC_TEST_DATABASE_URL")
    made: list[str] = []

    def new() -> str:
        if server_url:
            url, name = create_pg_database(server_url)
            made.append(name)
            return url
        path = tmp_path_factory.mktemp("db") / "navloc.db"
        return f"sqlite:///{path}"

    yield new
    for name in made:
        assert server_url is not None
        drop_pg_database(server_url, name)


# Tests send requests as fast as loopback allows, several from one key: the per-key rate
# limits are raised so only tests/app/test_rate_limits.py (which sets its own) meets them.
TEST_RATE_LIMITS: dict[str, object] = {
    "rate_upload_per_min": 1e9,
    "rate_upload_burst": 10**9,
    "rate_infer_per_s": 1e9,
    "rate_infer_burst": 10**9,
}


def make_settings(data_dir: Path, database_url: str, **overrides: object) -> Settings:
    values = {**TEST_RATE_LIMITS, **overrides}
    return Settings(data_dir=data_dir, database_url=database_url, storage_url="", **values)  # type: ignore[arg-type]


@pytest.fixture(scope="session")
def settings(tmp_path_factory: pytest.TempPathFactory, database_factory) -> Settings:  # type: ignore[no-untyped-def]
    s = make_settings(tmp_path_factory.mktemp("var"), database_factory())
    migrate(s)
    return s


@pytest.fixture(scope="session")
def base_url(settings: Settings) -> Iterator[str]:
    with serve_in_thread(create_app(settings)) as url:
        yield url


@pytest.fixture
def db(settings: Settings) -> Iterator[Session]:
    """A session inside a transaction that is rolled back after the test."""
    engine = make_engine(settings.resolved_database_url)
    conn = engine.connect()
    trans = conn.begin()
    session = Session(bind=conn, join_transaction_mode="create_savepoint")
    try:
        yield session
    finally:
        session.close()
        trans.rollback()
        conn.close()
        engine.dispose()


@dataclass
class FleetKeys:
    name: str
    id: str
    admin: str
    device: str
    driver: str

    def headers(self, role: str = "device") -> dict[str, str]:
        return {"Authorization": f"Bearer {getattr(self, role)}"}


def new_fleet(settings: Settings) -> FleetKeys:
    engine = make_engine(settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        fleet = get_or_create_fleet(session, f"fleet-{uuid.uuid4().hex[:8]}")
        keys = {role: create_key(session, fleet, role)[1] for role in Role}
        result = FleetKeys(
            fleet.name, fleet.id, keys[Role.admin], keys[Role.device], keys[Role.driver]
        )
    engine.dispose()
    return result


@pytest.fixture
def fleet(settings: Settings) -> FleetKeys:
    return new_fleet(settings)


@pytest.fixture
def other_fleet(settings: Settings) -> FleetKeys:
    return new_fleet(settings)


@pytest.fixture
def http(base_url: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=base_url, timeout=60) as client:
        yield client


CAMERA = {"fps": 30, "width_px": 320, "height_px": 180, "hfov_deg": 65, "mount_height_m": 1.3}


def drive_body(**overrides: object) -> dict[str, object]:
    body: dict[str, object] = {
        "device_id": "phone-1",
        "started_at": "2026-06-01T08:00:00+02:00",
        "camera": CAMERA,
        "labels": {"city": "helsinki"},
    }
    body.update(overrides)
    return body


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA
