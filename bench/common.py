"""Shared helpers of the benchmarks: real worker processes, our own Redis, the job queue's DB
side, and throwaway Postgres databases.

Benchmarks run the shipped parts as an operator would: each worker is `python -m app.cli
worker` in its own session (process group), so `kill()` is a kill -9 of the worker and its
prefork pool child together, as a crashed machine would be; timings are shortened through the
same NAVLOC_* variables an operator would set. The benchmarks' own job kinds
(bench/job_kinds.py) reach the workers through NAVLOC_JOB_MODULES.

bench/ never imports tests/ (DESIGN.md): the tests keep their own helpers in
tests/jobs_helpers.py.
"""

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import create_engine, make_url, select, text
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.jobs import JobQueue, JobSpec, make_celery
from app.models import FINISHED_JOB_STATES, Job
from app.server import free_port

REPO_ROOT = Path(__file__).resolve().parents[1]

# Short timings so recovery takes seconds: a killed worker's job is requeued within
# LEASE_S + SWEEP_S of its last heartbeat.
LEASE_S = 3.0
HEARTBEAT_S = 0.5
SWEEP_S = 0.5
REDISPATCH_S = 2.0
BACKOFF_S = 0.2
FAST_ENV = {
    "NAVLOC_JOB_LEASE_S": str(LEASE_S),
    "NAVLOC_JOB_HEARTBEAT_S": str(HEARTBEAT_S),
    "NAVLOC_JOB_SWEEP_INTERVAL_S": str(SWEEP_S),
    "NAVLOC_JOB_REDISPATCH_AFTER_S": str(REDISPATCH_S),
    "NAVLOC_JOB_RETRY_BACKOFF_S": str(BACKOFF_S),
    "NAVLOC_JOB_MODULES": '["bench.job_kinds"]',
}
FINISHED = {s.value for s in FINISHED_JOB_STATES}

T = TypeVar("T")


def wait_for(
    check: Callable[[], T | None], timeout_s: float, interval_s: float = 0.1, what: str = ""
) -> T:
    """Poll `check` until it returns something truthy; TimeoutError after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what or check}")
        time.sleep(interval_s)


def fast_settings(data_dir: Path, database_url: str, **overrides: Any) -> Settings:
    """Settings for the bench process itself, with the workers' short timings."""
    values: dict[str, Any] = {
        "job_lease_s": LEASE_S,
        "job_heartbeat_s": HEARTBEAT_S,
        "job_sweep_interval_s": SWEEP_S,
        "job_redispatch_after_s": REDISPATCH_S,
        "job_retry_backoff_s": BACKOFF_S,
        "storage_url": "",
    }
    values.update(overrides)
    return Settings(data_dir=data_dir, database_url=database_url, **values)


# -- processes ----------------------------------------------------------------------------------


@dataclass
class Worker:
    """One `navloc worker` process group."""

    name: str
    env: dict[str, str]
    args: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    starts: int = 0

    def start(self) -> "Worker":
        if self.alive():
            raise RuntimeError(f"worker {self.name} is already running")
        self.starts += 1
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("ab") as log:
            log.write(f"\n===== start {self.starts} =====\n".encode())
            log.flush()
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "app.cli", "worker", *self.args],
                env=self.env,
                cwd=REPO_ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        return self

    @property
    def pid(self) -> int:
        if self.proc is None:
            raise RuntimeError(f"worker {self.name} was never started")
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def wait_ready(self, timeout_s: float = 60.0) -> "Worker":
        marker = f"===== start {self.starts} ====="

        def ready() -> bool:
            if not self.alive():
                raise RuntimeError(f"worker {self.name} exited:\n{self.log_text()[-4000:]}")
            return " ready." in self.log_text().split(marker)[-1]

        wait_for(ready, timeout_s, 0.1, f"worker {self.name} to be ready")
        return self

    def pool_pids(self) -> set[int]:
        """The prefork children, whose pids are in the jobs' worker ids."""
        if not self.alive():
            return set()
        try:
            text_ = Path(f"/proc/{self.pid}/task/{self.pid}/children").read_text()
        except OSError:
            return set()
        return {int(p) for p in text_.split()}

    def kill(self) -> None:
        """kill -9 of the whole process group: the worker and its pool child at once."""
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()


def worker_env(
    data_dir: Path, database_url: str, broker_url: str = "", extra: dict[str, str] | None = None
) -> dict[str, str]:
    """The bench's environment without any NAVLOC_/CELERY settings of its own, plus FAST_ENV."""
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("NAVLOC_") and not k.startswith("CELERY")
    }
    env.update(FAST_ENV)
    env.update(
        {
            "NAVLOC_DATA_DIR": str(data_dir),
            "NAVLOC_DATABASE_URL": database_url,
            "NAVLOC_BROKER_URL": broker_url,
            "NAVLOC_STORAGE_URL": "",
            "NAVLOC_LOG_LEVEL": "info",
            "PYTHONUNBUFFERED": "1",
            "PYTHONPATH": str(REPO_ROOT),  # so the worker can import bench.job_kinds
        }
    )
    env.update(extra or {})
    return env


def make_worker(
    name: str,
    data_dir: Path,
    database_url: str,
    log_dir: Path,
    broker_url: str = "",
    concurrency: int = 1,
    extra_env: dict[str, str] | None = None,
) -> Worker:
    return Worker(
        name=name,
        env=worker_env(data_dir, database_url, broker_url, extra_env),
        args=["--queues=cpu,gpu", f"--concurrency={concurrency}"],
        log_path=log_dir / f"worker-{name}.log",
    )


@dataclass
class WorkerPool:
    """Several workers; killed (kill -9) together on exit, their log tails printed on error."""

    workers: list[Worker] = field(default_factory=list)

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        if exc_type is not None:
            print(self.logs(), file=sys.stderr)
        for w in self.workers:
            w.kill()

    def add(self, worker: Worker) -> Worker:
        self.workers.append(worker)
        return worker

    def start_all(self, timeout_s: float = 60.0) -> "WorkerPool":
        for w in self.workers:
            if not w.alive():
                w.start()
        for w in self.workers:
            w.wait_ready(timeout_s)
        return self

    def logs(self) -> str:
        return "\n".join(f"--- {w.name}\n{w.log_text()[-3000:]}" for w in self.workers)


class RedisServer:
    """Our own redis-server on a free port, in memory only, so it can be stopped at will."""

    def __init__(self, workdir: Path, port: int | None = None) -> None:
        if shutil.which("redis-server") is None:
            raise RuntimeError("redis-server is not on PATH")
        self.workdir = workdir
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.port = port or free_port()
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self, timeout_s: float = 20.0) -> "RedisServer":
        args = ["--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly"]
        with (self.workdir / "redis.log").open("ab") as log:
            self.proc = subprocess.Popen(
                ["redis-server", *args, "no", "--dir", str(self.workdir)],
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

        def up() -> bool:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"redis-server exited {self.proc.returncode}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5) as s:
                    s.sendall(b"PING\r\n")
                    return s.recv(16).startswith(b"+PONG")
            except OSError:
                return False

        wait_for(up, timeout_s, 0.05, "redis-server to answer PING")
        return self

    def stop(self) -> None:
        """Gone at once (kill -9): every message it held is lost with it."""
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        self.proc = None


# -- the database side --------------------------------------------------------------------------


@dataclass
class Jobs:
    """The bench process's own JobQueue (same DB and broker as the workers)."""

    settings: Settings
    factory: sessionmaker[Session]
    queue: JobQueue

    @classmethod
    def open(cls, settings: Settings) -> "Jobs":
        factory = make_sessionmaker(make_engine(settings.resolved_database_url))
        return cls(settings, factory, JobQueue(settings, factory, make_celery(settings)))

    def close(self) -> None:
        bind = self.factory.kw.get("bind")
        if bind is not None:
            bind.dispose()

    def enqueue(self, *specs: JobSpec) -> list[str]:
        """All specs in one committed transaction (sent after the commit)."""
        with session_scope(self.factory) as session:
            ids = [self.queue.enqueue(session, spec).id for spec in specs]
        return ids

    def get(self, job_id: str) -> Job:
        with self.factory() as session:
            job = session.get(Job, job_id)
            if job is None:
                raise KeyError(f"no job {job_id}")
            session.expunge(job)
            return job

    def statuses(self, job_ids: Iterable[str]) -> dict[str, str]:
        ids = list(job_ids)
        with self.factory() as session:
            rows = session.execute(select(Job.id, Job.status).where(Job.id.in_(ids))).all()
        return {row.id: row.status for row in rows}

    def wait_finished(self, job_ids: Iterable[str], timeout_s: float) -> dict[str, str]:
        ids = list(job_ids)

        def done() -> dict[str, str] | None:
            st = self.statuses(ids)
            return st if len(st) == len(ids) and set(st.values()) <= FINISHED else None

        try:
            return wait_for(done, timeout_s, 0.2, f"{len(ids)} jobs to finish")
        except TimeoutError as exc:
            pending = {k: v for k, v in self.statuses(ids).items() if v not in FINISHED}
            raise TimeoutError(f"{exc}; unfinished: {pending}") from None


def create_pg_database(server_url: str, prefix: str = "navloc_bench") -> tuple[str, str]:
    """A throwaway database on a Postgres server, so runs never collide: (url, name)."""
    url = make_url(server_url)
    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    admin = create_engine(url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return url.set(database=name).render_as_string(hide_password=False), name


def drop_pg_database(server_url: str, name: str) -> None:
    admin = create_engine(make_url(server_url), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()
