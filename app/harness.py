"""The shipped parts run from outside, as an operator would: `navloc worker` processes, a
private redis-server, throwaway Postgres databases, short job timings.

The tests (tests/jobs_helpers.py, tests/conftest.py) and the benchmarks (bench/common.py) both
drive real workers this way; DESIGN.md keeps bench/ and tests/ from importing each other, so the
one copy lives here. Each worker is `python -m app.cli worker` in its own session (process
group), so `kill()` is a kill -9 of the worker and its prefork pool child together, as a crashed
machine would be. Timings are shortened through the same NAVLOC_* variables an operator would
set. Nothing in the server imports this module.
"""

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import create_engine, func, make_url, select, text
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.jobs import JobQueue, JobSpec, make_celery
from app.models import FINISHED_JOB_STATES, Job, JobArtifact
from app.server import free_port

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
    """Settings for the calling process itself, with the workers' short timings."""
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


@dataclass
class Worker:
    """One `navloc worker` process group."""

    name: str
    data_dir: Path
    env: dict[str, str]
    args: list[str]
    log_path: Path
    cwd: Path | None = None  # where `app` and the job modules import from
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
                cwd=self.cwd,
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
            children = Path(f"/proc/{self.pid}/task/{self.pid}/children").read_text()
        except OSError:
            return set()
        return {int(p) for p in children.split()}

    def kill(self) -> None:
        """kill -9 of the whole process group: the worker and its pool child at once."""
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def stop(self, timeout_s: float = 15.0) -> None:
        """A warm shutdown (SIGTERM); kill -9 if it takes longer than `timeout_s`."""
        if self.proc is None or self.proc.poll() is not None:
            self.kill()
            return
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=timeout_s)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
        self.kill()


def worker_env(
    data_dir: Path,
    database_url: str,
    broker_url: str = "",
    storage_url: str = "",
    extra: dict[str, str] | None = None,
    job_modules: Sequence[str] = (),
    import_root: Path | None = None,
) -> dict[str, str]:
    """The caller's environment without its own NAVLOC_/CELERY settings, plus FAST_ENV, the
    extra job kinds' modules (NAVLOC_JOB_MODULES, the setting an operator would use) and
    `import_root` on PYTHONPATH so the worker can import them."""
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
            "NAVLOC_STORAGE_URL": storage_url,
            "NAVLOC_LOG_LEVEL": "info",
            "PYTHONUNBUFFERED": "1",
            "NAVLOC_JOB_MODULES": json.dumps(list(job_modules)),
        }
    )
    if import_root is not None:
        env["PYTHONPATH"] = str(import_root)
    env.update(extra or {})
    return env


def make_worker(
    name: str,
    data_dir: Path,
    database_url: str,
    log_dir: Path,
    broker_url: str = "",
    storage_url: str = "",
    queues: str = "cpu,gpu",
    concurrency: int = 1,
    extra_env: dict[str, str] | None = None,
    job_modules: Sequence[str] = (),
    import_root: Path | None = None,
) -> Worker:
    env = worker_env(
        data_dir, database_url, broker_url, storage_url, extra_env, job_modules, import_root
    )
    return Worker(
        name=name,
        data_dir=data_dir,
        env=env,
        args=[f"--queues={queues}", f"--concurrency={concurrency}"],
        log_path=log_dir / f"worker-{name}.log",
        cwd=import_root,
    )


@dataclass
class WorkerPool:
    """Several workers; stopped (kill -9) together on exit."""

    workers: list[Worker] = field(default_factory=list)

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        if exc_type is not None:
            print(self.logs(), file=sys.stderr)  # what the workers saw
        self.kill_all()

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

    def kill_all(self) -> None:
        for w in self.workers:
            w.kill()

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

    def __enter__(self) -> "RedisServer":
        return self.start()

    def __exit__(self, *_: object) -> None:
        self.stop()


# -- the database side --------------------------------------------------------------------------


@dataclass
class Jobs:
    """The caller's own JobQueue (same DB and broker as the workers)."""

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
        """Each spec in one committed transaction (sent after the commit)."""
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

    def wait_status(self, job_id: str, status: str, timeout_s: float) -> Job:
        wait_for(
            lambda: self.get(job_id).status == status,
            timeout_s,
            0.1,
            f"job {job_id} to be {status}",
        )
        return self.get(job_id)

    def artifacts(self, job_ids: Iterable[str]) -> list[JobArtifact]:
        ids = list(job_ids)
        with self.factory() as session:
            rows = list(session.scalars(select(JobArtifact).where(JobArtifact.job_id.in_(ids))))
            for row in rows:
                session.expunge(row)
        return rows

    def count_artifacts(self, job_ids: Iterable[str]) -> int:
        ids = list(job_ids)
        with self.factory() as session:
            n = session.scalar(
                select(func.count()).select_from(JobArtifact).where(JobArtifact.job_id.in_(ids))
            )
        return int(n or 0)


def create_pg_database(server_url: str, prefix: str = "navloc_test") -> tuple[str, str]:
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
