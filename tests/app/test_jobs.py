"""Background jobs end to end: real Celery workers in their own processes (`navloc worker`),
the filesystem broker (and one test over a real Redis), the app on a real port.

Two workers serve the session's data directory for the whole module; each test uses its own
fleet. Jobs are created through the same JobQueue the app uses (there is no public API to
create arbitrary jobs), and followed, cancelled and retried through /v1/jobs.
"""

import hashlib
import itertools
import os
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from app.config import Settings
from app.db import migrate, session_scope
from app.jobs import JobQueue, JobSpec, make_celery
from app.models import Job
from tests.conftest import FleetKeys, make_settings, new_fleet
from tests.jobs_helpers import (
    Jobs,
    RedisServer,
    WorkerPool,
    artifact_files,
    fast_settings,
    filesystem_messages,
    make_worker,
    wait_for,
)

FINISH_S = 60.0  # generous bound for a job to finish on a loaded 2-core machine


@pytest.fixture(scope="module")
def workers(settings: Settings, tmp_path_factory: pytest.TempPathFactory) -> Iterator[WorkerPool]:
    logs = tmp_path_factory.mktemp("worker-logs")
    with WorkerPool() as pool:
        for name in ("a", "b"):
            pool.add(make_worker(name, settings.data_dir, settings.resolved_database_url, logs))
        pool.start_all()
        yield pool


@pytest.fixture
def jobs(settings: Settings, workers: WorkerPool) -> Iterator[Jobs]:
    j = Jobs.open(settings)
    yield j
    j.close()


@pytest.fixture
def blobs(settings: Settings) -> Path:
    return settings.data_dir / "blobs"


def spec(fleet: FleetKeys, kind: str = "test.write", **kw: Any) -> JobSpec:
    payload = kw.pop("payload", {"steps": 0})
    return JobSpec(kind=kind, fleet_id=fleet.id, payload=payload, **kw)


def api_job(http: httpx.Client, fleet: FleetKeys, job_id: str) -> dict[str, Any]:
    resp = http.get(f"/v1/jobs/{job_id}", headers=fleet.headers("admin"))
    assert resp.status_code == 200, resp.text
    body: dict[str, Any] = resp.json()
    return body


def wait_api_status(
    http: httpx.Client, fleet: FleetKeys, job_id: str, status: str, timeout_s: float = FINISH_S
) -> dict[str, Any]:
    return wait_for(
        lambda: (j := api_job(http, fleet, job_id))["status"] == status and j,
        timeout_s,
        0.1,
        f"job {job_id} to be {status}",
    )


def test_enqueue_only_after_commit(
    settings: Settings, jobs: Jobs, fleet: FleetKeys, blobs: Path, tmp_path: Path
) -> None:
    # A broker no worker reads, so what was sent can be counted.
    quiet = fast_settings(tmp_path, settings.resolved_database_url)
    quiet_queue = JobQueue(quiet, jobs.factory, make_celery(quiet))
    broker = quiet.resolved_broker_dir

    session = jobs.factory()
    job = quiet_queue.enqueue(session, spec(fleet))
    rolled_back = job.id
    assert session.get(Job, rolled_back) is not None
    assert filesystem_messages(broker) == []  # nothing sent before the commit
    session.rollback()
    session.close()
    assert filesystem_messages(broker) == []  # nor after a rollback
    with jobs.factory() as s:
        assert s.get(Job, rolled_back) is None

    with session_scope(jobs.factory) as s:
        committed_quiet = quiet_queue.enqueue(s, spec(fleet)).id
        assert filesystem_messages(broker) == []
    assert filesystem_messages(broker) == [committed_quiet]  # sent once it committed

    # Through the workers' broker: the committed job runs, the rolled-back one never exists.
    session = jobs.factory()
    never = jobs.queue.enqueue(session, spec(fleet)).id
    session.rollback()
    session.close()
    [ran] = jobs.enqueue(spec(fleet))
    assert jobs.wait_status(ran, "succeeded", FINISH_S).attempts == 1
    # The message sent to the quiet broker is lost as far as the workers go: their sweeper
    # sends the committed job again, and it runs.
    assert jobs.wait_status(committed_quiet, "succeeded", FINISH_S).attempts == 1
    with jobs.factory() as s:
        assert s.get(Job, never) is None
    assert artifact_files(blobs, [never, ran]) == {never: [], ran: ["output.txt"]}


def test_unreadable_message_files_do_not_stop_the_workers(
    settings: Settings, workers: WorkerPool, jobs: Jobs, fleet: FleetKeys, blobs: Path
) -> None:
    # What kombu's own filesystem transport leaves when a sender is killed between creating a
    # message file and writing it (an empty file), or mid-write (cut JSON); before
    # app.broker, either one made the worker that read it exit (celery/kombu#1551).
    queue_dir = settings.resolved_broker_dir / "queue"
    (queue_dir / f"1_{uuid.uuid4()}.cpu.msg").write_bytes(b"")
    (queue_dir / f"2_{uuid.uuid4()}.cpu.msg").write_bytes(b'{"body": "eyJh')
    wait_for(
        lambda: not list(queue_dir.glob("[12]_*.cpu.msg")),
        FINISH_S,
        0.1,
        "the workers to take the unreadable files",
    )
    [job_id] = jobs.enqueue(spec(fleet))
    assert jobs.wait_status(job_id, "succeeded", FINISH_S).attempts == 1
    assert [w.name for w in workers.workers if not w.alive()] == []
    # The whole logs: logs() keeps only their tails, and a long-lived pool logs a lot.
    dropped = "dropped an unreadable message on queue cpu"
    assert any(dropped in w.log_text() for w in workers.workers)
    assert artifact_files(blobs, [job_id]) == {job_id: ["output.txt"]}


def test_the_sweeper_removes_message_files_a_dead_sender_left_half_written(
    settings: Settings, jobs: Jobs, tmp_path: Path
) -> None:
    quiet = fast_settings(tmp_path, settings.resolved_database_url)
    queue = JobQueue(quiet, jobs.factory, make_celery(quiet))
    queue_dir = quiet.resolved_broker_dir / "queue"
    stale = queue_dir / f"1_{uuid.uuid4()}.cpu.msg.part"
    fresh = queue_dir / f"2_{uuid.uuid4()}.cpu.msg.part"
    waiting = queue_dir / f"3_{uuid.uuid4()}.cpu.msg"
    for path in (stale, fresh, waiting):
        path.write_bytes(b'{"body": "')
    hour_ago = time.time() - 3600
    os.utime(stale, (hour_ago, hour_ago))
    os.utime(waiting, (hour_ago, hour_ago))
    queue.sweep()
    # Only the old partial goes: a fresh one may still be being written, and a whole message
    # waits for a worker however old it is.
    assert sorted(p.name for p in queue_dir.iterdir()) == sorted([fresh.name, waiting.name])


def test_idempotency_key_gives_the_same_job(jobs: Jobs, fleet: FleetKeys, blobs: Path) -> None:
    key = f"drive-upload-{uuid.uuid4().hex}"
    [first] = jobs.enqueue(spec(fleet, idempotency_key=key))
    [again, same_tx] = jobs.enqueue(
        spec(fleet, idempotency_key=key), spec(fleet, idempotency_key=key)
    )
    assert first == again == same_tx
    jobs.wait_status(first, "succeeded", FINISH_S)
    [after] = jobs.enqueue(spec(fleet, idempotency_key=key))
    assert after == first
    with jobs.factory() as s:
        rows = s.scalars(select(Job).where(Job.idempotency_key == key)).all()
    assert [r.id for r in rows] == [first]
    assert rows[0].attempts == 1
    assert jobs.count_artifacts([first]) == 1


def test_job_runs_to_success_with_progress_log_and_artifact(
    http: httpx.Client, jobs: Jobs, fleet: FleetKeys, blobs: Path
) -> None:
    text = f"hello {uuid.uuid4().hex}"
    [job_id] = jobs.enqueue(
        spec(fleet, payload={"steps": 3, "step_s": 0.05, "text": text}, drive_id="drive-1")
    )
    job = wait_api_status(http, fleet, job_id, "succeeded")
    assert job["progress"] == 1.0
    assert job["attempts"] == 1
    assert job["result"] == {"steps": 3}
    assert job["error"] is None
    assert "attempt 1 on " in job["log_tail"]
    assert job["drive_id"] == "drive-1"
    assert job["started_at"] <= job["finished_at"]
    [art] = jobs.artifacts([job_id])
    assert (art.name, art.storage_key) == ("output.txt", f"jobs/{job_id}/output.txt")
    data = (blobs / art.storage_key).read_bytes()
    assert data == text.encode()
    assert (art.sha256, art.size_bytes) == (hashlib.sha256(data).hexdigest(), len(data))
    assert artifact_files(blobs, [job_id]) == {job_id: ["output.txt"]}


def test_poison_job_is_dead_after_exactly_max_attempts_then_retry_reruns_it(
    http: httpx.Client, jobs: Jobs, fleet: FleetKeys, blobs: Path
) -> None:
    [job_id] = jobs.enqueue(spec(fleet, payload={"steps": 0, "poison": True}, max_attempts=3))
    job = wait_api_status(http, fleet, job_id, "dead")
    assert job["attempts"] == job["max_attempts"] == 3
    assert job["error"] == "RuntimeError: planned failure on attempt 3"
    assert [f"attempt {n} on " in job["log_tail"] for n in (1, 2, 3)] == [True] * 3
    assert "attempt 4 on " not in job["log_tail"]
    assert jobs.count_artifacts([job_id]) == 0
    assert artifact_files(blobs, [job_id]) == {job_id: []}

    resp = http.post(f"/v1/jobs/{job_id}/retry", headers=fleet.headers("admin"))
    assert resp.status_code == 200, resp.text
    assert (resp.json()["status"], resp.json()["attempts"], resp.json()["error"]) == (
        "queued",
        0,
        None,
    )
    again = wait_api_status(http, fleet, job_id, "dead")
    assert again["attempts"] == 3
    assert again["finished_at"] > job["finished_at"]
    assert again["log_tail"].count("planned failure on attempt") == 6  # it really ran again


def test_permanent_failure_fails_after_one_attempt(
    http: httpx.Client, jobs: Jobs, fleet: FleetKeys
) -> None:
    [job_id] = jobs.enqueue(spec(fleet, payload={"invalid": True}, max_attempts=3))
    job = wait_api_status(http, fleet, job_id, "failed")
    assert job["attempts"] == 1
    assert job["error"] == "payload marked invalid"
    # A finished job cannot be cancelled; it can be retried (and fails the same way).
    assert http.post(f"/v1/jobs/{job_id}/cancel", headers=fleet.headers("admin")).status_code == 409


def test_cancel_running_job_within_10_s(
    http: httpx.Client, jobs: Jobs, fleet: FleetKeys, blobs: Path
) -> None:
    [job_id] = jobs.enqueue(spec(fleet, payload={"steps": 100, "step_s": 0.1}))
    wait_for(
        lambda: (j := api_job(http, fleet, job_id))["status"] == "running" and j["progress"] > 0,
        FINISH_S,
        0.1,
        "the job to be running and reporting progress",
    )
    resp = http.post(f"/v1/jobs/{job_id}/cancel", headers=fleet.headers("admin"))
    assert resp.status_code == 200, resp.text
    assert resp.json()["cancel_requested"] is True
    job = wait_api_status(http, fleet, job_id, "cancelled", timeout_s=10.0)  # the bound
    assert job["error"] == "cancelled by an admin"
    assert job["progress"] < 1.0
    assert jobs.count_artifacts([job_id]) == 0
    assert artifact_files(blobs, [job_id]) == {job_id: []}
    assert http.post(f"/v1/jobs/{job_id}/cancel", headers=fleet.headers("admin")).status_code == 409


def test_cancel_queued_job_is_immediate_and_it_never_runs(
    http: httpx.Client,
    settings: Settings,
    jobs: Jobs,
    fleet: FleetKeys,
    blobs: Path,
    tmp_path: Path,
) -> None:
    # Sent to a broker no worker reads, so it is still queued when the cancel comes.
    quiet = fast_settings(tmp_path, settings.resolved_database_url)
    with session_scope(jobs.factory) as s:
        job_id = JobQueue(quiet, jobs.factory, make_celery(quiet)).enqueue(s, spec(fleet)).id
    resp = http.post(f"/v1/jobs/{job_id}/cancel", headers=fleet.headers("admin"))
    assert resp.status_code == 200, resp.text
    assert resp.json()["status"] == "cancelled"
    assert resp.json()["finished_at"] is not None
    # Its message now reaches the workers anyway, followed by another job: nothing to claim.
    jobs.queue.dispatch([(job_id, "cpu")])
    [marker] = jobs.enqueue(spec(fleet))
    jobs.wait_status(marker, "succeeded", FINISH_S)
    job = api_job(http, fleet, job_id)
    assert (job["status"], job["attempts"], job["started_at"]) == ("cancelled", 0, None)
    assert artifact_files(blobs, [job_id]) == {job_id: []}

    # Retry brings a cancelled job back, and it runs.
    assert http.post(f"/v1/jobs/{job_id}/retry", headers=fleet.headers("admin")).status_code == 200
    assert wait_api_status(http, fleet, job_id, "succeeded")["attempts"] == 1
    assert jobs.count_artifacts([job_id]) == 1
    assert http.post(f"/v1/jobs/{job_id}/retry", headers=fleet.headers("admin")).status_code == 409


def test_list_filters_and_cursor_pagination(
    http: httpx.Client, jobs: Jobs, fleet: FleetKeys
) -> None:
    ok = jobs.enqueue(*[spec(fleet, drive_id="drive-a") for _ in range(4)])
    bad = jobs.enqueue(
        spec(fleet, payload={"invalid": True}, drive_id="drive-b"),
        spec(fleet, kind="test.no-such-kind", drive_id="drive-b"),
    )
    other_kind = bad[1]
    jobs.wait_finished(ok + bad, FINISH_S)
    admin = fleet.headers("admin")

    def ids(**params: Any) -> list[str]:
        resp = http.get("/v1/jobs", params=params, headers=admin)
        assert resp.status_code == 200, resp.text
        return [j["id"] for j in resp.json()["items"]]

    assert set(ids()) == set(ok + bad)
    assert set(ids(kind="test.write")) == set(ok + bad[:1])
    assert ids(kind="test.no-such-kind") == [other_kind]
    assert set(ids(status="succeeded")) == set(ok)
    assert set(ids(status="failed")) == set(bad)
    assert ids(status="running") == []
    assert set(ids(drive_id="drive-a")) == set(ok)
    assert set(ids(drive_id="drive-b", status="failed", kind="test.write")) == {bad[0]}
    assert http.get("/v1/jobs", params={"status": "nope"}, headers=admin).status_code == 422

    # Cursor pagination: newest first, every job exactly once.
    seen: list[dict[str, Any]] = []
    cursor = None
    pages = 0
    while True:
        params: dict[str, Any] = {"limit": 4}
        if cursor:
            params["cursor"] = cursor
        page = http.get("/v1/jobs", params=params, headers=admin).json()
        seen += page["items"]
        pages += 1
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert pages == 2
    assert sorted(j["id"] for j in seen) == sorted(ok + bad)
    order = [(j["created_at"], j["id"]) for j in seen]
    assert order == sorted(order, reverse=True)


def test_jobs_api_is_admin_only(http: httpx.Client, jobs: Jobs, fleet: FleetKeys) -> None:
    [job_id] = jobs.enqueue(spec(fleet))
    for role in ("device", "driver"):
        h = fleet.headers(role)
        assert http.get("/v1/jobs", headers=h).status_code == 403
        assert http.get(f"/v1/jobs/{job_id}", headers=h).status_code == 403
        assert http.post(f"/v1/jobs/{job_id}/cancel", headers=h).status_code == 403
        assert http.post(f"/v1/jobs/{job_id}/retry", headers=h).status_code == 403
    assert http.get("/v1/jobs").status_code == 401
    assert http.get(f"/v1/jobs/{uuid.uuid4().hex}", headers=fleet.headers("admin")).status_code == (
        404
    )


def test_debounced_chain_never_overlaps_and_the_last_run_sees_everything(
    jobs: Jobs, fleet: FleetKeys
) -> None:
    n = 6
    group = f"area-{uuid.uuid4().hex[:8]}"
    writes = jobs.enqueue(
        *[spec(fleet, payload={"steps": 2, "step_s": 0.1, "group": group}) for _ in range(n)]
    )
    assert set(jobs.wait_finished(writes, FINISH_S).values()) == {"succeeded"}
    key = f"test.aggregate:{group}"

    def aggregates() -> list[Job]:
        with jobs.factory() as s:
            rows = list(s.scalars(select(Job).where(Job.concurrency_key == key)))
            for r in rows:
                s.expunge(r)
        return rows

    wait_for(
        lambda: all(a.status == "succeeded" for a in aggregates()),
        FINISH_S,
        0.2,
        "every aggregate to succeed",
    )
    runs = sorted(aggregates(), key=lambda a: a.started_at)
    assert 1 <= len(runs) <= n
    assert all(a.kind == "test.aggregate" and a.parent_id in writes for a in runs)
    for before, after in itertools.pairwise(runs):
        assert before.finished_at <= after.started_at, "two aggregates ran at once"
    assert runs[-1].result == {"seen": n}, [a.result for a in runs]
    seen = [a.result["seen"] for a in runs if a.result]
    assert seen == sorted(seen)
    assert jobs.count_artifacts([a.id for a in runs]) == len(runs)


def test_jobs_over_redis(tmp_path: Path, database_factory) -> None:  # type: ignore[no-untyped-def]
    # Its own database, so the filesystem workers' sweepers never see these jobs.
    settings = make_settings(tmp_path / "var", database_factory())
    migrate(settings)
    fleet = new_fleet(settings)
    with RedisServer(tmp_path / "redis") as redis, WorkerPool() as pool:
        worker = pool.add(
            make_worker(
                "redis",
                settings.data_dir,
                settings.resolved_database_url,
                tmp_path,
                broker_url=redis.url,
            )
        )
        worker.start().wait_ready()
        over_redis = Jobs.open(
            fast_settings(settings.data_dir, settings.resolved_database_url, broker_url=redis.url)
        )
        try:
            ids = over_redis.enqueue(
                *[spec(fleet, payload={"steps": 1, "text": str(i)}) for i in range(10)]
            )
            statuses = over_redis.wait_finished(ids, FINISH_S)
            assert set(statuses.values()) == {"succeeded"}
            pids = {str(p) for p in worker.pool_pids()}
            assert {str(over_redis.get(i).worker_id).rsplit(":", 1)[1] for i in ids} <= pids
            assert over_redis.count_artifacts(ids) == 10
            files = artifact_files(settings.data_dir / "blobs", ids)
            assert files == {i: ["output.txt"] for i in ids}
        finally:
            over_redis.close()
