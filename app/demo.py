"""`make demo`: the pipeline so far on the embedded default, as a phone would drive it.

Starts the server (SQLite, local blobs) on a real port, bootstraps a fleet and its keys, then
uploads drives with tus in small chunks and prints what the server made of each. Real
recordings from ../shared/data are used when present; otherwise drives are generated.
"""

import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import gpxpy.gpx
from rich.console import Console
from rich.progress import Progress, TaskID
from rich.table import Table

from app.auth import create_key, get_or_create_fleet
from app.client import create_drive, get_drive, upload_file
from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.main import create_app
from app.models import Role
from app.server import serve_in_thread
from ml.video import write_test_video

CHUNK_BYTES = 256 * 1024  # small on purpose: many PATCHes, as over a mobile link


@dataclass
class DemoDrive:
    name: str
    camera: dict[str, Any]
    started_at: datetime
    files: list[tuple[str, Path]] = field(default_factory=list)


def shared_data_dir() -> Path | None:
    env = os.environ.get("NAVLOC_SHARED_DATA")
    path = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"
    return path if path.is_dir() else None


def _synthetic_gpx(path: Path, start: datetime, duration_s: int, seed: int) -> Path:
    """A 1 Hz car track on a gentle curve near Helsinki (the drive world's town)."""
    gpx = gpxpy.gpx.GPX()
    segment = gpxpy.gpx.GPXTrackSegment()
    gpx.tracks.append(gpxpy.gpx.GPXTrack())
    gpx.tracks[0].segments.append(segment)
    lat0, lon0 = 60.1699 + 0.001 * seed, 24.9384
    for t in range(duration_s + 1):
        heading_rad = 0.02 * t + seed
        x_m = 10.0 * t * math.cos(heading_rad)
        y_m = 10.0 * t * math.sin(heading_rad)
        segment.points.append(
            gpxpy.gpx.GPXTrackPoint(
                latitude=lat0 + y_m / 111_320,
                longitude=lon0 + x_m / (111_320 * math.cos(math.radians(lat0))),
                time=start + timedelta(seconds=t),
            )
        )
    path.write_text(gpx.to_xml(version="1.1"))
    return path


def _demo_drives(work: Path) -> list[DemoDrive]:
    phone_camera = {
        "fps": 30,
        "width_px": 320,
        "height_px": 180,
        "hfov_deg": 65,
        "mount_height_m": 1.3,
    }
    drives: list[DemoDrive] = []
    shared = shared_data_dir()
    if shared is not None:
        gopro_camera = {
            "fps": 29.97,
            "width_px": 848,
            "height_px": 480,
            "hfov_deg": 118,
            "mount_height_m": 1.3,
        }
        for name, start in (
            ("gopro_hero7_walk", datetime(2019, 5, 6, 18, 15, 7, tzinfo=UTC)),
            ("gopro_max_heromode_walk", datetime(2019, 11, 18, 23, 45, 14, tzinfo=UTC)),
        ):
            mp4 = shared / "gopro_gpmf_walk" / f"{name}.mp4"
            if mp4.is_file():
                drives.append(
                    DemoDrive(name + " (GPS in GPMF)", gopro_camera, start, [("video", mp4)])
                )
        gpx = shared / "gps_traces_misc" / "gpxpy_around-visnjan-with-car.gpx"
        if gpx.is_file():
            start = datetime(2020, 12, 18, 6, 15, 50, tzinfo=UTC)
            video = write_test_video(work / "visnjan.mp4", duration_s=4.0, seed=1)
            drives.append(
                DemoDrive(
                    "Garmin GPX car drive", phone_camera, start, [("video", video), ("gps", gpx)]
                )
            )
    for seed in range(2):
        start = datetime(2026, 6, 1, 8 + seed, tzinfo=UTC)
        video = write_test_video(work / f"generated_{seed}.mp4", duration_s=4.0, seed=seed)
        gpx = _synthetic_gpx(work / f"generated_{seed}.gpx", start, 60, seed)
        drives.append(
            DemoDrive(
                f"generated drive {seed}", phone_camera, start, [("video", video), ("gps", gpx)]
            )
        )
    return drives


def _bootstrap_keys(settings: Settings) -> dict[Role, str]:
    engine = make_engine(settings.resolved_database_url)
    keys: dict[Role, str] = {}
    with session_scope(make_sessionmaker(engine)) as session:
        fleet = get_or_create_fleet(session, "demo")
        for role in (Role.admin, Role.device):
            keys[role] = create_key(session, fleet, role, f"demo {role.value}")[1]
    engine.dispose()
    return keys


def run_demo(data_dir: Path, console: Console) -> None:
    from app.cli import migrate

    shutil.rmtree(data_dir, ignore_errors=True)
    work = data_dir / "phone"
    work.mkdir(parents=True)
    settings = Settings(data_dir=data_dir, database_url="", storage_url="")
    migrate(settings)
    keys = _bootstrap_keys(settings)
    drives = _demo_drives(work)
    console.print(f"[bold]navloc demo[/]: {len(drives)} drives, data in {data_dir}")
    results: list[tuple[DemoDrive, dict[str, Any]]] = []
    with (
        serve_in_thread(create_app(settings)) as base_url,
        _worker(data_dir),
        Progress(console=console) as progress,
    ):
        console.print(f"server on {base_url} (SQLite + local blobs) and one job worker")
        task = progress.add_task("uploading", total=sum(len(d.files) for d in drives))
        for drive in drives:
            created = create_drive(
                base_url,
                keys[Role.device],
                {
                    "device_id": "demo-phone",
                    "started_at": drive.started_at.isoformat(),
                    "camera": drive.camera,
                    "labels": {"demo": drive.name},
                },
            )
            for kind, path in drive.files:
                upload_file(
                    base_url,
                    keys[Role.device],
                    created["id"],
                    kind,
                    path,
                    chunk_size_bytes=CHUNK_BYTES,
                )
                progress.advance(task)
            results.append((drive, get_drive(base_url, keys[Role.admin], created["id"])))
        _print_results(console, results)
        annotate = progress.add_task("annotating (jobs)", total=len(results))
        results = _wait_annotated(base_url, keys[Role.admin], results, progress, annotate)
    _print_annotations(console, results, data_dir)


@contextmanager
def _worker(data_dir: Path) -> Iterator[None]:
    """One Celery worker on the demo's embedded default, as `navloc serve` starts it."""
    env = {**os.environ, "NAVLOC_DATA_DIR": str(data_dir), "NAVLOC_LOG_LEVEL": "warning"}
    env.pop("NAVLOC_DATABASE_URL", None)
    env.pop("NAVLOC_STORAGE_URL", None)
    env.pop("NAVLOC_BROKER_URL", None)
    log = (data_dir / "worker.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "worker"], env=env, stdout=log, stderr=subprocess.STDOUT
    )
    try:
        yield
    finally:
        proc.terminate()
        proc.wait(timeout=60)
        log.close()


def _wait_annotated(
    base_url: str,
    key: str,
    results: list[tuple[DemoDrive, dict[str, Any]]],
    progress: Progress,
    task: TaskID,
    timeout_s: float = 600,
) -> list[tuple[DemoDrive, dict[str, Any]]]:
    deadline = time.monotonic() + timeout_s
    while True:
        fresh = [(d, get_drive(base_url, key, r["id"])) for d, r in results]
        done = sum(r["state"] in ("annotated", "failed") for _, r in fresh)
        progress.update(task, completed=done)
        if done == len(fresh) or time.monotonic() > deadline:
            return fresh
        time.sleep(1.0)


def _print_annotations(
    console: Console, results: list[tuple[DemoDrive, dict[str, Any]]], data_dir: Path
) -> None:
    table = Table(title="automatic annotation (annotate.drive jobs)")
    for column in ("drive", "state", "frames", "labelled / 7 s future", "clock offset", "plot"):
        table.add_column(column)
    plots = data_dir / "plots"
    plots.mkdir(exist_ok=True)
    for drive, read in results:
        ann = read.get("annotation") or {}
        plot = ""
        if "job_id" in ann and "error" not in ann:
            src = data_dir / "blobs" / "jobs" / ann["job_id"] / "annotation.png"
            if src.is_file():
                dest = plots / f"{read['id']}.png"
                shutil.copyfile(src, dest)
                plot = str(dest)
        offset = (
            f"{ann['clock_offset_s']:+.2f} s "
            + (
                "applied"
                if ann["clock_offset_confident"]
                else "flagged: " + ann["clock_offset_reason"]
            )
            if "clock_offset_s" in ann
            else ann.get("error", "-")
        )
        table.add_row(
            drive.name,
            read["state"],
            str(ann.get("frames", "-")),
            f"{ann.get('frames_labelled', '-')} / {ann.get('frames_future_valid', '-')}",
            offset,
            plot,
        )
    console.print(table)


def _print_results(console: Console, results: list[tuple[DemoDrive, dict[str, Any]]]) -> None:
    table = Table(title="drives after upload")
    for column in ("drive", "state", "files", "video", "GPS track"):
        table.add_column(column)
    for drive, read in results:
        video: dict[str, Any] = next((f["info"] for f in read["files"] if f["kind"] == "video"), {})
        track = read["track"] or {}
        table.add_row(
            drive.name,
            read["state"],
            ", ".join(f"{f['kind']}:{f['filename']}" for f in read["files"]),
            f"{video.get('codec')} {video.get('width_px')}x{video.get('height_px')} "
            f"{video.get('frame_count')} frames",
            f"{track.get('points', 0)} points ({track.get('source', '-')})",
        )
    console.print(table)
