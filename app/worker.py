"""The Celery worker process: `navloc worker` (or `celery -A app.worker worker`).

Settings come from the environment, like the API's. Each worker also runs the sweeper.
"""

import importlib
import logging
import threading
from functools import cache
from typing import Any

from celery.signals import worker_ready, worker_shutdown

import app.tasks  # noqa: F401  (registers the handlers)
from app.config import Settings
from app.db import make_engine, make_sessionmaker
from app.jobs import TASK_NAME, JobQueue, JobRunner, make_celery
from app.storage import storage_from_settings

log = logging.getLogger(__name__)
settings = Settings()
for _module in settings.job_modules:
    importlib.import_module(_module)
celery_app = make_celery(settings)
_stop_sweeping = threading.Event()


@cache
def _runner() -> JobRunner:
    # Built lazily in each pool process (after fork), never shared across a fork.
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    queue = JobQueue(settings, factory, celery_app)
    return JobRunner(queue, storage_from_settings(settings))


@celery_app.task(name=TASK_NAME, acks_late=True, ignore_result=True)
def run_job(job_id: str) -> str | None:
    return _runner().run(job_id)


def _sweep_forever() -> None:
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    queue = JobQueue(settings, factory, celery_app)
    while not _stop_sweeping.wait(settings.job_sweep_interval_s):
        try:
            queue.sweep()
        except Exception:
            log.exception("job sweep failed")


@worker_ready.connect
def _start_sweeper(**_: Any) -> None:
    threading.Thread(target=_sweep_forever, name="navloc-sweeper", daemon=True).start()


@worker_shutdown.connect
def _stop_sweeper(**_: Any) -> None:
    _stop_sweeping.set()
