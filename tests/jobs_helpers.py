"""Real job workers and a real Redis for the job tests and bench/jobs.py.

Each worker is `python -m app.cli worker` in its own session (process group), so `kill()` is a
kill -9 of the worker and its prefork pool child together, as a crashed machine would be.
Timings are shortened through the same NAVLOC_* variables an operator would set.
"""

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import httpx
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import make_engine, make_sessionmaker, migrate, session_scope
from app.jobs import JobQueue, JobSpec, make_celery
from app.main import create_app
from app.models import FINISHED_JOB_STATES, Job, JobArtifact
from app.server import serve_in_thread
from tests.conftest import FleetKeys, new_fleet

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
    # The machinery's own test kinds (test.write, test.aggregate), kept out of production.
    "NAVLOC_JOB_MODULES": '["tests.job_kinds"]',
}
FINISHED = {s.value for s in FINISHED_JOB_STATES}

T = TypeVar("T")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def wait_for(
    check: Callable[[], T], timeout_s: float, interval_s: float = 0.1, what: str = ""
) -> T:
    """Poll `check` until it returns something truthy; AssertionError after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what or check}")
        time.sleep(interval_s)


def fast_settings(data_dir: Path, database_url: str, **overrides: Any) -> Settings:
    """Settings for the test process itself, with the workers' short timings."""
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
    proc: subprocess.Popen[bytes] | None = None
    starts: int = 0

    def start(self) -> "Worker":
        assert self.proc is None or self.proc.poll() is not None, "already running"
        self.starts += 1
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open("ab")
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
        log.close()
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def wait_ready(self, timeout_s: float = 60.0) -> "Worker":
        marker = f"===== start {self.starts} ====="

        def ready() -> bool:
            if not self.alive():
                raise AssertionError(f"worker {self.name} exited:\n{self.log_text()[-4000:]}")
            return " ready." in self.log_text().split(marker)[-1]

        wait_for(ready, timeout_s, 0.1, f"worker {self.name} to be ready")
        return self

    def pool_pids(self) -> set[int]:
        """The prefork children, whose pids are in the jobs' worker ids."""
        if not self.alive():
            return set()
        try:
            text = Path(f"/proc/{self.pid}/task/{self.pid}/children").read_text()
        except OSError:
            return set()
        return {int(p) for p in text.split()}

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
) -> dict[str, str]:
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
            "PYTHONPATH": str(REPO_ROOT),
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
    storage_url: str = "",
    queues: str = "cpu,gpu",
    concurrency: int = 1,
    extra_env: dict[str, str] | None = None,
) -> Worker:
    return Worker(
        name=name,
        data_dir=data_dir,
        env=worker_env(data_dir, database_url, broker_url, storage_url, extra_env),
        args=[f"--queues={queues}", f"--concurrency={concurrency}"],
        log_path=log_dir / f"worker-{name}.log",
    )


@contextlib.contextmanager
def api_and_worker(
    tmp_path: Path, database_url: str, name: str
) -> Iterator[tuple[httpx.Client, FleetKeys, Settings]]:
    """A migrated database, a fleet with keys, the API on a real port and one real worker."""
    settings = fast_settings(tmp_path / "var", database_url)
    migrate(settings)
    keys = new_fleet(settings)
    worker = make_worker(name, settings.data_dir, settings.resolved_database_url, tmp_path)
    with (
        serve_in_thread(create_app(settings)) as url,
        httpx.Client(base_url=url, timeout=60) as http,
    ):
        worker.start().wait_ready()
        try:
            yield http, keys, settings
        finally:
            worker.stop()


@dataclass
class WorkerPool:
    """Several workers; stopped (kill -9) together on exit."""

    workers: list[Worker] = field(default_factory=list)

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        if exc_type is not None:
            print(self.logs())  # pytest shows it with the failure: what the workers saw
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
        log = (self.workdir / "redis.log").open("ab")
        self.proc = subprocess.Popen(
            [
                "redis-server",
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                str(self.workdir),
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        log.close()

        def up() -> bool:
            if self.proc is not None and self.proc.poll() is not None:
                raise AssertionError(f"redis-server exited {self.proc.returncode}")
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
    """The test process's own JobQueue (same DB and broker as the workers)."""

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
            assert job is not None, f"no job {job_id}"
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
        except AssertionError as exc:
            pending = {k: v for k, v in self.statuses(ids).items() if v not in FINISHED}
            raise AssertionError(f"{exc}; unfinished: {pending}") from None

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


def artifact_files(blob_root: Path, job_ids: Iterable[str]) -> dict[str, list[str]]:
    """The visible files each job left under jobs/<id>/ in a local blob store (temp names,
    which start with '.', are not outputs)."""
    out: dict[str, list[str]] = {}
    for job_id in job_ids:
        d = blob_root / "jobs" / job_id
        out[job_id] = (
            sorted(p.name for p in d.iterdir() if not p.name.startswith(".")) if d.is_dir() else []
        )
    return out


def filesystem_messages(broker_dir: Path) -> list[str]:
    """The job ids in the messages waiting in a filesystem broker's queue folder."""
    import base64
    import json

    ids = []
    for path in sorted((broker_dir / "queue").glob("*.msg")):
        try:
            message = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # taken by a worker meanwhile
        args = json.loads(base64.b64decode(message["body"]))[0]
        ids.append(str(args[0]))
    return ids
