"""Jobs benchmark: no-op job throughput, and recovery time after a worker is killed.

    python bench/jobs.py [--jobs 300] [--workers 2] [--trials 5] [--database-url URL]
                         [--brokers filesystem,redis]

Real parts throughout: `navloc worker` processes (concurrency 1 each), a fresh data directory
and database (SQLite in the data directory unless --database-url names a server, in which case
a throwaway database is created on it), the filesystem broker and our own redis-server
(bench/common.py).

Throughput: --jobs `bench.work` jobs (bench/job_kinds.py) with steps=0 (a claim, one tiny
artifact file and row, a fenced finish) are enqueued in one transaction; the clock runs from
before the commit to the moment the database shows all of them succeeded. Workers run with the
shipped defaults, except the redispatch delay, which is left at its default (30 s) so
duplicates from re-sending don't count as throughput.

Recovery: workers run with lease 3 s, heartbeat 0.5 s, sweep 0.5 s. A 10 s job starts; once it
reports progress, the worker running it is killed (kill -9 of its process group). The figure is
the time from the kill to the job's next attempt starting on another worker (its started_at,
set by the claim), as a ratio to lease + sweep interval. Target: <= 1.2 (median and worst).
"""

import argparse
import functools
import shutil
import socket
import statistics
import sys
import tempfile
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))


from app.auth import get_or_create_fleet  # noqa: E402
from app.db import migrate, session_scope  # noqa: E402
from app.jobs import JobSpec  # noqa: E402
from app.models import Job  # noqa: E402
from bench.common import (  # noqa: E402
    HEARTBEAT_S,
    LEASE_S,
    SWEEP_S,
    Jobs,
    RedisServer,
    WorkerPool,
    create_pg_database,
    drop_pg_database,
    fast_settings,
    make_worker,
    wait_for,
)
from bench.job_kinds import WORK_KIND  # noqa: E402

TARGET = 1.2


def new_database(server_url: str | None, data_dir: Path) -> tuple[str, str | None]:
    if not server_url:
        return f"sqlite:///{(data_dir / 'navloc.db').resolve()}", None
    return create_pg_database(server_url, prefix="navloc_bench")


class Bench:
    def __init__(self, root: Path, server_url: str | None, broker: str, redis_url: str) -> None:
        self.root = root
        self.broker = broker
        self.data_dir = self.root / "var"
        self.data_dir.mkdir(parents=True)
        self.server_url = server_url
        self.db_url, self.db_name = new_database(server_url, self.data_dir)
        self.broker_url = redis_url if broker == "redis" else ""
        self.settings = fast_settings(self.data_dir, self.db_url, broker_url=self.broker_url)
        migrate(self.settings)
        self.jobs = Jobs.open(self.settings)
        with session_scope(self.jobs.factory) as session:
            self.fleet_id = get_or_create_fleet(session, f"bench-{uuid.uuid4().hex[:6]}").id

    def pool(self, n: int, extra_env: dict[str, str] | None = None) -> WorkerPool:
        pool = WorkerPool()
        for i in range(n):
            pool.add(
                make_worker(
                    f"w{i}",
                    self.data_dir,
                    self.db_url,
                    self.root / "logs",
                    broker_url=self.broker_url,
                    extra_env=extra_env,
                )
            )
        return pool.start_all()

    def close(self) -> None:
        self.jobs.close()
        if self.server_url and self.db_name:
            drop_pg_database(self.server_url, self.db_name)

    def waiting_messages(self) -> int:
        """Messages still in the broker (all jobs are done: each one is a stale duplicate)."""
        if self.broker != "redis":
            return len(list((self.settings.resolved_broker_dir / "queue").glob("*.msg")))
        port = int(self.broker_url.rsplit(":", 1)[1].split("/")[0])
        with socket.create_connection(("127.0.0.1", port)) as conn:
            conn.sendall(b"LLEN cpu\r\n")
            return int(conn.recv(64).strip().lstrip(b":"))

    def throughput(self, n_jobs: int, n_workers: int) -> tuple[float, float]:
        """(jobs/s end to end, seconds to enqueue and send them)."""
        env = {"NAVLOC_JOB_REDISPATCH_AFTER_S": "30"}
        with self.pool(n_workers, env):
            # A few first, so pool children have their connections before the clock starts.
            self.jobs.wait_finished(self.jobs.enqueue(*self._specs(n_workers * 2, 0)), 120)
            start = time.perf_counter()
            ids = self.jobs.enqueue(*self._specs(n_jobs, 0))
            sent = time.perf_counter() - start
            statuses = self.jobs.wait_finished(ids, 600)
            elapsed = time.perf_counter() - start
        bad = [s for s in statuses.values() if s != "succeeded"]
        if bad:
            raise SystemExit(f"{len(bad)} jobs did not succeed: {set(bad)}")
        return n_jobs / elapsed, sent

    def recovery(self, trials: int) -> list[float]:
        """Seconds from each kill -9 to the job's next attempt starting elsewhere."""
        out = []
        with self.pool(2) as pool:
            for _ in range(trials):
                [job_id] = self.jobs.enqueue(*self._specs(1, 100, 0.1))
                running = functools.partial(self._running_with_progress, job_id)
                job = wait_for(running, 60, 0.02, "the job to run")
                pid = int(str(job.worker_id).rsplit(":", 1)[1])
                [victim] = [w for w in pool.workers if pid in w.pool_pids()]
                killed_at = datetime.now(UTC)
                victim.kill()
                restarted = functools.partial(self._restarted, job_id)
                again = wait_for(restarted, 60, 0.02, "the job to run again")
                assert again.started_at is not None
                out.append((again.started_at - killed_at).total_seconds())
                self.jobs.wait_finished([job_id], 60)
                victim.start().wait_ready()
        return out

    def _running_with_progress(self, job_id: str) -> Job | None:
        job = self.jobs.get(job_id)
        return job if job.status == "running" and job.progress > 0 else None

    def _restarted(self, job_id: str) -> Job | None:
        """The job once a second attempt has started (claimed by another worker)."""
        job = self.jobs.get(job_id)
        return job if job.attempts >= 2 and job.started_at is not None else None

    def _specs(self, n: int, steps: int, step_s: float = 0.0) -> list[JobSpec]:
        return [
            JobSpec(
                kind=WORK_KIND,
                fleet_id=self.fleet_id,
                payload={"steps": steps, "step_s": step_s},
            )
            for _ in range(n)
        ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=300)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--database-url", default="", help="a Postgres server URL (optional)")
    parser.add_argument("--brokers", default="filesystem,redis")
    parser.add_argument("--keep", action="store_true", help="keep the temp dir (worker logs)")
    args = parser.parse_args()

    root = Path(tempfile.mkdtemp(prefix="navloc-bench-jobs-"))
    bound = LEASE_S + SWEEP_S
    rows: list[tuple[str, str, str, str, str, str]] = []
    worst_ratio = 0.0
    redis = RedisServer(root / "redis").start()
    try:
        for broker in args.brokers.split(","):
            # Each phase on a fresh data directory, database and broker queue.
            bench = Bench(
                root / broker / "throughput", args.database_url or None, broker, redis.url
            )
            try:
                rate, sent = bench.throughput(args.jobs, args.workers)
                stale = bench.waiting_messages()
                print(
                    f"[{broker}] {args.jobs} no-op jobs: {rate:.1f} jobs/s; "
                    f"{stale} stale duplicate messages left in the broker",
                    flush=True,
                )
            finally:
                bench.close()
            if broker == "redis":
                redis.stop()  # an empty broker for the next phase
                redis.start()
            bench = Bench(root / broker / "recovery", args.database_url or None, broker, redis.url)
            try:
                waits = bench.recovery(args.trials)
                print(f"[{broker}] recovery: {[round(w, 2) for w in waits]} s", flush=True)
            finally:
                bench.close()
            ratios = [w / bound for w in waits]
            worst_ratio = max(worst_ratio, *ratios)
            rows.append(
                (
                    broker,
                    f"{rate:7.1f}",
                    f"{sent:6.2f}",
                    f"{stale:6d}",
                    f"{statistics.median(waits):5.2f} / {max(waits):5.2f}",
                    f"{statistics.median(ratios):4.2f} / {max(ratios):4.2f}",
                )
            )
    finally:
        redis.stop()
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
        else:
            print(f"kept {root}")

    db = "postgres" if args.database_url else "sqlite"
    print(
        f"\n{args.jobs} no-op jobs through {args.workers} workers (concurrency 1), {db}; "
        f"recovery over {args.trials} kills, lease {LEASE_S:g} s + sweep {SWEEP_S:g} s "
        f"(heartbeat {HEARTBEAT_S:g} s)\n"
    )
    header = (
        "broker",
        "jobs/s",
        "send s",
        "stale msgs",
        "recovery s (med/max)",
        f"ratio (target <= {TARGET})",
    )
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)))
    verdict = "PASS" if worst_ratio <= TARGET else "MISS"
    print(f"\n{verdict}: worst recovery ratio {worst_ratio:.2f} (target <= {TARGET})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
