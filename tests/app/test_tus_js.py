"""The real tus-js-client (Node) against the real server: a chunked upload, then a resume after
the node process was killed mid-PATCH.

tests/js holds the client (package.json + package-lock.json) and tests/js/upload.mjs, which
prints one JSON line per event. The test runs `npm ci` there when node_modules is missing.
"""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse
from urllib.request import url2pathname

import httpx
import pytest

from app.config import Settings
from app.storage import blob_key
from ml.sim.synthetic_video import write_test_video
from tests.conftest import FleetKeys, drive_body

pytestmark = pytest.mark.slow

JS_DIR = Path(__file__).resolve().parents[1] / "js"
UPLOAD_SCRIPT = JS_DIR / "upload.mjs"
GPX_FILE = Path(__file__).resolve().parents[1] / "data" / "gps" / "gpx11_garmin_ext.gpx"
CHUNK_BYTES = 64 * 1024
NODE_TIMEOUT_S = 120
Event = dict[str, Any]


@pytest.fixture(scope="module")
def node() -> str:
    """The node binary, with tus-js-client installed from the lock file."""
    node_bin, npm_bin = shutil.which("node"), shutil.which("npm")
    if node_bin is None or npm_bin is None:
        pytest.skip("node and npm are not installed")
    if not (JS_DIR / "node_modules" / "tus-js-client").is_dir():
        subprocess.run(
            [npm_bin, "ci", "--no-audit", "--no-fund"],
            cwd=JS_DIR,
            check=True,
            timeout=600,
            stdin=subprocess.DEVNULL,
        )
    return node_bin


def sha256_hex(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def node_args(
    node: str,
    *,
    path: Path,
    key: str,
    endpoint: str | None = None,
    upload_url: str | None = None,
    meta: dict[str, str] | None = None,
    stall_at: int | None = None,
) -> list[str]:
    args = [node, str(UPLOAD_SCRIPT), "--file", str(path), "--key", key]
    args += ["--chunk-size", str(CHUNK_BYTES)]
    if endpoint is not None:
        args += ["--endpoint", endpoint]
    if upload_url is not None:
        args += ["--upload-url", upload_url]
    for name, value in (meta or {}).items():
        args += ["--meta", f"{name}={value}"]
    if stall_at is not None:
        args += ["--stall-at", str(stall_at)]
    return args


def run_node(args: list[str]) -> list[Event]:
    """Run upload.mjs to the end; its JSON lines, asserting it succeeded."""
    done = subprocess.run(
        args, cwd=JS_DIR, capture_output=True, text=True, timeout=NODE_TIMEOUT_S, check=False
    )
    events = [json.loads(line) for line in done.stdout.splitlines() if line.strip()]
    assert done.returncode == 0, (done.returncode, events[-3:], done.stderr[-2000:])
    assert events and events[-1]["event"] == "success", events[-3:]
    return events


@pytest.fixture
def started() -> Iterator[list[subprocess.Popen[str]]]:
    """Processes a test starts; killed at the end whatever happened."""
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def video_file(tmp_path: Path, seed: int) -> Path:
    """A real H.264 MP4 of a few hundred KB: many 64 KiB PATCHes."""
    path = write_test_video(
        tmp_path / "drive.mp4", width_px=640, height_px=360, duration_s=10.0, seed=seed
    )
    assert 200_000 < path.stat().st_size < 2_000_000
    return path


def new_drive(http: httpx.Client, fleet: FleetKeys) -> str:
    resp = http.post("/v1/drives", json=drive_body(), headers=fleet.headers("device"))
    assert resp.status_code == 201, resp.text
    drive_id: str = resp.json()["id"]
    return drive_id


def file_meta(drive_id: str, kind: str, path: Path) -> dict[str, str]:
    return {"drive_id": drive_id, "kind": kind, "filename": path.name, "sha256": sha256_hex(path)}


def upload_id_of(url: str) -> str:
    return urlparse(url).path.rstrip("/").rsplit("/", 1)[-1]


def blob_path(settings: Settings, sha256: str) -> Path:
    root = Path(url2pathname(urlparse(settings.resolved_storage_url).path))
    return root / blob_key(sha256)


def test_tus_js_client_uploads_video_and_gps(
    node: str,
    base_url: str,
    settings: Settings,
    fleet: FleetKeys,
    http: httpx.Client,
    tmp_path: Path,
) -> None:
    video = video_file(tmp_path, seed=21)
    size = video.stat().st_size
    drive_id = new_drive(http, fleet)
    endpoint = f"{base_url}/v1/uploads"

    events = run_node(
        node_args(
            node,
            path=video,
            key=fleet.device,
            endpoint=endpoint,
            meta=file_meta(drive_id, "video", video),
        )
    )
    progress = [e for e in events if e["event"] == "progress"]
    assert len(progress) == -(-size // CHUNK_BYTES)  # one PATCH per 64 KiB chunk
    assert [e["accepted"] for e in progress] == sorted({e["accepted"] for e in progress})
    assert progress[-1]["accepted"] == progress[-1]["total"] == size
    url = events[-1]["url"]
    assert url.startswith(endpoint + "/")

    upload = http.get(f"/v1/uploads/{upload_id_of(url)}", headers=fleet.headers()).json()
    assert upload["state"] == "complete"
    assert upload["offset_bytes"] == upload["length_bytes"] == size

    drive = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()
    assert drive["state"] == "uploading"  # a video without embedded GPS: the track is missing
    [file] = drive["files"]
    assert file["kind"] == "video"
    assert file["filename"] == video.name
    assert file["sha256"] == sha256_hex(video)
    assert file["size_bytes"] == size
    assert file["media_type"] == "video/mp4"
    assert file["info"]["codec"] == "h264"
    assert (file["info"]["width_px"], file["info"]["height_px"]) == (640, 360)
    assert blob_path(settings, file["sha256"]).read_bytes() == video.read_bytes()

    # The GPS log, also through tus-js-client, completes the drive.
    run_node(
        node_args(
            node,
            path=GPX_FILE,
            key=fleet.device,
            endpoint=endpoint,
            meta=file_meta(drive_id, "gps", GPX_FILE),
        )
    )
    drive = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()
    assert drive["state"] == "uploaded"
    assert sorted(f["kind"] for f in drive["files"]) == ["gps", "video"]
    assert drive["track"] is not None and drive["track"]["points"] > 0
    assert all(u["state"] == "complete" for u in drive["uploads"])


def test_tus_js_client_resumes_after_the_process_is_killed(
    node: str,
    base_url: str,
    settings: Settings,
    fleet: FleetKeys,
    http: httpx.Client,
    tmp_path: Path,
    started: list[subprocess.Popen[str]],
) -> None:
    video = video_file(tmp_path, seed=22)
    size = video.stat().st_size
    sha256 = sha256_hex(video)
    drive_id = new_drive(http, fleet)
    # Mid-chunk past 40%: the first run acks chunks past 30%, then hangs inside a PATCH body.
    stall_at = (size * 2 // 5 // CHUNK_BYTES) * CHUNK_BYTES + CHUNK_BYTES // 3

    first = subprocess.Popen(
        node_args(
            node,
            path=video,
            key=fleet.device,
            endpoint=f"{base_url}/v1/uploads",
            meta=file_meta(drive_id, "video", video),
            stall_at=stall_at,
        ),
        cwd=JS_DIR,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    started.append(first)
    assert first.stdout is not None
    watchdog = threading.Timer(NODE_TIMEOUT_S, first.kill)  # a hung node ends the read below
    watchdog.start()
    events: list[Event] = []
    try:
        for line in first.stdout:
            event: Event = json.loads(line)
            events.append(event)
            assert event["event"] not in {"error", "success"}, events
            if event["event"] == "stalled":
                break
        else:
            pytest.fail(f"upload.mjs ended before it stalled: {events}")
    finally:
        watchdog.cancel()
    progress = [e for e in events if e["event"] == "progress"]
    assert progress and progress[-1]["accepted"] > 0.3 * size  # progress past 30% was seen
    first.send_signal(signal.SIGKILL)  # like the OS killing the app, mid-PATCH
    assert first.wait(timeout=30) == -signal.SIGKILL
    acked = progress[-1]["accepted"]
    [url] = [e["url"] for e in events if e["event"] == "url"]

    # A second process resumes from the stored URL alone (no endpoint, no metadata).
    resumed = run_node(node_args(node, path=video, key=fleet.device, upload_url=url))
    progress2 = [e for e in resumed if e["event"] == "progress"]
    resumed_from = progress2[0]["accepted"] - progress2[0]["chunk_bytes"]
    # It went on from the server's offset: at least the acked bytes, at most the stalled ones,
    # and never from the start again.
    assert acked <= resumed_from <= stall_at
    assert progress2[-1]["accepted"] == size
    assert resumed[-1]["url"] == url

    upload = http.get(f"/v1/uploads/{upload_id_of(url)}", headers=fleet.headers()).json()
    assert upload["state"] == "complete"
    assert upload["offset_bytes"] == upload["length_bytes"] == size
    assert upload["sha256"] == sha256

    head = http.head(
        f"/v1/uploads/{upload_id_of(url)}", headers={**fleet.headers(), "Tus-Resumable": "1.0.0"}
    )
    assert head.status_code == 200
    assert head.headers["Upload-Offset"] == str(size)

    drive = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers()).json()
    assert [(f["kind"], f["sha256"], f["size_bytes"]) for f in drive["files"]] == [
        ("video", sha256, size)
    ]
    assert [u["state"] for u in drive["uploads"]] == ["complete"]
    assert blob_path(settings, sha256).read_bytes() == video.read_bytes()
    assert os.path.getsize(blob_path(settings, sha256)) == size
