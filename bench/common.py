"""The benchmarks' harness: app.harness (real `navloc worker` processes, a private Redis,
throwaway Postgres databases, short job timings), with the benchmarks' own job kinds
(bench/job_kinds.py) loaded into every worker through NAVLOC_JOB_MODULES.

bench/ never imports tests/ (DESIGN.md); both use the one copy in app.harness.
"""

import functools
from pathlib import Path

from app.harness import (
    BACKOFF_S,
    FINISHED,
    HEARTBEAT_S,
    LEASE_S,
    REDISPATCH_S,
    SWEEP_S,
    Jobs,
    RedisServer,
    Worker,
    WorkerPool,
    create_pg_database,
    drop_pg_database,
    fast_settings,
    wait_for,
)
from app.harness import make_worker as _make_worker

REPO_ROOT = Path(__file__).resolve().parents[1]
make_worker = functools.partial(
    _make_worker, job_modules=("bench.job_kinds",), import_root=REPO_ROOT
)

__all__ = [
    "BACKOFF_S",
    "FINISHED",
    "HEARTBEAT_S",
    "LEASE_S",
    "REDISPATCH_S",
    "REPO_ROOT",
    "SWEEP_S",
    "Jobs",
    "RedisServer",
    "Worker",
    "WorkerPool",
    "create_pg_database",
    "drop_pg_database",
    "fast_settings",
    "make_worker",
    "wait_for",
]
