"""`uvicorn app.main:app`, FastAPI's conventional entry point, in a real uvicorn process.

It once answered every request with a 500 ("'module' object is not callable"): an
`import app.tasks` in app/main.py rebound the name `app` to the package.
"""

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from app.db import migrate
from app.server import free_port
from tests.conftest import FleetKeys, make_settings, new_fleet

START_TIMEOUT_S = 60.0


def _wait_healthy(proc: subprocess.Popen[bytes], url: str) -> httpx.Response:
    """The first answer of the health route, once the server listens."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            raise AssertionError(f"uvicorn exited with {proc.returncode}")
        try:
            return httpx.get(f"{url}/v1/health", timeout=5)
        except httpx.TransportError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@pytest.fixture
def served(tmp_path: Path, database_factory) -> Iterator[tuple[str, FleetKeys]]:  # type: ignore[no-untyped-def]
    """The app as `uvicorn app.main:app` serves it, configured only through the environment."""
    settings = make_settings(tmp_path / "var", database_factory())
    migrate(settings)
    keys = new_fleet(settings)
    port = free_port()
    env = {
        **os.environ,
        "NAVLOC_DATA_DIR": str(settings.data_dir),
        "NAVLOC_DATABASE_URL": settings.resolved_database_url,
    }
    log_path = tmp_path / "uvicorn.log"
    with log_path.open("wb") as log:
        # cwd: a folder with no .env, so only the environment above configures the app.
        proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "app.main:app", "--port", str(port)],
            cwd=tmp_path,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_healthy(proc, url)
        yield url, keys
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        print(log_path.read_text(errors="replace"))


def test_uvicorn_app_main_app_serves(served: tuple[str, FleetKeys]) -> None:
    url, keys = served
    with httpx.Client(base_url=url, timeout=30) as http:
        health = http.get("/v1/health")
        assert health.status_code == 200, health.text
        assert health.headers["content-type"] == "application/json"
        assert health.json()["status"] == "ok"
        assert health.json()["database"] == "ok"
        # A route that reads the migrated database the environment points at.
        drives = http.get("/v1/drives", headers=keys.headers())
        assert drives.status_code == 200, drives.text
        assert drives.json()["items"] == []
        # A client's error is a 4xx problem, not a 500.
        anonymous = http.get("/v1/drives")
        assert anonymous.status_code == 401
        assert anonymous.headers["content-type"] == "application/problem+json"
