"""/v1/jobs: fleet admins follow, cancel and retry background jobs."""

from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import and_, or_, select

from app.deps import AdminAuth, JobsDep, SessionDep
from app.drives import decode_cursor, encode_cursor
from app.errors import Problem, problems
from app.models import Job, JobStatus
from app.schemas import JobPage, JobRead

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

RETRYABLE = {JobStatus.failed.value, JobStatus.dead.value, JobStatus.cancelled.value}


def _job(session: SessionDep, fleet_id: str, job_id: str) -> Job:
    job = session.scalar(select(Job).where(Job.id == job_id, Job.fleet_id == fleet_id))
    if job is None:
        raise Problem(
            404,
            "job_not_found",
            f"No job {job_id!r} in your fleet.",
            fix="List jobs with GET /v1/jobs.",
            field="job_id",
        )
    return job


@router.get("", response_model=JobPage, summary="List jobs, newest first", responses=problems(400))
def list_jobs(
    principal: AdminAuth,
    session: SessionDep,
    kind: str | None = None,
    status: JobStatus | None = None,
    drive_id: str | None = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: str | None = None,
) -> JobPage:
    query = select(Job).where(Job.fleet_id == principal.fleet_id)
    if kind is not None:
        query = query.where(Job.kind == kind)
    if status is not None:
        query = query.where(Job.status == status.value)
    if drive_id is not None:
        query = query.where(Job.drive_id == drive_id)
    if cursor is not None:
        created_at, job_id = decode_cursor(cursor)
        query = query.where(
            or_(Job.created_at < created_at, and_(Job.created_at == created_at, Job.id < job_id))
        )
    rows = list(
        session.scalars(query.order_by(Job.created_at.desc(), Job.id.desc()).limit(limit + 1))
    )
    more = len(rows) > limit
    rows = rows[:limit]
    return JobPage(
        items=[JobRead.model_validate(j) for j in rows],
        next_cursor=encode_cursor(rows[-1]) if more and rows else None,
    )


@router.get("/{job_id}", response_model=JobRead, summary="A job: progress, log tail, result")
def read_job(job_id: str, principal: AdminAuth, session: SessionDep) -> JobRead:
    return JobRead.model_validate(_job(session, principal.fleet_id, job_id))


@router.post(
    "/{job_id}/cancel",
    response_model=JobRead,
    summary="Cancel a queued or running job",
    responses=problems(409),
)
def cancel_job(job_id: str, principal: AdminAuth, session: SessionDep, jobs: JobsDep) -> JobRead:
    job = _job(session, principal.fleet_id, job_id)
    if job.status not in (JobStatus.queued.value, JobStatus.running.value):
        raise Problem(
            409,
            "job_finished",
            f"Job {job_id} is {job.status}; only queued or running jobs can be cancelled.",
            fix="Retry it with POST /v1/jobs/{id}/retry instead, if it should run again.",
            field="job_id",
        )
    jobs.cancel(session, job)
    session.flush()
    return JobRead.model_validate(job)


@router.post(
    "/{job_id}/retry",
    response_model=JobRead,
    summary="Run a failed job again",
    responses=problems(409),
)
def retry_job(job_id: str, principal: AdminAuth, session: SessionDep, jobs: JobsDep) -> JobRead:
    job = _job(session, principal.fleet_id, job_id)
    if job.status not in RETRYABLE:
        raise Problem(
            409,
            "job_not_retryable",
            f"Job {job_id} is {job.status}; only failed, dead or cancelled jobs can be retried.",
            fix="Wait for it to finish, or cancel it first.",
            field="job_id",
        )
    jobs.retry(session, job)
    return JobRead.model_validate(job)
