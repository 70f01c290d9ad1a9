"""Issue 19 part 3: many small uploads over a network that keeps dropping, and a server that dies.

Real pieces only: uvicorn on a real port, tuspy as the phone's client, and between them
tests/app/cutproxy.py resetting connections at seeded random offsets of the client->server
byte stream, so cuts land in creation POSTs, HEADs and PATCH bodies alike. The phone app
resumes the way a real one does: after any failure it makes a new tuspy Uploader from the
stored upload URL (tuspy HEADs for the offset); a creation that failed is simply made again,
and the upload the lost answer may have created is left to expire.

Afterwards every upload is complete, every stored blob hashes to its source, and once the
expiry sweep (app/sweep.py) has run nothing is left over: no partial or lock file, no
unfinished upload, no blob that no drive references, no stored file without its row.
"""

import math
import os
import random
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from urllib.parse import urlparse
from urllib.request import url2pathname

import httpx
import pytest
import requests
from sqlalchemy import select, update
from tusclient.client import TusClient
from tusclient.exceptions import TusCommunicationError, TusUploadFailed
from tusclient.uploader.uploader import Uploader

from app.config import Settings
from app.db import make_engine, make_sessionmaker, migrate, session_scope
from app.main import create_app
from app.models import Blob, Drive, DriveFile, Upload, UploadState, utcnow
from app.server import free_port, serve_in_thread
from app.storage import blob_key, sha256_file
from app.sweep import sweep_expired_uploads, sweep_orphan_partials
from app.tus import partial_paths
from ml.sim.synthetic_video import write_test_video
from tests import tus_helpers as tus
from tests.app.cutproxy import CutProxy
from tests.conftest import FleetKeys, drive_body, make_settings, new_fleet

KIB = 1024
MIB = 1024 * KIB
DRIVES = 26  # a video and a GPS log each: 52 uploads
CUTS_PER_FILE_MAX = 4
CHUNK_BYTES = (32 * KIB, 128 * KIB, 512 * KIB)
MAX_ATTEMPTS = 400  # resume attempts per file before the test gives up
REPO_ROOT = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------- the files


def _nmea_sentence(body: str) -> str:
    checksum = 0
    for char in body.encode():
        checksum ^= char
    return f"${body}*{checksum:02X}"


def _walk(points: int, seed: int) -> list[tuple[float, float, float]]:
    """(t_s, lat_deg, lon_deg) of a 1 Hz walk through Helsinki, distinct per seed."""
    rng = random.Random(seed)
    t0_s = 1_780_000_000.0 + seed * 100_000
    lat, lon = 60.17 + rng.uniform(-0.01, 0.01), 24.94 + rng.uniform(-0.01, 0.01)
    out = []
    for i in range(points):
        lat += rng.uniform(-1e-5, 1e-5)
        lon += rng.uniform(-1e-5, 1e-5)
        out.append((t0_s + i, lat, lon))
    return out


def write_gps(path: Path, fmt: str, points: int, seed: int) -> Path:
    walk = _walk(points, seed)
    iso = [datetime.fromtimestamp(t, UTC) for t, _, _ in walk]
    if fmt == "csv":
        text = "t_s,lat,lon\n" + "".join(f"{t:.1f},{la:.7f},{lo:.7f}\n" for t, la, lo in walk)
    elif fmt == "gpx":
        pts = "".join(
            f'<trkpt lat="{la:.7f}" lon="{lo:.7f}"><time>{d.isoformat()}</time></trkpt>\n'
            for (_, la, lo), d in zip(walk, iso, strict=True)
        )
        text = (
            '<?xml version="1.0" encoding="UTF-8"?>\n<gpx version="1.1" creator="test" '
            f'xmlns="http://www.topografix.com/GPX/1/1"><trk><trkseg>\n{pts}</trkseg></trk></gpx>\n'
        )
    else:
        lines = []
        for (_, la, lo), d in zip(walk, iso, strict=True):
            lat_nmea = f"{int(la):02d}{(la % 1) * 60:07.4f}"
            lon_nmea = f"{int(lo):03d}{(lo % 1) * 60:07.4f}"
            body = f"GPRMC,{d:%H%M%S}.00,A,{lat_nmea},N,{lon_nmea},E,1.0,90.0,{d:%d%m%y},,,A"
            lines.append(_nmea_sentence(body))
        text = "\n".join(lines) + "\n"
    path.write_text(text)
    return path


def write_video(path: Path, base: Path, padding_bytes: int, seed: int) -> Path:
    """A real MP4 followed by a `free` box of seeded random bytes (readers skip `free`), so
    each file has its own size and hash."""
    rng = random.Random(seed)
    with path.open("wb") as out:
        out.write(base.read_bytes())
        out.write((8 + padding_bytes).to_bytes(4, "big") + b"free")
        out.write(rng.randbytes(padding_bytes))
    return path


@dataclass
class Source:
    drive_id: str
    kind: str
    path: Path
    sha256: str
    chunk_bytes: int
    checksum: bool

    @property
    def metadata(self) -> dict[str, str]:
        return {
            "drive_id": self.drive_id,
            "kind": self.kind,
            "filename": self.path.name,
            "sha256": self.sha256,
        }


def make_sources(
    tmp_path: Path, http: httpx.Client, keys: FleetKeys, drives: int, seed: int
) -> list[Source]:
    """`drives` drives, each with a video (60 KB .. 2.5 MB) and a GPS log (CSV, GPX or NMEA,
    1 KB .. 500 KB); chunk sizes and tus checksums vary per file."""
    rng = random.Random(seed)
    tmp_path.mkdir(parents=True, exist_ok=True)
    bases = [write_test_video(tmp_path / f"base{i}.mp4", duration_s=1.0, seed=i) for i in range(2)]
    sources = []
    for d in range(drives):
        resp = http.post("/v1/drives", json=drive_body(), headers=keys.headers("device"))
        assert resp.status_code == 201, resp.text
        drive_id = resp.json()["id"]
        padding = int(math.exp(rng.uniform(math.log(4 * KIB), math.log(2.5 * MIB))))
        video = write_video(tmp_path / f"drive{d}.mp4", bases[d % 2], padding, seed * 1000 + d)
        fmt = ("csv", "gpx", "nmea")[d % 3]
        gps = write_gps(tmp_path / f"drive{d}.{fmt}", fmt, rng.randint(20, 4000), seed * 1000 + d)
        for kind, path in (("gps", gps), ("video", video)):
            sources.append(
                Source(
                    drive_id,
                    kind,
                    path,
                    sha256_file(path),
                    rng.choice(CHUNK_BYTES),
                    rng.random() < 0.5,
                )
            )
    return sources


# --------------------------------------------------------------------------- the phone app


@dataclass
class Outcome:
    url: str
    failures: list[str]
    creations: int  # POSTs sent: more than one when a creation's answer was lost


def phone_upload(
    endpoint: str, key: str, source: Source, on_failure: Callable[[], None] = lambda: None
) -> Outcome:
    """Upload like a phone app: on any failure, rebuild the Uploader from the stored URL."""
    client = TusClient(endpoint, headers={"Authorization": f"Bearer {key}"})
    url: str | None = None
    failures: list[str] = []
    creations = 0
    for _ in range(MAX_ATTEMPTS):
        try:
            uploader: Uploader | None
            if url is None:
                uploader = client.uploader(
                    str(source.path),
                    chunk_size=source.chunk_bytes,
                    metadata=source.metadata,
                    upload_checksum=source.checksum,
                )
                assert uploader is not None
                creations += 1
                url = uploader.create_url()  # the app stores the URL before sending a byte
                uploader.set_url(url)
            else:
                # tuspy HEADs the stored URL for the server's offset, then PATCHes from there.
                uploader = client.uploader(
                    str(source.path),
                    url=url,
                    chunk_size=source.chunk_bytes,
                    upload_checksum=source.checksum,
                )
                assert uploader is not None
            uploader.upload()
            return Outcome(url, failures, creations)
        except (TusUploadFailed, TusCommunicationError, requests.RequestException) as exc:
            status = getattr(exc, "status_code", None)
            failures.append(f"{type(exc).__name__} status={status}: {str(exc)[:120]}")
            on_failure()
            # A cut PATCH may hold the upload's lock a moment longer (423): back off a bit.
            time.sleep(0.02 if status is None else 0.1)
    raise AssertionError(f"{source.path.name}: no success in {MAX_ATTEMPTS} tries: {failures[-5:]}")


# --------------------------------------------------------------------------- checks


def blob_root(settings: Settings) -> Path:
    return Path(url2pathname(urlparse(settings.resolved_storage_url).path))


@dataclass
class UploadCheck:
    """What the uploads ended as: counted, so bench/harden.py can report the figures."""

    resumed_ok: int = 0
    incomplete: list[str] = field(default_factory=list)
    sha_mismatch: list[str] = field(default_factory=list)


def check_uploads(
    http: httpx.Client, keys: FleetKeys, sources: list[Source], outcomes: list[Outcome]
) -> UploadCheck:
    """Every upload complete, with the source's bytes, and each drive holds exactly them."""
    check = UploadCheck()
    for source, outcome in zip(sources, outcomes, strict=True):
        upload_id = outcome.url.rstrip("/").rsplit("/", 1)[-1]
        upload = http.get(f"/v1/uploads/{upload_id}", headers=keys.headers()).json()
        size = source.path.stat().st_size
        if upload["state"] != "complete" or not (
            upload["offset_bytes"] == upload["length_bytes"] == size
        ):
            check.incomplete.append(f"{source.path.name}: {upload}")
        elif upload["sha256"] != source.sha256:
            check.sha_mismatch.append(source.path.name)
        else:
            check.resumed_ok += 1
    for drive_id in {s.drive_id for s in sources}:
        drive = http.get(f"/v1/drives/{drive_id}", headers=keys.headers()).json()
        want = sorted((s.kind, s.sha256) for s in sources if s.drive_id == drive_id)
        if sorted((f["kind"], f["sha256"]) for f in drive["files"]) != want:
            check.sha_mismatch.append(f"drive {drive_id}: {drive['files']}")
        if drive["state"] != "uploaded":
            check.incomplete.append(f"drive {drive_id}: {drive['state']}")
    return check


def expire_and_sweep(settings: Settings) -> int:
    """Make every unfinished upload overdue and run the expiry sweep, as a day later would."""
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    with session_scope(factory) as session:
        session.execute(
            update(Upload)
            .where(Upload.state == UploadState.receiving.value)
            .values(expires_at=utcnow() - timedelta(seconds=1))
        )
    swept = sweep_expired_uploads(factory, settings.resolved_upload_dir)
    factory.kw["bind"].dispose()
    return swept


def leftover_objects(settings: Settings, sources: list[Source]) -> list[str]:
    """Partial or lock files, unfinished uploads, blobs no drive references (or references
    without a blob), and sources not stored byte for byte: each one named."""
    leftovers = [f"partial {p}" for p in settings.resolved_upload_dir.rglob("*") if p.is_file()]
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    with session_scope(factory) as session:
        receiving = session.scalars(
            select(Upload.id).where(Upload.state == UploadState.receiving.value)
        ).all()
        leftovers += [f"unfinished upload {u}" for u in receiving]
        rows = {b.sha256: b.storage_key for b in session.scalars(select(Blob))}
        used = set(session.scalars(select(DriveFile.blob_sha256))) | {
            s for s in session.scalars(select(Drive.track_sha256)) if s is not None
        }
    factory.kw["bind"].dispose()
    leftovers += [f"blob row {sha} no drive references" for sha in set(rows) - used]
    root = blob_root(settings)
    stored = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}
    leftovers += [f"stored file {k} without a row" for k in stored - set(rows.values())]
    leftovers += [f"blob row without its file {k}" for k in set(rows.values()) - stored]
    # Every source's bytes are stored once, under their hash, byte for byte.
    for source in sources:
        path = root / blob_key(source.sha256)
        if not path.is_file() or sha256_file(path) != source.sha256:
            leftovers.append(f"source {source.path.name} not stored as its bytes")
    return leftovers


def assert_and_record(
    record_property: Callable[[str, object], None],
    check: UploadCheck,
    leftovers: list[str],
    uploads: int,
) -> None:
    for name, value in (
        ("uploads", uploads),
        ("resumed_ok", check.resumed_ok),
        ("sha_mismatch", len(check.sha_mismatch)),
        ("incomplete", len(check.incomplete)),
        ("orphans", len(leftovers)),
    ):
        record_property(name, value)
    assert check.incomplete == [] and check.sha_mismatch == [], check
    assert check.resumed_ok == uploads
    assert leftovers == [], leftovers


@pytest.fixture
def stack(tmp_path: Path, database_factory) -> tuple[Settings, FleetKeys]:  # type: ignore[no-untyped-def]
    """A migrated database and storage of this test's own (its leftovers are all its own)."""
    settings = make_settings(tmp_path / "var", database_factory())
    migrate(settings)
    return settings, new_fleet(settings)


# --------------------------------------------------------------------------- cut connections


@pytest.mark.slow
def test_fifty_uploads_survive_random_cuts(
    stack: tuple[Settings, FleetKeys],
    tmp_path: Path,
    record_property: Callable[[str, object], None],
) -> None:
    settings, keys = stack
    with (
        serve_in_thread(create_app(settings)) as base_url,
        httpx.Client(base_url=base_url, timeout=60) as http,
    ):
        sources = make_sources(tmp_path / "files", http, keys, DRIVES, seed=19)
        assert len(sources) >= 50
        total = sum(s.path.stat().st_size for s in sources)
        upstream = urlparse(base_url)
        assert upstream.hostname is not None and upstream.port is not None
        rng = random.Random(19)
        outcomes, cuts = [], 0
        started = time.monotonic()
        for source in sources:
            # One to four cuts per file, anywhere in its bytes: the creation POST's headers
            # come first, so a cut below a few hundred bytes loses a creation's answer.
            size = source.path.stat().st_size
            plan = sorted(rng.sample(range(1, size), rng.randint(1, CUTS_PER_FILE_MAX)))
            with CutProxy((upstream.hostname, upstream.port), plan) as proxy:
                outcomes.append(phone_upload(f"{proxy.url}/v1/uploads", keys.device, source))
            # The proxy cut at every planned offset, and each cut failed a request.
            assert proxy.cuts_done == plan
            assert len(outcomes[-1].failures) >= len(plan), outcomes[-1].failures
            cuts += len(plan)
        elapsed_s = time.monotonic() - started
        failures = sum(len(o.failures) for o in outcomes)
        lost_creations = sum(o.creations - 1 for o in outcomes)
        check = check_uploads(http, keys, sources, outcomes)
    print(
        f"{len(sources)} uploads, {total / MIB:.1f} MiB, {cuts} cuts, {failures} failed "
        f"requests, {lost_creations} creations sent again, {elapsed_s:.1f} s"
    )
    # Uploads whose creation answer was lost are the only unfinished ones; the sweep frees
    # them, and then nothing is left over.
    assert expire_and_sweep(settings) <= lost_creations
    assert_and_record(record_property, check, leftover_objects(settings, sources), len(sources))


# --------------------------------------------------------------------------- SIGKILL


class ServerProcess:
    """`uvicorn app.main:app` in its own process, configured through the environment only."""

    def __init__(self, settings: Settings, log_path: Path) -> None:
        self.port = free_port()
        self.env = {
            **{k: v for k, v in os.environ.items() if not k.startswith("NAVLOC_")},
            "NAVLOC_DATA_DIR": str(settings.data_dir),
            "NAVLOC_DATABASE_URL": settings.resolved_database_url,
            "PYTHONPATH": str(REPO_ROOT),
        }
        self.log_path = log_path
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.kills = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> None:
        self.starts += 1
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "uvicorn", "app.main:app", "--port", str(self.port)],
                cwd=self.log_path.parent,  # no .env there: the environment alone configures it
                env=self.env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + 60
        while True:
            if not self.alive():
                raise AssertionError(f"uvicorn exited:\n{self.log_path.read_text()[-3000:]}")
            try:
                if httpx.get(f"{self.url}/v1/health", timeout=5).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError("uvicorn did not answer in 60 s")
            time.sleep(0.1)

    def kill(self, _offset: int = 0) -> None:
        """SIGKILL: no shutdown, no flush, no cleanup; as a crashed machine would."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()
        self.kills += 1

    def ensure_running(self) -> None:
        if not self.alive():
            self.start()

    def stop(self) -> None:
        if self.alive():
            assert self.proc is not None
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.mark.slow
def test_server_killed_mid_upload_resumes_after_restart(
    stack: tuple[Settings, FleetKeys],
    tmp_path: Path,
    record_property: Callable[[str, object], None],
) -> None:
    settings, keys = stack
    server = ServerProcess(settings, tmp_path / "uvicorn.log")
    server.start()
    try:
        with httpx.Client(base_url=server.url, timeout=60) as http:
            sources = make_sources(tmp_path / "files", http, keys, 2, seed=23)
        # Big enough video files to be killed inside their PATCH bodies several times.
        for source in sources:
            if source.kind == "video":
                base = tmp_path / "files" / "base0.mp4"
                write_video(source.path, base, 3 * MIB, seed=len(source.drive_id))
                source.sha256 = sha256_file(source.path)
            source.chunk_bytes = 512 * KIB
        rng = random.Random(23)
        outcomes = []
        for source in sources:
            # Past the creation POST, so every kill lands in a body or a later request.
            size = source.path.stat().st_size
            plan = sorted(rng.sample(range(4 * KIB, size), 2 if source.kind == "video" else 1))
            with CutProxy(("127.0.0.1", server.port), plan, on_cut=server.kill) as proxy:
                outcomes.append(
                    phone_upload(
                        f"{proxy.url}/v1/uploads",
                        keys.device,
                        source,
                        on_failure=server.ensure_running,
                    )
                )
            assert proxy.cuts_done == plan
        assert server.kills == 6
        assert server.starts == server.kills + 1
        with httpx.Client(base_url=server.url, timeout=60) as http:
            check = check_uploads(http, keys, sources, outcomes)
    finally:
        server.stop()
    assert expire_and_sweep(settings) <= sum(o.creations - 1 for o in outcomes)
    assert_and_record(record_property, check, leftover_objects(settings, sources), len(sources))


def test_sweep_frees_partials_that_no_unfinished_upload_owns(
    stack: tuple[Settings, FleetKeys], tmp_path: Path
) -> None:
    """A process killed between committing an upload's end and unlinking its partial file
    leaves the file behind; the sweep removes it, and never a live upload's bytes."""
    settings, keys = stack
    root = settings.resolved_upload_dir
    gps = write_gps(tmp_path / "a.csv", "csv", 50, seed=1).read_bytes()
    other = write_gps(tmp_path / "b.csv", "csv", 60, seed=2).read_bytes()
    with (
        serve_in_thread(create_app(settings)) as base_url,
        httpx.Client(base_url=base_url, timeout=60) as http,
    ):
        drive = http.post("/v1/drives", json=drive_body(), headers=keys.headers()).json()["id"]
        done = tus.upload(http, keys.headers(), drive, "gps", gps, "a.csv")
        assert done.status_code == 204, done.text
        done_id = done.request.url.path.rsplit("/", 1)[-1]
        live = tus.create(http, keys.headers(), drive, "gps", other, "b.csv")
        live_url = live.headers["Location"]
        assert tus.patch(http, keys.headers(), live_url, 0, other[:100]).status_code == 204
        live_id = live_url.rsplit("/", 1)[-1]
        # What a kill after the completion's commit leaves: its partial and lock files.
        done_files = partial_paths(root, done_id)
        for path in done_files:
            path.write_bytes(gps)
        stray_files = partial_paths(root, uuid.uuid4().hex)  # no row at all
        for path in stray_files:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(b"x")
        not_ours = root / "ab" / "notes.txt"
        not_ours.parent.mkdir(parents=True, exist_ok=True)
        not_ours.write_text("kept")
        young_orphan = partial_paths(root, uuid.uuid4().hex)[0]
        young_orphan.parent.mkdir(parents=True, exist_ok=True)
        young_orphan.write_bytes(b"y")
        an_hour_ago = time.time() - 3600
        for path in [*done_files, *stray_files, *partial_paths(root, live_id)]:
            os.utime(path, (an_hour_ago, an_hour_ago))

        assert expire_and_sweep_overdue_only(settings) == 0  # nothing was overdue
        assert not any(p.exists() for p in [*done_files, *stray_files])
        assert partial_paths(root, live_id)[0].stat().st_size == 100  # live bytes kept
        assert not_ours.read_text() == "kept"
        assert young_orphan.exists()  # may be a creation whose row is not committed yet

        # The live upload still resumes and completes.
        assert tus.patch(http, keys.headers(), live_url, 100, other[100:]).status_code == 204
        state = http.get(live_url, headers=keys.headers()).json()["state"]
        assert state == "complete"
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    assert sweep_orphan_partials(factory, root, grace_s=0) == 1
    factory.kw["bind"].dispose()
    assert not young_orphan.exists()


def expire_and_sweep_overdue_only(settings: Settings) -> int:
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    swept = sweep_expired_uploads(factory, settings.resolved_upload_dir)
    factory.kw["bind"].dispose()
    return swept
