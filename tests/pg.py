"""Throwaway Postgres databases for tests, so runs never collide (app.harness keeps the one
copy, shared with bench/)."""

from app.harness import create_pg_database, drop_pg_database

__all__ = ["create_pg_database", "drop_pg_database"]
