"""Migrations run up, down and up again on this backend, and the models show no drift."""

from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine, inspect

ROOT = Path(__file__).resolve().parents[2]


def _config(url: str) -> Config:
    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("sqlalchemy.url", url)
    cfg.attributes["configure_logger"] = False
    return cfg


def _tables(url: str) -> set[str]:
    engine = create_engine(url)
    try:
        return set(inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def test_upgrade_downgrade_upgrade_then_no_drift(database_factory) -> None:  # type: ignore[no-untyped-def]
    url = database_factory()
    cfg = _config(url)
    command.upgrade(cfg, "head")
    tables = _tables(url)
    assert {"fleets", "api_keys", "drives", "uploads", "blobs", "drive_files"} <= tables
    command.downgrade(cfg, "base")
    assert _tables(url) == set()
    command.upgrade(cfg, "head")
    assert _tables(url) == tables
    # Raises if the models and the migrated schema differ.
    command.check(cfg)
