"""Real job workers and a real Redis for the job tests: app.harness (which bench/ shares), with
the tests' own job kinds (tests/job_kinds.py: test.write, test.aggregate, kept out of
production) loaded into every worker, plus the stacks and probes only the tests use.
"""

import base64
import contextlib
import functools
import json
from collections.abc import Iterable, Iterator
from pathlib import Path

import httpx

from app.config import Settings
from app.db import migrate
from app.harness import (  # noqa: F401  (re-exported for the tests)
    BACKOFF_S,
    FINISHED,
    HEARTBEAT_S,
    LEASE_S,
    REDISPATCH_S,
    SWEEP_S,
    Jobs,
    RedisServer,
    Worker,
    WorkerPool,
    wait_for,
)
from app.harness import fast_settings as _fast_settings
from app.harness import make_worker as _make_worker
from app.main import create_app
from app.server import free_port, serve_in_thread  # noqa: F401
from tests.conftest import TEST_RATE_LIMITS, FleetKeys, new_fleet

REPO_ROOT = Path(__file__).resolve().parents[1]
# The tests' own processes send as fast as loopback allows: the raised limits of conftest.
fast_settings = functools.partial(_fast_settings, **TEST_RATE_LIMITS)
make_worker = functools.partial(
    _make_worker, job_modules=("tests.job_kinds",), import_root=REPO_ROOT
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
        worker.start()
        try:  # stopped also when it never gets ready: a slow start must not leak a worker
            worker.wait_ready()
            yield http, keys, settings
        finally:
            worker.stop()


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
    ids = []
    for path in sorted((broker_dir / "queue").glob("*.msg")):
        try:
            message = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # taken by a worker meanwhile
        args = json.loads(base64.b64decode(message["body"]))[0]
        ids.append(str(args[0]))
    return ids
