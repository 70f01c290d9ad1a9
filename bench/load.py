"""Load benchmark (issue 19 part 5): phones uploading drives, apps polling drives, drivers
reading areas and models, an admin listing jobs and keys, against the real server.

    python bench/load.py            # ~4 minutes on 2 cores; writes bench/results/load.json
    make load                       # the same (LOAD_ARGS=... passes options)

The server is `python -m app.cli serve --no-with-worker` (uvicorn, one process) on a free
loopback port with a SQLite file database, local blobs and the embedded (filesystem) job
broker. The clients are a locust profile run headless through locust's library API (gevent
users in this process), each phone and each app with its own key, as in a fleet:
- Phone (device key): creates a drive, uploads a real H.264 MP4 (ml.sim.synthetic_video, 20 s
  320x180, ~0.5 MB) and a GPX track of a synthetic drive (ml.sim.synthetic + phone_gps) with
  tus in 256 KiB chunks paced like a 4 Mbit/s uplink, reads the drive back; the next drive
  20-40 s later. Phones start within 20 s of each other.
- DriveApp (device key): the drive list and one drive, every 2-4 s.
- Driver (driver key): the areas, one area and the models, every 2-4 s.
- Admin: the jobs, one job and the keys, every 2-4 s.
- Localizer (driver key): a driver's phone guided by its camera, POST /v1/localize with one
  session, 2 frames/s, on the served world of ml.sim.served (registered by app.served as an
  area with its active map and models). The world is built once under --served-dir (the one
  bench/serve.py builds; a few minutes the first time), --no-localize leaves it out.

Idle: each user kind alone, one user, requests 0.1 s apart, one kind after the other.
Loaded: PHONES phones + 2 apps + 2 drivers + 1 admin + 2 localizers at once. Idle and loaded
windows alternate for --rounds rounds, so what else the machine runs weighs on both alike;
p50/p99 per request kind over all windows of a phase. Then the jobs table: each drive whose
upload finished got exactly one annotate.drive job (lost: none; duplicated: more than one).
The server's own CPU, its sandbox children's and the clients' are recorded per phase.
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
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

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
from app.served import register_served
from app.server import free_port
from ml.data.frames import FrameStore
from ml.sim.phone_gps import write_gpx
from ml.sim.served import Served, built_served, served_world
from ml.sim.synthetic import synthetic_motion, synthetic_track
from ml.sim.synthetic_video import write_test_video

REPO_ROOT = Path(__file__).resolve().parents[1]
RESULTS = REPO_ROOT / "bench" / "results" / "load.json"

PHONES = 20
APPS, DRIVERS, ADMINS = 2, 2, 1
LOCALIZERS = 2  # drivers' phones guided through /v1/localize
LOCALIZE_FPS = 2.0  # each: a frame every 0.5 s, with a session (smoothed over its frames)
LOCALIZE_FRAMES = 40  # distinct frames of the served world each localizer cycles through
SERVED_DIR = REPO_ROOT / "var" / "bench" / "served"  # bench/serve.py's served world, reused
CHUNK_BYTES = 256 * 1024  # the chunk `make demo`'s phones send
# A phone's uplink: one 256 KiB chunk per PACE_S is ~4 Mbit/s, a good mobile connection.
PACE_S = 0.5
VIDEO_S = 20.0
VARIANTS = 3
IDLE_WAIT_S = 0.1
PHONE_START_SPREAD_S = 20.0  # distinct drive recordings the phones cycle through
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
    localize_keys: list[str] = field(default_factory=list)
    served_area_id: str = ""
    frames: list[bytes] = field(default_factory=list)  # JPEG, as a phone sends them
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
    # A phone uploads after each trip; short trips back to back: with 20 phones a new drive
    # every ~1.5 s in all (a real fleet's phones upload minutes of video, rarely).
    wait_time = between(20.0, 40.0)
    # Phones are not synchronized: each starts its first drive within this many seconds.
    start_spread_s: ClassVar[float] = PHONE_START_SPREAD_S

    def on_start(self) -> None:
        self.key = _take(SHARED.device_keys)
        gevent.sleep(random.uniform(0.0, self.start_spread_s))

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
    wait_time = between(2.0, 4.0)  # an app's refresh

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
    wait_time = between(2.0, 4.0)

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
    wait_time = between(2.0, 4.0)  # a dashboard's refresh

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


def multipart(fields: dict[str, str], name: str, filename: str, data: bytes) -> tuple[bytes, str]:
    """A multipart/form-data body (locust's FastHttpSession sends bytes, not `files=`)."""
    boundary = uuid.uuid4().hex
    parts = [
        f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
        for k, v in fields.items()
    ]
    parts.append(
        f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; '
        f'filename="{filename}"\r\nContent-Type: image/jpeg\r\n\r\n'.encode()
        + data
        + f"\r\n--{boundary}--\r\n".encode()
    )
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


class Localizer(FastHttpUser):
    """A driver's phone guided by the camera alone: one frame after another, one session."""

    fixed_count = LOCALIZERS
    wait_time = constant(1.0 / LOCALIZE_FPS)

    def on_start(self) -> None:
        self.key = _take(SHARED.localize_keys)
        self.session_id = uuid.uuid4().hex
        self.frame_index = random.randrange(len(SHARED.frames))

    def on_stop(self) -> None:
        SHARED.localize_keys.append(self.key)

    @task
    def localize(self) -> None:
        self.frame_index = (self.frame_index + 1) % len(SHARED.frames)
        body, content_type = multipart(
            {"area_id": SHARED.served_area_id, "session": self.session_id},
            "frame",
            "frame.jpg",
            SHARED.frames[self.frame_index],
        )
        self.client.post(
            "/v1/localize",
            data=body,
            headers={**_auth(self.key), "Content-Type": content_type},
            name="POST /v1/localize",
        )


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
    counts = {
        "device": phones,
        "app": APPS,
        "driver": DRIVERS,
        "localize": LOCALIZERS,
        "admin": ADMINS + 1,
    }
    roles = {
        "device": Role.device,
        "app": Role.device,
        "driver": Role.driver,
        "localize": Role.driver,
        "admin": Role.admin,
    }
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


def served_frames(served: Served, count: int) -> list[bytes]:
    """The first frames of a training drive of the served world (its nets find the dot on
    them), JPEG-encoded as a phone sends them."""
    import cv2

    store = FrameStore(served.seen_frames)
    frames = []
    for i in range(min(count, len(store))):
        rgb, _, _ = store[i]
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError(f"could not encode frame {i} as JPEG")
        frames.append(buf.tobytes())
    return frames


# -- phases ---------------------------------------------------------------------------------


@dataclass
class Samples:
    """Every response time (ms) and failure of one phase, per request kind."""

    ms: dict[str, list[float]] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    server_cpu_s: float = 0.0  # the server process itself
    children_cpu_s: float = 0.0  # its sandbox children (video probes, GPS parses)
    client_cpu_s: float = 0.0  # this process: the locust users

    def record(self, name: str, response_time: float, exception: Any, **_: Any) -> None:
        self.ms.setdefault(name, []).append(float(response_time))
        if exception is not None:
            self.failures[name] = self.failures.get(name, 0) + 1
            if len(self.errors) < 20:
                self.errors.append(f"{name}: {exception!r}")


def process_cpu_s(pid: int) -> tuple[float, float]:
    """CPU seconds of a process itself and of its waited-for children (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    utime, stime, cutime, cstime = (int(x) for x in fields[11:15])
    tick_s = 1.0 / os.sysconf("SC_CLK_TCK")
    return (utime + stime) * tick_s, (cutime + cstime) * tick_s


def run_window(
    server_pid: int,
    host: str,
    users: dict[type[FastHttpUser], int],
    duration_s: float,
    samples: Samples,
    idle: bool,
) -> None:
    """Run `users` (class -> count) for `duration_s`, adding each response to `samples`."""
    saved = {cls: (cls.fixed_count, cls.wait_time) for cls in users}
    Phone.start_spread_s = 0.0 if idle else PHONE_START_SPREAD_S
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
        wall, client_cpu = time.monotonic(), time.process_time()
        server_cpu = process_cpu_s(server_pid)
        total = sum(users.values())
        runner.start(user_count=total, spawn_rate=total)
        gevent.sleep(duration_s)
        runner.stop()
        runner.quit()
        samples.wall_s += time.monotonic() - wall
        server_after = process_cpu_s(server_pid)
        samples.server_cpu_s += server_after[0] - server_cpu[0]
        samples.children_cpu_s += server_after[1] - server_cpu[1]
        samples.client_cpu_s += time.process_time() - client_cpu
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
    parser.add_argument("--idle-s", type=float, default=5.0, help="per user kind and round")
    parser.add_argument("--loaded-s", type=float, default=40.0, help="per round")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--keep", type=Path, help="run in this directory and keep it")
    parser.add_argument(
        "--served-dir",
        type=Path,
        default=SERVED_DIR,
        help="the served world for /v1/localize (ml.sim.served), built there if missing",
    )
    parser.add_argument("--no-localize", action="store_true", help="leave /v1/localize out")
    args = parser.parse_args()
    import requests

    started, load_at_start = time.monotonic(), os.getloadavg()
    work = args.keep or Path(tempfile.mkdtemp(prefix="navloc-load-"))
    work.mkdir(parents=True, exist_ok=True)
    settings = Settings(data_dir=work / "var", database_url="", storage_url="")
    SHARED.recordings = make_recordings(work, VARIANTS)
    boot = bootstrap(settings, args.phones)
    SHARED.device_keys = boot.keys["device"]
    SHARED.app_keys = boot.keys["app"]
    SHARED.driver_keys = boot.keys["driver"]
    SHARED.admin_keys = boot.keys["admin"][1:]
    SHARED.localize_keys = boot.keys["localize"]
    kinds_run: list[type[FastHttpUser]] = list(USER_KINDS)
    loaded_users: dict[type[FastHttpUser], int] = {
        Phone: args.phones,
        DriveApp: APPS,
        Driver: DRIVERS,
        Admin: ADMINS,
    }
    if not args.no_localize:
        if built_served(args.served_dir) is None:
            print(f"building the served world in {args.served_dir} (minutes, once)", flush=True)
        served = served_world(args.served_dir)
        SHARED.served_area_id = register_served(settings, boot.fleet_id, served).area_id
        SHARED.frames = served_frames(served, LOCALIZE_FRAMES)
        kinds_run.append(Localizer)
        loaded_users[Localizer] = LOCALIZERS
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
        if SHARED.frames:
            # The first frame loads the models into the server (seconds): not a latency.
            warm = requests.post(
                f"{server.url}/v1/localize",
                files={"frame": ("frame.jpg", SHARED.frames[0], "image/jpeg")},
                data={"area_id": SHARED.served_area_id},
                headers=_auth(boot.keys["localize"][0]),
                timeout=300,
            )
            warm.raise_for_status()
        # Idle and loaded windows alternate, so whatever else the machine runs meanwhile
        # weighs on both alike.
        for round_ in range(args.rounds):
            for cls in kinds_run:
                print(f"round {round_}: idle, one {cls.__name__}", flush=True)
                run_window(server.proc.pid, server.url, {cls: 1}, args.idle_s, idle, idle=True)
            print(f"round {round_}: loaded, {loaded_users}", flush=True)
            run_window(server.proc.pid, server.url, loaded_users, args.loaded_s, loaded, idle=False)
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
        "loaded_requests_per_s": round(sum(len(v) for v in loaded.ms.values()) / loaded.wall_s, 1)
        if loaded.wall_s
        else None,
        "errors": failures + len(exceptions),
        "error_messages": (idle.errors + loaded.errors)[:20],
        "lost_jobs": jobs["lost_jobs"],
        "duplicated_jobs": jobs["duplicated_jobs"],
        "jobs": jobs,
        "max_get_p99_loaded_over_idle": max(get_ratios) if get_ratios else None,
        "goal": "p99 of every GET loaded <= 2x idle, 0 errors, 0 lost or duplicated jobs",
        "goal_met": bool(
            get_ratios
            and max(get_ratios) <= 2.0
            and failures + len(exceptions) == 0
            and jobs["lost_jobs"] == 0
            and jobs["duplicated_jobs"] == 0
        ),
        "cpu_cores_used": {
            phase: {
                "server": round(smp.server_cpu_s / smp.wall_s, 2),
                "server_children": round(smp.children_cpu_s / smp.wall_s, 2),
                "client": round(smp.client_cpu_s / smp.wall_s, 2),
            }
            for phase, smp in (("idle", idle), ("loaded", loaded))
            if smp.wall_s
        },
        "localize": "not measured (--no-localize)"
        if args.no_localize
        else f"{LOCALIZERS} drivers at {LOCALIZE_FPS:g} frames/s each, one session each, "
        "on the served world (ml.sim.served: seg localizer, onnx backend by default)",
        "kinds": kinds,
        "wall_s": round(time.monotonic() - started, 1),
        "cpus": os.cpu_count(),
        # What else ran on the machine (other processes share its cores with this run).
        "load_average_at_start": [round(x, 1) for x in load_at_start],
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
