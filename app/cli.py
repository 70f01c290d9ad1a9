"""The `navloc` command: serve, keys, db, uploads, openapi and the demo."""

import json
import logging
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer
import uvicorn
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from app.config import Settings
from app.db import migrate
from app.models import Role

app = typer.Typer(help="navloc: learn to localize and guide a car from a phone camera.")
keys_app = typer.Typer(help="API keys.")
db_app = typer.Typer(help="Database schema.")
uploads_app = typer.Typer(help="Resumable uploads.")
jobs_app = typer.Typer(help="Background jobs (through the API, with an admin key).")
app.add_typer(keys_app, name="keys")
app.add_typer(db_app, name="db")
app.add_typer(uploads_app, name="uploads")
app.add_typer(jobs_app, name="jobs")
# Wide enough for the demo's tables when output goes to a file or CI log.
console = Console(width=None if sys.stdout.isatty() else 150)


@db_app.command("upgrade")
def db_upgrade(revision: str = "head") -> None:
    """Apply migrations up to REVISION."""
    migrate(Settings(), revision)
    console.print(f"database at [bold]{revision}[/]")


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Bind address (NAVLOC_HOST).")] = None,
    port: Annotated[int | None, typer.Option(help="Port (NAVLOC_PORT).")] = None,
    with_worker: Annotated[bool, typer.Option(help="Also start one job worker.")] = True,
) -> None:
    """Run the API and one job worker (migrating the database first)."""
    from app.main import create_app

    settings = Settings()
    logging.basicConfig(level=settings.log_level.upper())
    migrate(settings)
    worker = None
    if with_worker:
        # The embedded default needs no second command: one worker serving both queues.
        worker = subprocess.Popen([sys.executable, "-m", "app.cli", "worker"])
    try:
        uvicorn.run(
            create_app(settings),
            host=host or settings.host,
            port=port or settings.port,
            log_level=settings.log_level,
        )
    finally:
        if worker is not None:
            worker.terminate()
            worker.wait(timeout=60)


@app.command()
def worker(
    queues: Annotated[str, typer.Option(help="Comma-separated queues to serve.")] = "cpu,gpu",
    concurrency: Annotated[int, typer.Option(help="Jobs run at once in this worker.")] = 1,
) -> None:
    """Run a Celery worker for background jobs (any number, on any machines)."""
    from app.worker import celery_app, settings

    migrate(settings)
    celery_app.worker_main(
        [
            "worker",
            f"--queues={queues}",
            f"--concurrency={concurrency}",
            f"--loglevel={settings.log_level.upper()}",
            "--without-gossip",
            "--without-mingle",
        ]
    )


@keys_app.command("create")
def keys_create(
    fleet: Annotated[str, typer.Option(help="Fleet name; created if new.")],
    role: Annotated[Role, typer.Option(help="device, driver or admin.")],
    name: Annotated[str, typer.Option(help="A label for the key.")] = "",
) -> None:
    """Create an API key (bootstraps a fleet's first admin). The key is shown once."""
    from app.auth import create_key, get_or_create_fleet
    from app.db import make_engine, make_sessionmaker, session_scope

    settings = Settings()
    migrate(settings)
    engine = make_engine(settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        key, plaintext = create_key(session, get_or_create_fleet(session, fleet), role, name)
        key_id = key.id
    engine.dispose()
    console.print(
        f"key id {key_id} ({role.value}, fleet {fleet}); store it now, it is not shown again:"
    )
    typer.echo(plaintext)


@uploads_app.command("sweep")
def uploads_sweep() -> None:
    """Expire unfinished uploads past their Upload-Expires and free their bytes."""
    from app.db import make_engine, make_sessionmaker
    from app.sweep import sweep_expired_uploads

    settings = Settings()
    engine = make_engine(settings.resolved_database_url)
    swept = sweep_expired_uploads(make_sessionmaker(engine), settings.resolved_upload_dir)
    engine.dispose()
    console.print(f"expired {swept} uploads")


@app.command()
def openapi(
    out: Annotated[Path, typer.Option(help="Where to write it.")] = Path("openapi/openapi.json"),
) -> None:
    """Write the OpenAPI document (committed; a test fails on drift)."""
    from app.main import create_app

    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(create_app(Settings()).openapi(), indent=2, sort_keys=True) + "\n")
    console.print(f"wrote {out}")


@app.command()
def demo(
    data_dir: Annotated[Path, typer.Option(help="Fresh data dir for the demo.")] = Path("var/demo"),
) -> None:
    """The whole pipeline on the embedded default: serve, make keys, upload drives as a phone."""
    from app.demo import run_demo

    run_demo(data_dir, console)


ApiUrl = Annotated[str, typer.Option(envvar="NAVLOC_API_URL", help="The navloc API.")]
ApiKey = Annotated[str, typer.Option(envvar="NAVLOC_API_KEY", help="An admin key.")]


def _api_get(url: str, key: str, path: str, **params: str) -> dict[str, Any]:
    resp = httpx.get(
        url.rstrip("/") + path,
        params={k: v for k, v in params.items() if v},
        headers={"Authorization": f"Bearer {key}"},
        timeout=30,
    )
    if resp.status_code >= 400:
        body = resp.json()
        console.print(f"[red]{resp.status_code}: {body.get('detail')}[/] {body.get('fix', '')}")
        raise typer.Exit(1)
    result: dict[str, Any] = resp.json()
    return result


@jobs_app.command("list")
def jobs_list(
    url: ApiUrl = "http://127.0.0.1:8000",
    key: ApiKey = "",
    kind: str = "",
    status: str = "",
    drive_id: str = "",
) -> None:
    """The fleet's jobs, newest first."""
    page = _api_get(url, key, "/v1/jobs", kind=kind, status=status, drive_id=drive_id)
    table = Table("id", "kind", "status", "attempts", "progress", "created")
    for job in page["items"]:
        table.add_row(
            job["id"],
            job["kind"],
            job["status"],
            f"{job['attempts']}/{job['max_attempts']}",
            f"{job['progress']:.0%} {job['progress_message']}",
            job["created_at"],
        )
    console.print(table)


@jobs_app.command("watch")
def jobs_watch(job_id: str, url: ApiUrl = "http://127.0.0.1:8000", key: ApiKey = "") -> None:
    """Follow one job with a live progress bar until it ends."""
    finished = {"succeeded", "failed", "cancelled", "dead"}
    with Progress(console=console) as progress:
        task = progress.add_task(job_id, total=1.0)
        while True:
            job = _api_get(url, key, f"/v1/jobs/{job_id}")
            progress.update(
                task,
                completed=job["progress"],
                description=f"{job['kind']} {job['status']} {job['progress_message']}",
            )
            if job["status"] in finished:
                break
            time.sleep(1.0)
    console.print(f"{job['status']}: {job.get('error') or job.get('result')}")
    if job["status"] != "succeeded":
        raise typer.Exit(1)


@jobs_app.command("sweep")
def jobs_sweep() -> None:
    """Requeue jobs of lost workers and resend lost messages, once."""
    from app.db import make_engine, make_sessionmaker
    from app.jobs import JobQueue, make_celery

    settings = Settings()
    engine = make_engine(settings.resolved_database_url)
    queue = JobQueue(settings, make_sessionmaker(engine), make_celery(settings))
    console.print(queue.sweep())
    engine.dispose()


def _register_simulate() -> None:
    from app.sim_cli import simulate

    app.command("simulate")(simulate)


_register_simulate()


def _register_models() -> None:
    from app.models_cli import models_app, train

    app.add_typer(models_app, name="models")
    app.command("train")(train)


_register_models()


def _register_map() -> None:
    from app.map_cli import map_app

    app.add_typer(map_app, name="map")


_register_map()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
