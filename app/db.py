"""Engine, declarative Base, the unit-of-work session (commit on success) and migrations."""

import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import MetaData, create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker

from app.config import Settings

# Stable constraint names, so Alembic can alter them in SQLite batch mode and on Postgres.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    # WAL lets the API and workers read while one writes; foreign keys are off by default.
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()


# As many SQLite connections as the server has request threads (anyio's 40), and as many
# again for workers' threads: with SQLAlchemy's default of 5 + 10, requests queued for a
# connection behind uploads finalizing (each holds one through its video probe), and GETs
# under load took seconds (bench/load.py). A SQLite connection is only an open file.
SQLITE_POOL_SIZE = 40


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": 30},
            pool_size=SQLITE_POOL_SIZE,
            max_overflow=SQLITE_POOL_SIZE,
        )
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One unit of work: commit on success, roll back on any error."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


AfterCommit = Callable[[], None]


def on_commit(session: Session, fn: AfterCommit) -> None:
    """Run `fn` only once the session's transaction has committed (dropped on rollback).

    Side effects outside the DB (deleting blobs, enqueueing jobs) must never run for a
    transaction that did not happen (DESIGN.md #7).
    """
    session.info.setdefault("after_commit", []).append(fn)


@event.listens_for(Session, "after_commit")
def _run_after_commit(session: Session) -> None:
    for fn in session.info.pop("after_commit", []):
        try:
            fn()
        except Exception:
            logging.getLogger(__name__).exception("after-commit hook failed")


@event.listens_for(Session, "after_rollback")
def _drop_after_commit(session: Session) -> None:
    session.info.pop("after_commit", None)


def _alembic_ini() -> Path:
    """The source tree's alembic.ini, or the working directory's (an installed image)."""
    for candidate in (Path(__file__).resolve().parent.parent, Path.cwd()):
        if (candidate / "alembic.ini").is_file():
            return candidate / "alembic.ini"
    raise FileNotFoundError("alembic.ini not found; run from the navloc checkout")


def migrate(settings: Settings, revision: str = "head") -> None:
    """Bring the schema to `revision` (Alembic)."""
    # Imported here: Alembic is needed only by the processes that migrate.
    from alembic import command
    from alembic.config import Config

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    cfg = Config(str(_alembic_ini()))
    cfg.set_main_option("sqlalchemy.url", settings.resolved_database_url)
    cfg.attributes["configure_logger"] = False
    command.upgrade(cfg, revision)
