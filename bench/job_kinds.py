"""Job kinds of the benchmarks, kept out of the production registry (app/jobkinds.py).

Workers started by bench/common.py load this module through NAVLOC_JOB_MODULES, the setting an
operator uses for a plugin's handlers, so the bench measures the shipped worker unchanged.
"""

import time
from typing import Any

from app.jobs import JobContext, job_handler

WORK_KIND = "bench.work"


@job_handler(WORK_KIND)
def work(ctx: JobContext) -> dict[str, Any]:
    """Work in `steps` of `step_s` (reporting progress after each), then write one artifact.

    With steps=0 a job is the machinery's own cost: a claim, one tiny artifact file and row,
    and a fenced finish (bench/jobs.py's throughput). A few steps of 0.1 s give a running job
    with progress to kill a worker under (its recovery figure).
    """
    steps = int(ctx.payload.get("steps", 0))
    step_s = float(ctx.payload.get("step_s", 0.0))
    for step in range(steps):
        ctx.check_cancelled()
        time.sleep(step_s)
        ctx.progress((step + 1) / steps, f"step {step + 1}/{steps}")
    ctx.write_artifact("output.txt", ctx.job_id.encode())
    return {"steps": steps}
