"""Job kinds for the job machinery's own tests: real jobs with observable side effects (files
and rows) that exercise it end to end. Workers load them with NAVLOC_JOB_MODULES."""

import json
import time
from typing import Any

from sqlalchemy import func, select

from app.db import session_scope
from app.jobs import JobContext, JobFailed, JobSpec, job_handler
from app.models import Job, JobArtifact, JobStatus


@job_handler("test.write")
def write_file(ctx: JobContext) -> dict[str, Any]:
    """Work in `steps` of `step_s`, then write one artifact; optionally fail or chain.

    payload: steps, step_s, text, fail_attempts (fail the first N attempts), poison (always
    fail), invalid (fail permanently), group (chain a debounced `test.aggregate`).
    """
    steps = int(ctx.payload.get("steps", 1))
    step_s = float(ctx.payload.get("step_s", 0.0))
    if ctx.payload.get("invalid"):
        raise JobFailed("payload marked invalid")
    for step in range(steps):
        ctx.check_cancelled()
        time.sleep(step_s)
        ctx.progress((step + 1) / steps, f"step {step + 1}/{steps}")
    if ctx.payload.get("poison") or ctx.attempt <= int(ctx.payload.get("fail_attempts", 0)):
        raise RuntimeError(f"planned failure on attempt {ctx.attempt}")
    ctx.write_artifact("output.txt", str(ctx.payload.get("text", ctx.job_id)).encode())
    group = ctx.payload.get("group")
    if group:
        ctx.enqueue(
            JobSpec(
                kind="test.aggregate",
                fleet_id=ctx.fleet_id,
                payload={"group": group},
                concurrency_key=f"test.aggregate:{group}",
                parent_id=ctx.job_id,
            )
        )
    return {"steps": steps}


@job_handler("test.aggregate")
def aggregate(ctx: JobContext) -> dict[str, Any]:
    """Counts the group's finished `test.write` jobs, as map.build will read annotated drives."""
    group = ctx.payload["group"]
    with session_scope(ctx.factory) as session:
        done = session.scalar(
            select(func.count())
            .select_from(JobArtifact)
            .join(Job, Job.id == JobArtifact.job_id)
            .where(
                Job.kind == "test.write",
                Job.status == JobStatus.succeeded.value,
                Job.payload["group"].as_string() == group,
            )
        )
    time.sleep(float(ctx.payload.get("step_s", 0.2)))
    ctx.check_cancelled()
    ctx.write_artifact("aggregate.json", json.dumps({"group": group, "seen": done}).encode())
    return {"seen": done}
