"""Crash recovery with real workers: kill -9 mid-job, 100 jobs under random kills, the broker
killed and restarted, and workers on separate data directories sharing Postgres and storage.

Side effects are counted where they land: JobArtifact rows in the database and files in the
blob store, per job.
"""

import os
import random
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from app.config import Settings
from app.db import migrate, session_scope
from app.jobs import JobQueue, JobSpec, make_celery
from app.models import Job
from tests.conftest import FleetKeys, new_fleet
from tests.jobs_helpers import (
    FINISHED,
    Jobs,
    RedisServer,
    Worker,
    WorkerPool,
    artifact_files,
    fast_settings,
    make_worker,
    wait_for,
)
from tests.pg import create_pg_database, drop_pg_database

pytestmark = pytest.mark.slow

PG_SERVER = os.environ.get(
    "NAVLOC_TEST_DATABASE_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


@dataclass
class Site:
    """A fresh data directory and database, with the test process's own JobQueue."""

    settings: Settings
    jobs: Jobs
    fleet: FleetKeys
    tmp: Path

    @property
    def db_url(self) -> str:
        return self.settings.resolved_database_url

    @property
    def blobs(self) -> Path:
        return self.settings.data_dir / "blobs"

    def worker(self, name: str, broker_url: str = "") -> Worker:
        return make_worker(name, self.settings.data_dir, self.db_url, self.tmp / "logs", broker_url)

    def writes(self, n: int, **payload: object) -> list[JobSpec]:
        return [
            JobSpec(
                kind="test.write",
                fleet_id=self.fleet.id,
                payload={"steps": 1, **payload},
                max_attempts=10,  # crashes are the test's doing; no job should run out
            )
            for _ in range(n)
        ]


def _site(tmp: Path, database_url: str, broker_url: str = "") -> Site:
    settings = fast_settings(tmp / "var", database_url, broker_url=broker_url)
    migrate(settings)
    return Site(settings, Jobs.open(settings), new_fleet(settings), tmp)


@pytest.fixture
def site(tmp_path: Path, database_factory) -> Iterator[Site]:  # type: ignore[no-untyped-def]
    s = _site(tmp_path, database_factory())
    yield s
    s.jobs.close()


@pytest.fixture
def redis(tmp_path: Path) -> Iterator[RedisServer]:
    with RedisServer(tmp_path / "redis") as server:
        yield server


@pytest.fixture
def redis_site(tmp_path: Path, database_factory, redis: RedisServer) -> Iterator[Site]:  # type: ignore[no-untyped-def]
    s = _site(tmp_path, database_factory(), broker_url=redis.url)
    yield s
    s.jobs.close()


def owner(pool: WorkerPool, worker_id: str | None) -> Worker:
    assert worker_id is not None
    pid = int(worker_id.rsplit(":", 1)[1])
    [w] = [w for w in pool.workers if pid in w.pool_pids()]
    return w


def assert_exactly_once(site: Site, job_ids: list[str]) -> None:
    """Every job succeeded with one artifact row and one file, holding its own output."""
    statuses = site.jobs.statuses(job_ids)
    assert [s for s in statuses.values() if s != "succeeded"] == [], statuses
    arts = site.jobs.artifacts(job_ids)
    assert len(arts) == len(job_ids)
    assert sorted((a.job_id, a.name) for a in arts) == sorted((j, "output.txt") for j in job_ids)
    files = artifact_files(site.blobs, job_ids)
    assert {j: f for j, f in files.items() if f != ["output.txt"]} == {}
    for a in arts:
        assert (site.blobs / a.storage_key).read_bytes() == a.job_id.encode()


def test_worker_killed_mid_job_another_finishes_it_exactly_once(site: Site) -> None:
    with WorkerPool() as pool:
        pool.add(site.worker("a"))
        pool.add(site.worker("b"))
        pool.start_all()
        [job_id] = site.jobs.enqueue(*site.writes(1, steps=30, step_s=0.1))
        job = wait_for(
            lambda: (j := site.jobs.get(job_id)).status == "running" and j.progress > 0 and j,
            60,
            0.05,
            "the job to run and report progress",
        )
        victim = owner(pool, job.worker_id)
        victim.kill()
        done = site.jobs.wait_status(job_id, "succeeded", 60)
        survivor = next(w for w in pool.workers if w is not victim)
        assert owner(pool, done.worker_id) is survivor
        assert done.attempts == 2
        assert f"lease expired on {job.worker_id}" in done.log_tail
        assert_exactly_once(site, [job_id])


def test_100_jobs_under_random_worker_kills_none_lost_none_duplicated(
    redis_site: Site, redis: RedisServer
) -> None:
    site = redis_site
    rng = random.Random(20261212)
    with WorkerPool() as pool:
        for name in ("a", "b", "c"):
            pool.add(site.worker(name, broker_url=redis.url))
        pool.start_all()
        ids = site.jobs.enqueue(*site.writes(100, steps=4, step_s=0.1))
        kills = 0
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            statuses = site.jobs.statuses(ids)
            if all(s == "succeeded" for s in statuses.values()):
                break
            time.sleep(rng.uniform(1.0, 2.0))
            alive = [w for w in pool.workers if w.alive()]
            if alive and kills < 40:
                victim = rng.choice(alive)
                victim.kill()
                kills += 1
                victim.start()  # back at once, as a supervisor would restart it
        site.jobs.wait_finished(ids, 120)
        attempts = [site.jobs.get(i).attempts for i in ids]
        print(f"{kills} kills; attempts per job: {sorted(Counter(attempts).items())}")
        assert kills >= 10
        assert sum(a > 1 for a in attempts) >= 1, "no kill landed on a running job"
        assert_exactly_once(site, ids)


def test_broker_killed_and_restarted_no_job_lost(redis_site: Site, redis: RedisServer) -> None:
    site = redis_site
    with WorkerPool() as pool:
        pool.add(site.worker("a", broker_url=redis.url))
        pool.add(site.worker("b", broker_url=redis.url))
        pool.start_all()
        before = site.jobs.enqueue(*site.writes(30, steps=3, step_s=0.1))
        wait_for(
            lambda: list(site.jobs.statuses(before).values()).count("succeeded") >= 4,
            60,
            0.1,
            "a few jobs to finish",
        )
        redis.stop()  # kill -9, no persistence: every queued message is gone
        during = site.jobs.enqueue(*site.writes(3))  # sent to a broker that is not there
        time.sleep(3)
        redis.start()
        after = site.jobs.enqueue(*site.writes(5))
        ids = before + during + after
        print(f"statuses when the broker came back: {Counter(site.jobs.statuses(ids).values())}")
        site.jobs.wait_finished(ids, 150)
        assert_exactly_once(site, ids)


def _postgres_or_skip() -> None:
    try:
        engine = create_engine(PG_SERVER)
        with engine.connect() as conn:
            conn.execute(text("select 1"))
        engine.dispose()
    except Exception as exc:
        pytest.skip(f"no Postgres at {PG_SERVER}: {exc}")


@pytest.fixture
def postgres_url() -> Iterator[str]:
    _postgres_or_skip()
    url, name = create_pg_database(PG_SERVER)
    yield url
    drop_pg_database(PG_SERVER, name)


@pytest.fixture(params=["file", "s3"])
def shared_storage(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, dict]]:
    """(NAVLOC_STORAGE_URL, extra env) for a store every worker shares."""
    if request.param == "file":
        yield (tmp_path / "shared-blobs").resolve().as_uri(), {}
        return
    import boto3
    from moto.server import ThreadedMotoServer

    from tests.jobs_helpers import free_port

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    creds = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test"}
    bucket = f"jobs-{uuid.uuid4().hex[:8]}"
    boto3.client(
        "s3",
        endpoint_url=endpoint,
        region_name="us-east-1",
        aws_access_key_id="test",
        aws_secret_access_key="test",
    ).create_bucket(Bucket=bucket)
    try:
        yield (
            f"s3://{bucket}/navloc",
            {**creds, "AWS_DEFAULT_REGION": "us-east-1", "NAVLOC_S3_ENDPOINT_URL": endpoint},
        )
    finally:
        server.stop()


def _stored_outputs(storage_url: str, env: dict[str, str], job_ids: list[str]) -> dict[str, bytes]:
    if storage_url.startswith("file://"):
        from urllib.parse import urlparse

        root = Path(urlparse(storage_url).path)
        return {j: (root / "jobs" / j / "output.txt").read_bytes() for j in job_ids}
    import boto3

    bucket, prefix = storage_url.removeprefix("s3://").split("/", 1)
    s3 = boto3.client(
        "s3",
        endpoint_url=env["NAVLOC_S3_ENDPOINT_URL"],
        region_name="us-east-1",
        aws_access_key_id="test",
        aws_secret_access_key="test",
    )
    out = {}
    for j in job_ids:
        listed = s3.list_objects_v2(Bucket=bucket, Prefix=f"{prefix}/jobs/{j}/")
        assert [o["Key"] for o in listed.get("Contents", [])] == [f"{prefix}/jobs/{j}/output.txt"]
        out[j] = s3.get_object(Bucket=bucket, Key=f"{prefix}/jobs/{j}/output.txt")["Body"].read()
    return out


def test_workers_on_separate_data_dirs_share_postgres_and_storage(
    tmp_path: Path, postgres_url: str, redis: RedisServer, shared_storage: tuple[str, dict]
) -> None:
    storage_url, extra = shared_storage
    site = _site(tmp_path / "api", postgres_url, broker_url=redis.url)
    with WorkerPool() as pool:
        for name in ("m1", "m2"):
            data_dir = tmp_path / name  # each "machine" has its own disk
            pool.add(
                make_worker(
                    name,
                    data_dir,
                    postgres_url,
                    tmp_path / "logs",
                    broker_url=redis.url,
                    storage_url=storage_url,
                    extra_env=extra,
                )
            )
        pool.start_all()
        ids = site.jobs.enqueue(*site.writes(20, steps=3, step_s=0.1))
        statuses = site.jobs.wait_finished(ids, 120)
        assert set(statuses.values()) == {"succeeded"}
        by_worker: dict[str, int] = {}
        for j in ids:
            name = owner(pool, site.jobs.get(j).worker_id).name
            by_worker[name] = by_worker.get(name, 0) + 1
        assert set(by_worker) == {"m1", "m2"}, by_worker  # both machines did work
        assert site.jobs.count_artifacts(ids) == 20
        assert _stored_outputs(storage_url, extra, ids) == {j: j.encode() for j in ids}
        for name in ("m1", "m2"):
            assert not (tmp_path / name / "blobs" / "jobs").exists()  # nothing on local disks
    site.jobs.close()


def test_worker_killed_on_the_last_attempt_job_is_dead_with_the_error_kept(site: Site) -> None:
    with WorkerPool() as pool:
        pool.add(site.worker("a"))
        pool.add(site.worker("b"))
        pool.start_all()
        [spec] = site.writes(1, steps=100, step_s=0.1)
        [job_id] = site.jobs.enqueue(replace(spec, max_attempts=1))
        job = wait_for(
            lambda: (j := site.jobs.get(job_id)).status == "running" and j.progress > 0 and j,
            60,
            0.05,
            "the job to run",
        )
        owner(pool, job.worker_id).kill()
        dead = site.jobs.wait_status(job_id, "dead", 60)
        assert dead.attempts == dead.max_attempts == 1
        assert dead.error == f"worker {job.worker_id} was lost on the last attempt (1/1)"
        assert site.jobs.count_artifacts([job_id]) == 0


def test_cancel_requested_while_the_worker_is_dead_is_not_lost(site: Site) -> None:
    """An admin cancels a running job whose worker has just died: it must end cancelled (within
    the issue's 10 s), not be requeued with the request forgotten and run to success."""
    with WorkerPool() as pool:
        pool.add(site.worker("a"))
        pool.add(site.worker("b"))
        pool.start_all()
        [job_id] = site.jobs.enqueue(*site.writes(1, steps=60, step_s=0.1))
        job = wait_for(
            lambda: (j := site.jobs.get(job_id)).status == "running" and j.progress > 0 and j,
            60,
            0.05,
            "the job to run",
        )
        owner(pool, job.worker_id).kill()
        with session_scope(site.jobs.factory) as s:  # what POST /v1/jobs/{id}/cancel does
            row = s.get(Job, job_id)
            assert row is not None and row.status == "running"
            site.jobs.queue.cancel(s, row)
        wait_for(
            lambda: site.jobs.get(job_id).status in FINISHED,
            10,
            0.1,
            "the cancelled job to finish",
        )
        final = site.jobs.get(job_id)
        assert final.status == "cancelled", (final.status, final.attempts, final.log_tail)
        assert site.jobs.count_artifacts([job_id]) == 0


def test_lost_debounced_job_with_a_successor_waiting_does_not_stall_recovery(
    site: Site, tmp_path: Path
) -> None:
    """A debounced job (concurrency key) dies while its successor waits: the sweeper must not
    wedge on the 'one queued per key' index. The successor runs, and other recovery (here a
    lost message) still happens."""
    group = f"area-{uuid.uuid4().hex[:6]}"
    key = f"test.aggregate:{group}"

    def agg(step_s: float) -> JobSpec:
        return JobSpec(
            kind="test.aggregate",
            fleet_id=site.fleet.id,
            payload={"group": group, "step_s": step_s},
            concurrency_key=key,
        )

    with WorkerPool() as pool:
        pool.add(site.worker("a"))
        pool.add(site.worker("b"))
        pool.start_all()
        [first] = site.jobs.enqueue(agg(30))
        job = site.jobs.wait_status(first, "running", 60)
        [successor] = site.jobs.enqueue(agg(0.1))  # waits: one runs per key
        assert successor != first
        owner(pool, job.worker_id).kill()
        # A job whose message is lost (sent to a broker no worker reads): only a sweep runs it.
        quiet = fast_settings(tmp_path / "quiet", site.db_url)
        with session_scope(site.jobs.factory) as s:
            lost = JobQueue(quiet, site.jobs.factory, make_celery(quiet)).enqueue(
                s, site.writes(1)[0]
            )
            lost_id = lost.id
        statuses = site.jobs.wait_finished([successor, lost_id], 30)
        assert statuses == {successor: "succeeded", lost_id: "succeeded"}, pool.logs()
        assert site.jobs.get(first).status != "running"
