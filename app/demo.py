"""`make demo`: the whole pipeline on the embedded default, as phones and a driver would use it.

Simulates phone drives in the drive world, starts the server (SQLite, local blobs, filesystem
broker) on a real port with one job worker, bootstraps a fleet and its keys, uploads each
drive with tus in small chunks, waits for the annotation jobs and prints what the server made
of each drive beside the world's ground truth (the true video-GPS clock offset). An admin
area covers the town first, so each annotated drive chains a `map.build`: the demo waits for
the area's active map, prints it and asks it for a route. Then it closes the loop
(app/demo_loop.py): the admin retrains a localizer and a navigator through the API on all
drives but the last, the worker evaluates them, the admin promotes them, and the last drive,
which the nets never saw, is driven through /v1/localize and /v1/navigate as a phone would;
var/demo/report/report.html shows the answers against the truth.
"""

import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
from rich.console import Console
from rich.progress import Progress, TaskID
from rich.table import Table

from app import demo_loop
from app.auth import create_key, get_or_create_fleet
from app.client import api, create_drive, get_drive, upload_file
from app.config import Settings
from app.db import make_engine, make_sessionmaker, migrate, session_scope
from app.main import create_app
from app.models import Role
from app.server import serve_in_thread
from ml.geo import LocalFrame
from ml.gps import parse_gps
from ml.sim.world import WorldConfig, simulate_world

CHUNK_BYTES = 256 * 1024  # small on purpose: many PATCHes, as over a mobile link
DEMO_DRIVES = 4  # three to learn from, the last one held out: the phone that asks for guidance
DEMO_MINUTES = 3.0  # long enough for a map with a few roads and turns
DEMO_NODE_RADIUS_M = 15.0  # the junction plus the GPS error (bench/map_world.py)


@dataclass
class DemoDrive:
    name: str
    camera: dict[str, Any]
    started_at: datetime
    files: list[tuple[str, Path]] = field(default_factory=list)
    true_offset_s: float | None = None
    truth_dir: Path | None = None


def _simulated_drives(work: Path, console: Console) -> list[DemoDrive]:
    """Phone drives from the drive world: what a phone uploads, with the truth kept apart."""
    config = WorldConfig(drives=DEMO_DRIVES, minutes=DEMO_MINUTES, seed=0, plan_simulations=200)
    with Progress(console=console) as progress:
        task = progress.add_task("simulating drives (SUMO + camera)", total=None)

        def on_progress(drive: int, done: int, total: int) -> None:
            progress.update(task, completed=drive * total + done, total=config.drives * total)

        simulate_world(config, work, on_progress=on_progress)
    drives = []
    for folder in sorted((work / "uploads").iterdir()):
        meta = json.loads((folder / "metadata.json").read_text())
        truth = json.loads((work / "truth" / folder.name / "truth.json").read_text())
        drives.append(
            DemoDrive(
                name=f"{folder.name} ({meta['gps_format']})",
                camera=meta["camera"],
                started_at=datetime.fromisoformat(meta["started_at"]),
                files=[("video", folder / meta["video_file"]), ("gps", folder / meta["gps_file"])],
                true_offset_s=float(truth["true_clock_offset_s"]),
                truth_dir=work / "truth" / folder.name,
            )
        )
    return drives


def _bootstrap_keys(settings: Settings) -> dict[Role, str]:
    engine = make_engine(settings.resolved_database_url)
    keys: dict[Role, str] = {}
    with session_scope(make_sessionmaker(engine)) as session:
        fleet = get_or_create_fleet(session, "demo")
        for role in (Role.admin, Role.device, Role.driver):
            keys[role] = create_key(session, fleet, role, f"demo {role.value}")[1]
    engine.dispose()
    return keys


def run_demo(data_dir: Path, console: Console) -> None:
    shutil.rmtree(data_dir, ignore_errors=True)
    work = data_dir / "phone"
    work.mkdir(parents=True)
    settings = Settings(data_dir=data_dir, database_url="", storage_url="")
    migrate(settings)
    keys = _bootstrap_keys(settings)
    drives = _simulated_drives(work, console)
    console.print(f"[bold]navloc demo[/]: {len(drives)} drives, data in {data_dir}")
    results: list[tuple[DemoDrive, dict[str, Any]]] = []
    with (
        serve_in_thread(create_app(settings)) as base_url,
        _worker(data_dir),
        Progress(console=console) as progress,
    ):
        console.print(f"server on {base_url} (SQLite + local blobs) and one job worker")
        # The drive world shows nobody: the admin turns face and plate blurring off (an
        # audited action), which would otherwise cost ~0.15 s of CPU per stored frame.
        api(base_url, keys[Role.admin], "PATCH", "/v1/fleet/settings", json={"blur_frames": False})
        area = api(base_url, keys[Role.admin], "POST", "/v1/areas", json=_area_body(drives))
        nodes = _town_nodes(work / "truth" / "town" / "nodes.geojson")
        api(base_url, keys[Role.admin], "PUT", f"/v1/areas/{area['id']}/nodes", json=nodes)
        console.print(f"area {area['name']!r} with the town's {len(nodes['nodes'])} intersections")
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
        mapping = progress.add_task("building the map (map.build jobs)", total=None)
        version = _wait_map(base_url, keys[Role.admin], area["id"])
        progress.update(mapping, total=1, completed=1)
        _print_annotations(console, base_url, keys[Role.device], results, data_dir)
        _print_map(console, base_url, keys, area["id"], version, data_dir)
        _close_the_loop(console, base_url, keys, area["id"], version, results, data_dir)


def _close_the_loop(
    console: Console,
    base_url: str,
    keys: dict[Role, str],
    area_id: str,
    version: dict[str, Any],
    results: list[tuple[DemoDrive, dict[str, Any]]],
    data_dir: Path,
) -> None:
    """Retrain through the API on all drives but the last, promote, then drive the last one
    through /v1/localize and /v1/navigate and write the report (app/demo_loop.py)."""
    learn = [read["id"] for _, read in results[:-1] if read["state"] == "annotated"]
    held_out, _ = results[-1]
    console.print(f"training a localizer and a navigator on {len(learn)} drives (API: /train)")
    models = demo_loop.train_and_promote(base_url, keys[Role.admin], area_id, learn, console)
    for model in models:
        console.print(
            f"promoted {model['kind']} {model['config_name']} v{model['version']} "
            f"(map v{model['map_version']}): {model.get('headline') or ''}"
        )
    doc = api(
        base_url,
        keys[Role.driver],
        "GET",
        f"/v1/areas/{area_id}/maps/{version['version']}/map.json",
    )
    assert held_out.truth_dir is not None
    video = next(path for kind, path in held_out.files if kind == "video")
    truth = demo_loop.Truth.read(held_out.truth_dir / "poses.csv")
    log = demo_loop.drive_held_out(base_url, keys[Role.driver], area_id, video, truth, doc, console)
    report, figures = demo_loop.write_report(log, models, data_dir / "report")
    console.print(
        f"[bold]held-out drive {held_out.name}[/]: {figures['frames']} frames sent, "
        f"localized {figures['response']:.0%}, position error mean {figures['pos_mean_m']} m / "
        f"median {figures['pos_median_m']} m, heading median {figures['heading_median_deg']} deg; "
        f"{figures['navigate_calls']} /v1/navigate answers, 7 s ADE {figures['ade_m']} m "
        f"(in the car frame {figures['ade_car_frame_m']} m), FDE {figures['fde_m']} m; "
        f"report {report}"
    )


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


def _download(base_url: str, key: str, path: str, dest: Path) -> Path | None:
    """GET one file from the API into `dest`, as a user would (the blobs may be on S3);
    None when the API has no such file."""
    resp = httpx.get(f"{base_url}{path}", headers={"Authorization": f"Bearer {key}"}, timeout=60)
    if resp.status_code == 404:
        return None
    resp.raise_for_status()
    dest.write_bytes(resp.content)
    return dest


def _print_annotations(
    console: Console,
    base_url: str,
    key: str,
    results: list[tuple[DemoDrive, dict[str, Any]]],
    data_dir: Path,
) -> None:
    table = Table(title="automatic annotation (annotate.drive jobs)")
    columns = ("drive", "state", "frames", "labelled / 7 s future", "clock offset", "true", "plot")
    for column in columns:
        table.add_column(column)
    plots = data_dir / "plots"
    plots.mkdir(exist_ok=True)
    for drive, read in results:
        ann = read.get("annotation") or {}
        plot = ""
        if "job_id" in ann and "error" not in ann:
            path = f"/v1/drives/{read['id']}/annotation/annotation.png"
            dest = _download(base_url, key, path, plots / f"{read['id']}.png")
            plot = str(dest) if dest is not None else ""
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
            f"{drive.true_offset_s:+.2f} s" if drive.true_offset_s is not None else "-",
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


def _area_body(drives: list[DemoDrive]) -> dict[str, Any]:
    """The admin's area: the box around what the phones will upload, with a margin."""
    lats, lons = [], []
    for drive in drives:
        for kind, path in drive.files:
            if kind == "gps":
                track = parse_gps(path.read_bytes())
                lats += [float(track.lat_deg.min()), float(track.lat_deg.max())]
                lons += [float(track.lon_deg.min()), float(track.lon_deg.max())]
    margin = 0.002
    bounds = {
        "min_lat": min(lats) - margin,
        "min_lon": min(lons) - margin,
        "max_lat": max(lats) + margin,
        "max_lon": max(lons) + margin,
    }
    return {"name": "demo town", "bounds": bounds}


def _town_nodes(path: Path) -> dict[str, Any]:
    """The admin's input in the paper: each intersection's centre and a radius. A few minutes
    of driving cross too few roads for proposals, so the demo gives the town's junctions (as
    an admin would from OpenStreetMap); GET .../node-proposals shows what the tracks suggest."""
    features = json.loads(path.read_text())["features"]
    return {
        "nodes": [
            {
                "node_id": re.sub(r"[^A-Za-z0-9_.-]", "_", f"j{f['properties']['node']}")[:64],
                "lat": f["geometry"]["coordinates"][1],
                "lon": f["geometry"]["coordinates"][0],
                "radius_m": DEMO_NODE_RADIUS_M,
            }
            for f in features
        ]
    }


def _wait_map(base_url: str, key: str, area_id: str, timeout_s: float = 300) -> dict[str, Any]:
    """The active version once no map.build is waiting or running any more."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        jobs = api(base_url, key, "GET", "/v1/jobs", params={"kind": "map.build"})["items"]
        if jobs and all(j["status"] not in ("queued", "running") for j in jobs):
            versions = api(base_url, key, "GET", f"/v1/areas/{area_id}/maps")
            active = [v for v in versions if v["active"]]
            if active:
                return dict(active[0])
            errors = "; ".join(str(j["error"]) for j in jobs if j["error"])
            raise RuntimeError(f"no map was built: {errors}")
        time.sleep(1.0)
    raise RuntimeError(f"no map within {timeout_s:.0f} s")


def _print_map(
    console: Console,
    base_url: str,
    keys: dict[Role, str],
    area_id: str,
    version: dict[str, Any],
    data_dir: Path,
) -> None:
    stats = version["stats"]
    path = f"/v1/areas/{area_id}/maps/{version['version']}/map.png"
    plot = _download(base_url, keys[Role.driver], path, data_dir / "plots" / "map.png")
    console.print(
        f"[bold]map version {version['version']}[/] ({version['node_source']} nodes): "
        f"{stats['nodes']} nodes, {stats['roads']} roads, {stats['turns']} turns, "
        f"{stats['road_km']:.2f} km of road from {stats['track_km']:.2f} km of GPS; "
        f"joins: gap <= {stats['join_max_gap_m']:.3f} m, kink <= "
        f"{stats['join_max_kink_deg']:.2f} deg; plot {plot}"
    )
    refined = stats.get("refined_labels") or {}
    console.print(
        f"labels refined against the map: {refined.get('drives', 0)} drives, "
        f"{refined.get('frames_refined', 0)} of {refined.get('frames', 0)} labelled frames moved "
        f"by {refined.get('shift_rms_m', 0.0):.2f} m RMS (each drive's slow GPS error)"
    )
    sources = [
        api(base_url, keys[Role.device], "GET", f"/v1/drives/{d}/annotation")["labels_source"]
        for d in version["drive_ids"]
    ]
    console.print(
        f"GET /v1/drives/{{id}}/labels serves the map-refined labels of "
        f"{sources.count('map')} of {len(sources)} drives"
    )
    doc = api(
        base_url,
        keys[Role.driver],
        "GET",
        f"/v1/areas/{area_id}/maps/{version['version']}/map.json",
    )
    route = _demo_route(base_url, keys[Role.driver], area_id, doc)
    console.print(route)


def _demo_route(base_url: str, key: str, area_id: str, doc: dict[str, Any]) -> str:
    """Ask for a route from the middle of the longest road to the node farthest along."""
    roads = [s for s in doc["segments"] if s["kind"] == "road"]
    if not roads:
        return "no road to route on"
    road = max(roads, key=lambda s: s["length_m"])
    mid = len(road["x_m"]) // 2
    x0, y0, x1, y1 = road["x_m"][mid], road["y_m"][mid], road["x_m"][mid + 1], road["y_m"][mid + 1]
    heading = (math.degrees(math.atan2(x1 - x0, y1 - y0)) + 360.0) % 360.0
    frame = LocalFrame(doc["frame"]["origin_lat_deg"], doc["frame"]["origin_lon_deg"])
    lat, lon = frame.to_wgs84(x0, y0)
    # A destination an admin named: the build's waypoints (ids w<k>) are no place to go to.
    places = [n for n in doc["nodes"] if not str(n["id"]).startswith("w")]
    for node in sorted(places, key=lambda n: -math.hypot(n["x_m"] - x0, n["y_m"] - y0)):
        resp = httpx.get(
            f"{base_url}/v1/areas/{area_id}/route",
            params={"from": f"{float(lat)},{float(lon)}", "heading": heading, "to": node["id"]},
            headers={"Authorization": f"Bearer {key}"},
            timeout=60,
        )
        if resp.status_code == 200:
            body = resp.json()
            steps = ", ".join(
                f"{i['maneuver']} at {i['node_id']} in {i['dist_m']:.0f} m"
                for i in body["instructions"]
            )
            return f"route to {node['id']}: {body['length_m']:.0f} m; {steps or 'straight on'}"
    return "no node reachable from the longest road"
