"""Load benchmark (issue 19 part 5): phones uploading drives, apps polling drives, drivers
reading areas and models, admins listing jobs and keys, against the real server.

    python bench/load.py            # ~3 minutes on 2 cores; writes bench/results/load.json
    make load

The server is `python -m app.cli serve --no-with-worker` (uvicorn, one process) on a free
loopback port with a SQLite file database, local blobs and the embedded (filesystem) job
broker, as `navloc serve` runs on a phone fleet's first machine. The clients are a locust
profile run headless through locust's library API (gevent users in this process).

Users (each phone and each app with its own key, as in a fleet):
- Phone: creates a drive, uploads a real MP4 (ml.sim.synthetic_video, 8 s 320x180 H.264) and
  a GPX track (ml.sim.synthetic + phone_gps) with tus in 128 KiB chunks, paced like a phone's
  uplink, then reads the drive back; a few seconds later the next drive.
- DriveApp (device key): polls the drive list and one drive.
- Driver (driver key): polls the areas, one area and the models.
- Admin: lists jobs, reads one job, lists keys.

Phases: idle (each user kind alone, one user, one kind after another), then loaded
(PHONES phones + 2 apps + 2 drivers + 1 admin at once). Each request kind's p50/p99 in both.
At the end the jobs table is checked: each drive whose upload finished got exactly one
annotate.drive job (lost: none; duplicated: more than one).

/v1/localize is not in the mix: it needs an area with an active trained model, and no neutral
builder of a served area was committed when this was written (see the report in the results).
"""

import argparse
import base64
import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import gevent
import numpy as np

# locust monkey-patches the standard library with gevent when imported: nothing imported
# before it may load ssl (httpx, urllib.request, requests), so the set-up's HTTP client,
# requests, is imported inside the functions that use it.
from locust import FastHttpUser, between, constant, task
from locust.env import Environment
from sqlalchemy import func, select

from app.auth import create_key, get_or_create_fleet
from app.config import Settings
from app.db import make_engine, make_sessionmaker, migrate, session_scope
from app.jobkinds import ANNOTATE_DRIVE
from app.models import Drive, Job, Role
from app.server import free_port
from ml.sim.phone_gps import write_gpx
from ml.sim.synthetic import synthetic_motion, synthetic_track
from ml.sim.synthetic_video import write_test_video

REPO_ROOT = Path(__file__).resolve().parents[1]
RESULTS = REPO_ROOT / "bench" / "results" / "load.json"

PHONES = 20
APPS, DRIVERS, ADMINS = 2, 2, 1
CHUNK_BYTES = 128 * 1024
# A phone's uplink: one 128 KiB chunk per PACE_S is ~4 Mbit/s, a good mobile connection.
PACE_S = 0.25
VIDEO_S = 20.0
VARIANTS = 3
IDLE_WAIT_S = 0.1  # distinct drive recordings the phones cycle through
TUS = {"Tus-Resumable": "1.0.0"}
OCTETS = "application/offset+octet-stream"


@dataclass
class Recording:
    video: bytes
    gps: bytes
    video_sha256: str
    gps_sha256: str


@dataclass
class Shared:
    """What the users read (keys, files, the area) and what phones report back."""

    recordings: list[Recording] = field(default_factory=list)
    device_keys: list[str] = field(default_factory=list)
    app_keys: list[str] = field(default_factory=list)
    driver_keys: list[str] = field(default_factory=list)
    admin_keys: list[str] = field(default_factory=list)
    area_id: str = ""
    finished_drives: list[str] = field(default_factory=list)


SHARED = Shared()


def _auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _b64(value: str) -> str:
    return base64.b64encode(value.encode()).decode()


def _take(keys: list[str]) -> str:
    # Each user its own key; keys come back when a user stops, for the next phase.
    return keys.pop(0)


class Phone(FastHttpUser):
    fixed_count = PHONES
    # A phone uploads after each trip: with 20 of them, a new drive every ~0.7 s in all.
    wait_time = between(8.0, 16.0)

    def on_start(self) -> None:
        self.key = _take(SHARED.device_keys)

    def on_stop(self) -> None:
        SHARED.device_keys.append(self.key)

    @task
    def upload_drive(self) -> None:
        rec = random.choice(SHARED.recordings)
        body = {
            "device_id": f"phone-{self.key[-6:]}",
            "started_at": "2026-06-01T08:00:00+02:00",
            "camera": {
                "fps": 30,
                "width_px": 320,
                "height_px": 180,
                "hfov_deg": 65,
                "mount_height_m": 1.3,
            },
        }
        made = self.client.post(
            "/v1/drives", json=body, headers=_auth(self.key), name="POST /v1/drives"
        )
        if made.status_code != 201:
            return
        drive_id = made.json()["id"]
        for kind, data, sha256, name in (
            ("video", rec.video, rec.video_sha256, "drive.mp4"),
            ("gps", rec.gps, rec.gps_sha256, "drive.gpx"),
        ):
            if not self._tus_upload(drive_id, kind, data, sha256, name):
                return
        drive = self.client.get(
            f"/v1/drives/{drive_id}", headers=_auth(self.key), name="GET /v1/drives/{drive_id}"
        )
        if drive.status_code == 200 and drive.json()["state"] == "uploaded":
            SHARED.finished_drives.append(drive_id)

    def _tus_upload(self, drive_id: str, kind: str, data: bytes, sha256: str, name: str) -> bool:
        meta = {"drive_id": drive_id, "kind": kind, "filename": name, "sha256": sha256}
        created = self.client.post(
            "/v1/uploads",
            headers={
                **TUS,
                **_auth(self.key),
                "Upload-Length": str(len(data)),
                "Upload-Metadata": ",".join(f"{k} {_b64(v)}" for k, v in meta.items()),
            },
            name="POST /v1/uploads",
        )
        if created.status_code != 201:
            return False
        url = created.headers["Location"]
        for offset in range(0, len(data), CHUNK_BYTES):
            gevent.sleep(PACE_S)  # the phone's uplink, not the server, sets the pace
            patched = self.client.patch(
                url,
                data=data[offset : offset + CHUNK_BYTES],
                headers={
                    **TUS,
                    **_auth(self.key),
                    "Content-Type": OCTETS,
                    "Upload-Offset": str(offset),
                },
                name="PATCH /v1/uploads/{upload_id}",
            )
            if patched.status_code != 204:
                return False
        return True


class DriveApp(FastHttpUser):
    """The phone's companion app (or the fleet's web page) polling drives."""

    fixed_count = APPS
    wait_time = between(0.5, 1.5)

    def on_start(self) -> None:
        self.key = _take(SHARED.app_keys)

    def on_stop(self) -> None:
        SHARED.app_keys.append(self.key)

    @task
    def poll(self) -> None:
        page = self.client.get("/v1/drives", headers=_auth(self.key), name="GET /v1/drives")
        if page.status_code != 200:
            return
        items = page.json()["items"]
        if items:
            drive_id = random.choice(items)["id"]
            self.client.get(
                f"/v1/drives/{drive_id}",
                headers=_auth(self.key),
                name="GET /v1/drives/{drive_id}",
            )


class Driver(FastHttpUser):
    fixed_count = DRIVERS
    wait_time = between(0.5, 1.5)

    def on_start(self) -> None:
        self.key = _take(SHARED.driver_keys)

    def on_stop(self) -> None:
        SHARED.driver_keys.append(self.key)

    @task
    def poll(self) -> None:
        self.client.get("/v1/areas", headers=_auth(self.key), name="GET /v1/areas")
        self.client.get(
            f"/v1/areas/{SHARED.area_id}",
            headers=_auth(self.key),
            name="GET /v1/areas/{area_id}",
        )
        self.client.get("/v1/models", headers=_auth(self.key), name="GET /v1/models")


class Admin(FastHttpUser):
    fixed_count = ADMINS
    wait_time = between(0.5, 1.5)

    def on_start(self) -> None:
        self.key = _take(SHARED.admin_keys)

    def on_stop(self) -> None:
        SHARED.admin_keys.append(self.key)

    @task
    def list_things(self) -> None:
        jobs = self.client.get("/v1/jobs", headers=_auth(self.key), name="GET /v1/jobs")
        if jobs.status_code == 200 and jobs.json()["items"]:
            job_id = random.choice(jobs.json()["items"])["id"]
            self.client.get(
                f"/v1/jobs/{job_id}", headers=_auth(self.key), name="GET /v1/jobs/{job_id}"
            )
        self.client.get("/v1/keys", headers=_auth(self.key), name="GET /v1/keys")


USER_KINDS: list[type[FastHttpUser]] = [Phone, DriveApp, Driver, Admin]


# -- set-up ---------------------------------------------------------------------------------


def make_recordings(work: Path, count: int) -> list[Recording]:
    """Real phone files: an H.264 MP4 and a GPX track of the same synthetic drive."""
    out = []
    for seed in range(count):
        video_path = write_test_video(
            work / f"drive{seed}.mp4", width_px=320, height_px=180, duration_s=VIDEO_S, seed=seed
        )
        motion = synthetic_motion(seed, video_s=VIDEO_S)
        track = synthetic_track(motion, video_start_s=1.78e9 + 3600 * seed, offset_s=0.0, seed=seed)
        track = replace(track, alt_m=track.alt_m * 0 + 12.0)  # phones log an altitude
        video, gps = video_path.read_bytes(), write_gpx(track)
        digests = hashlib.sha256(video).hexdigest(), hashlib.sha256(gps).hexdigest()
        out.append(Recording(video, gps, *digests))
    return out


@dataclass
class Bootstrap:
    fleet_id: str
    keys: dict[str, list[str]]


def bootstrap(settings: Settings, phones: int) -> Bootstrap:
    migrate(settings)
    engine = make_engine(settings.resolved_database_url)
    counts = {"device": phones, "app": APPS, "driver": DRIVERS, "admin": ADMINS + 1}
    roles = {"device": Role.device, "app": Role.device, "driver": Role.driver, "admin": Role.admin}
    keys: dict[str, list[str]] = {}
    with session_scope(make_sessionmaker(engine)) as session:
        fleet = get_or_create_fleet(session, "load")
        for what, n in counts.items():
            keys[what] = [
                create_key(session, fleet, roles[what], f"load {what} {i}")[1] for i in range(n)
            ]
        fleet_id = fleet.id
    engine.dispose()
    return Bootstrap(fleet_id, keys)


SERVE = [sys.executable, "-m", "app.cli", "serve", "--no-with-worker"]


class Server:
    """`python -m app.cli serve --no-with-worker` in its own process group."""

    def __init__(self, settings: Settings, log_path: Path) -> None:
        self.port = free_port("127.0.0.1")
        self.url = f"http://127.0.0.1:{self.port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("NAVLOC_")}
        env.update(
            NAVLOC_DATA_DIR=str(settings.data_dir),
            NAVLOC_LOG_LEVEL="warning",
            PYTHONPATH=str(REPO_ROOT),
        )
        self.log = log_path.open("ab")
        self.proc = subprocess.Popen(
            [*SERVE, "--port", str(self.port)],
            env=env,
            cwd=REPO_ROOT,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )

    def wait_ready(self, timeout_s: float = 90.0) -> None:
        import requests

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}")
            try:
                if requests.get(f"{self.url}/v1/health", timeout=2).status_code == 200:
                    return
            except requests.ConnectionError:
                pass
            time.sleep(0.2)
        raise TimeoutError("server did not answer /v1/health")

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.log.close()


# -- phases ---------------------------------------------------------------------------------


@dataclass
class Samples:
    """Every response time (ms) and failure of one phase, per request kind."""

    ms: dict[str, list[float]] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    def record(self, name: str, response_time: float, exception: Any, **_: Any) -> None:
        self.ms.setdefault(name, []).append(float(response_time))
        if exception is not None:
            self.failures[name] = self.failures.get(name, 0) + 1
            if len(self.errors) < 20:
                self.errors.append(f"{name}: {exception!r}")


def run_window(
    host: str,
    users: dict[type[FastHttpUser], int],
    duration_s: float,
    samples: Samples,
    idle: bool,
) -> None:
    """Run `users` (class -> count) for `duration_s`, adding each response to `samples`."""
    saved = {cls: (cls.fixed_count, cls.wait_time) for cls in users}
    for cls, count in users.items():
        cls.fixed_count = count
        if idle:
            # Alone on the server: one request after another, a short think time between.
            cls.wait_time = constant(IDLE_WAIT_S)  # type: ignore[method-assign]
    try:
        # stop_timeout: a stopping phone finishes the drive it is uploading.
        env = Environment(user_classes=list(users), host=host, stop_timeout=120)
        env.events.request.add_listener(samples.record)
        runner = env.create_local_runner()
        total = sum(users.values())
        runner.start(user_count=total, spawn_rate=total)
        gevent.sleep(duration_s)
        runner.stop()
        runner.quit()
        samples.errors += [f"exception: {e['msg']}" for e in runner.exceptions.values()]
    finally:
        for cls, (count, wait) in saved.items():
            cls.fixed_count, cls.wait_time = count, wait  # type: ignore[method-assign]


def percentile_ms(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 1)


# -- jobs -----------------------------------------------------------------------------------


def check_jobs(settings: Settings, fleet_id: str, finished: list[str]) -> dict[str, Any]:
    """Each finished drive (the phone got its last 204 and read it back) has exactly one
    annotate.drive job, and so has every drive the server holds as uploaded."""
    engine = make_engine(settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        per_drive = dict(
            session.execute(
                select(Job.drive_id, func.count())
                .where(Job.fleet_id == fleet_id, Job.kind == ANNOTATE_DRIVE)
                .group_by(Job.drive_id)
            ).all()
        )
        uploaded = set(
            session.scalars(
                select(Drive.id).where(Drive.fleet_id == fleet_id, Drive.state == "uploaded")
            ).all()
        )
        drives = session.scalar(select(func.count()).where(Drive.fleet_id == fleet_id))
    engine.dispose()
    expected = set(finished) | uploaded
    return {
        "drives": drives,
        "finished_uploads": len(set(finished)),
        "drives_uploaded_server_side": len(uploaded),
        "annotate_jobs": sum(per_drive.values()),
        "lost_jobs": sum(1 for d in expected if per_drive.get(d, 0) == 0),
        "duplicated_jobs": sum(1 for d in expected if per_drive.get(d, 0) > 1),
        # A job for a drive the phone never finished would be a job from nothing.
        "jobs_without_finished_upload": sum(1 for d in per_drive if d not in expected),
    }


# -- the run ---------------------------------------------------------------------------------


def summarize(idle: Samples, loaded: Samples) -> dict[str, dict[str, Any]]:
    kinds: dict[str, dict[str, Any]] = {}
    for name in sorted(set(idle.ms) | set(loaded.ms)):
        row: dict[str, Any] = {}
        for phase, samples in (("idle", idle), ("loaded", loaded)):
            values = samples.ms.get(name, [])
            row[f"p50_{phase}_ms"] = percentile_ms(values, 50) if values else None
            row[f"p99_{phase}_ms"] = percentile_ms(values, 99) if values else None
            row[f"requests_{phase}"] = len(values)
        row["failures"] = idle.failures.get(name, 0) + loaded.failures.get(name, 0)
        if row["p99_idle_ms"] and row["p99_loaded_ms"] is not None:
            row["p99_loaded_over_idle"] = round(row["p99_loaded_ms"] / row["p99_idle_ms"], 2)
        kinds[name] = row
    return kinds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--phones", type=int, default=PHONES)
    parser.add_argument("--rounds", type=int, default=3, help="idle, loaded, idle, loaded, ...")
    parser.add_argument("--idle-s", type=float, default=6.0, help="per user kind and round")
    parser.add_argument("--loaded-s", type=float, default=30.0, help="per round")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--keep", type=Path, help="run in this directory and keep it")
    args = parser.parse_args()
    import requests

    started = time.monotonic()
    work = args.keep or Path(tempfile.mkdtemp(prefix="navloc-load-"))
    work.mkdir(parents=True, exist_ok=True)
    settings = Settings(data_dir=work / "var", database_url="", storage_url="")
    SHARED.recordings = make_recordings(work, VARIANTS)
    boot = bootstrap(settings, args.phones)
    SHARED.device_keys = boot.keys["device"]
    SHARED.app_keys = boot.keys["app"]
    SHARED.driver_keys = boot.keys["driver"]
    SHARED.admin_keys = boot.keys["admin"][1:]
    loaded_users = {Phone: args.phones, DriveApp: APPS, Driver: DRIVERS, Admin: ADMINS}
    idle, loaded = Samples(), Samples()
    server = Server(settings, work / "server.log")
    try:
        server.wait_ready()
        area = requests.post(
            f"{server.url}/v1/areas",
            json={
                "name": "load",
                "bounds": {"min_lat": 44.3, "min_lon": 25.9, "max_lat": 44.6, "max_lon": 26.3},
            },
            headers=_auth(boot.keys["admin"][0]),
            timeout=30,
        )
        area.raise_for_status()
        SHARED.area_id = area.json()["id"]
        # Idle and loaded windows alternate, so whatever else the machine runs meanwhile
        # weighs on both alike.
        for round_ in range(args.rounds):
            for cls in USER_KINDS:
                print(f"round {round_}: idle, one {cls.__name__}", flush=True)
                run_window(server.url, {cls: 1}, args.idle_s, idle, idle=True)
            print(f"round {round_}: loaded, {loaded_users}", flush=True)
            run_window(server.url, loaded_users, args.loaded_s, loaded, idle=False)
    finally:
        server.stop()
    jobs = check_jobs(settings, boot.fleet_id, SHARED.finished_drives)

    kinds = summarize(idle, loaded)
    get_ratios = [
        k["p99_loaded_over_idle"]
        for name, k in kinds.items()
        if name.startswith("GET ") and "p99_loaded_over_idle" in k
    ]
    failures = sum(k["failures"] for k in kinds.values())
    exceptions = [e for e in idle.errors + loaded.errors if e.startswith("exception")]
    result = {
        "phones": args.phones,
        "users_loaded": {cls.__name__: n for cls, n in loaded_users.items()},
        "rounds": args.rounds,
        "idle_s_per_kind_and_round": args.idle_s,
        "loaded_s_per_round": args.loaded_s,
        "errors": failures + len(exceptions),
        "error_messages": (idle.errors + loaded.errors)[:20],
        "lost_jobs": jobs["lost_jobs"],
        "duplicated_jobs": jobs["duplicated_jobs"],
        "jobs": jobs,
        "max_get_p99_loaded_over_idle": max(get_ratios) if get_ratios else None,
        "goal_met": bool(
            get_ratios
            and max(get_ratios) <= 2.0
            and failures + len(exceptions) == 0
            and jobs["lost_jobs"] == 0
            and jobs["duplicated_jobs"] == 0
        ),
        "localize": "not measured: no neutral builder of a served area was committed",
        "kinds": kinds,
        "wall_s": round(time.monotonic() - started, 1),
        "cpus": os.cpu_count(),
        "load_average_at_end": [round(x, 1) for x in os.getloadavg()],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "kinds"}, indent=2))
    for name, k in kinds.items():
        print(
            f"{name:32s} idle p50/p99 {k['p50_idle_ms']}/{k['p99_idle_ms']} ms  "
            f"loaded {k['p50_loaded_ms']}/{k['p99_loaded_ms']} ms  "
            f"n={k['requests_idle']}/{k['requests_loaded']}"
        )


if __name__ == "__main__":
    main()
