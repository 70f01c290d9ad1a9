"""The `navloc` command against the real server: keys, jobs list and jobs watch."""

from typer.testing import CliRunner

from app.cli import app
from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import Job
from tests.conftest import FleetKeys

runner = CliRunner()


def _job(settings: Settings, fleet: FleetKeys, status: str, error: str | None = None) -> str:
    engine = make_engine(settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        job = Job(fleet_id=fleet.id, kind="test.write", status=status, progress=1.0, error=error)
        if status == "succeeded":
            job.result = {"steps": 1}
        session.add(job)
        session.flush()
        job_id = job.id
    engine.dispose()
    return job_id


def test_jobs_list_and_watch(base_url: str, settings: Settings, fleet: FleetKeys) -> None:
    done = _job(settings, fleet, "succeeded")
    dead = _job(settings, fleet, "dead", "RuntimeError: boom")
    env = {"NAVLOC_API_URL": base_url, "NAVLOC_API_KEY": fleet.admin}
    listed = runner.invoke(app, ["jobs", "list"], env=env)
    assert listed.exit_code == 0, listed.output
    assert done in listed.output and dead in listed.output
    watched = runner.invoke(app, ["jobs", "watch", done], env=env)
    assert watched.exit_code == 0, watched.output
    assert "succeeded" in watched.output
    failed = runner.invoke(app, ["jobs", "watch", dead], env=env)
    assert failed.exit_code == 1
    assert "boom" in failed.output


def test_jobs_list_refuses_a_device_key(base_url: str, fleet: FleetKeys) -> None:
    result = runner.invoke(
        app, ["jobs", "list"], env={"NAVLOC_API_URL": base_url, "NAVLOC_API_KEY": fleet.device}
    )
    assert result.exit_code != 0
    assert "needs one of: admin" in result.output


def test_keys_create_bootstraps_a_fleet(settings: Settings) -> None:
    env = {
        "NAVLOC_DATA_DIR": str(settings.data_dir),
        "NAVLOC_DATABASE_URL": settings.resolved_database_url,
    }
    result = runner.invoke(
        app, ["keys", "create", "--fleet", "cli-fleet", "--role", "admin"], env=env
    )
    assert result.exit_code == 0, result.output
    key = result.output.strip().splitlines()[-1]
    assert key.startswith("nvl_")
