"""A ≥ 200 MB tus upload survives connections cut mid-PATCH, resumed the way a phone app would.

Real pieces only: uvicorn on a real port, tuspy (tusclient) as the client, and between them a
small TCP proxy (threads + sockets) that resets both sides of the connection whenever the
client->server byte stream passes one of its seeded cut offsets. After every failure the test
makes a new tuspy Uploader from the stored upload URL (tuspy HEADs for the offset) and goes on.
"""

import gc
import random
import struct
import time
from pathlib import Path
from urllib.parse import urlparse
from urllib.request import url2pathname

import httpx
import numpy as np
import pytest
import requests
from tusclient.client import TusClient
from tusclient.exceptions import TusCommunicationError, TusUploadFailed
from tusclient.uploader.uploader import Uploader

from app.config import Settings
from app.storage import blob_key, sha256_file
from app.tus import partial_paths
from ml.sim.synthetic_video import write_test_video
from ml.video import probe_video
from tests.app.cutproxy import CutProxy
from tests.conftest import FleetKeys, drive_body

pytestmark = pytest.mark.slow

MIB = 1 << 20
PADDING_BYTES = 208 * MIB  # with the small real MP4 in front: a ~218 MB file
CHUNK_BYTES = 32 * MIB  # several times the cut spacing, so cuts land mid-PATCH
CUTS = 12
# Nothing is cut before this many bytes: the creation POST (a few hundred bytes) stays whole,
# so the test never has to decide whether a half-sent POST created an upload.
FIRST_CUT_AFTER = 64 * 1024
MAX_ATTEMPTS = 200  # resume attempts before the test gives up (it needs ~CUTS + a few)
RSS_GROWTH_LIMIT_BYTES = 128 * MIB  # well under the file's size: nothing buffers the file


# --------------------------------------------------------------------------- the cuts


def spread_cut_offsets(seed: int, total_bytes: int, count: int) -> list[int]:
    """One random offset in each of `count` equal slices of [FIRST_CUT_AFTER, total_bytes)."""
    rng = random.Random(seed)
    span = (total_bytes - FIRST_CUT_AFTER) // count
    return [FIRST_CUT_AFTER + i * span + rng.randrange(1, span) for i in range(count)]


# --------------------------------------------------------------------------- the big file


def write_padded_mp4(path: Path, *, padding_bytes: int, seed: int) -> Path:
    """A small real H.264 MP4 followed by a top-level `free` box of seeded random bytes.

    ISO BMFF readers skip `free` boxes, so the file stays a valid MP4 whatever its size; the
    random (not zero) padding means a misplaced or dropped byte changes the file's hash.
    """
    small = write_test_video(path.with_suffix(".small.mp4"), duration_s=1.0, seed=seed)
    rng = np.random.default_rng(seed)
    with path.open("wb") as out:
        out.write(small.read_bytes())
        # size32 == 1: the 64-bit largesize follows the type.
        out.write(struct.pack(">I4sQ", 1, b"free", 16 + padding_bytes))
        left = padding_bytes
        while left:
            block = min(left, 16 * MIB)
            out.write(rng.bytes(block))
            left -= block
    small.unlink()
    return path


def same_bytes(a: Path, b: Path) -> bool:
    if a.stat().st_size != b.stat().st_size:
        return False
    with a.open("rb") as fa, b.open("rb") as fb:
        while True:
            chunk = fa.read(4 * MIB)
            if chunk != fb.read(4 * MIB):
                return False
            if not chunk:
                return True


# --------------------------------------------------------------------------- memory


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise LookupError(field)


def reset_peak_rss() -> bool:
    """Reset this process's VmHWM to its current RSS (Linux clear_refs 5); False if unable."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


# --------------------------------------------------------------------------- the phone app


def upload_with_resume(
    endpoint: str,
    key: str,
    path: Path,
    metadata: dict[str, str],
    *,
    checksum: bool,
) -> tuple[str, list[str]]:
    """Upload like a phone app: on any failure, rebuild the Uploader from the stored URL.

    Returns the upload URL and the failures seen (one line each).
    """
    client = TusClient(endpoint, headers={"Authorization": f"Bearer {key}"})
    uploader: Uploader | None = client.uploader(
        str(path), chunk_size=CHUNK_BYTES, metadata=metadata, upload_checksum=checksum
    )
    assert uploader is not None
    url: str = uploader.create_url()  # the app stores this before sending any byte
    uploader.set_url(url)
    failures: list[str] = []
    for _ in range(MAX_ATTEMPTS):
        try:
            if uploader is None:
                # tuspy HEADs the stored URL for the server's offset, then PATCHes from there.
                uploader = client.uploader(
                    str(path), url=url, chunk_size=CHUNK_BYTES, upload_checksum=checksum
                )
            uploader.upload()
            return url, failures
        except (TusUploadFailed, TusCommunicationError, requests.RequestException) as exc:
            status = getattr(exc, "status_code", None)
            failures.append(f"{type(exc).__name__} status={status}: {str(exc)[:120]}")
            uploader = None
            # The failed request's 32 MiB body lives on in reference cycles of the traceback;
            # free it now, so this process's peak RSS shows the server's memory, not ours.
            gc.collect()
            # A cut PATCH may still hold the upload's lock for a moment (423): back off a bit.
            time.sleep(0.05 if status is None else 0.2)
    raise AssertionError(f"upload did not finish in {MAX_ATTEMPTS} attempts: {failures[-5:]}")


@pytest.mark.parametrize("checksum", [True, False], ids=["checksum", "no-checksum"])
def test_large_upload_survives_cut_connections(
    checksum: bool,
    base_url: str,
    settings: Settings,
    fleet: FleetKeys,
    http: httpx.Client,
    tmp_path: Path,
) -> None:
    seed = 7 if checksum else 8  # different bytes per case: each stores its own blob
    video = write_padded_mp4(tmp_path / "drive.mp4", padding_bytes=PADDING_BYTES, seed=seed)
    size = video.stat().st_size
    assert size >= 200_000_000
    assert probe_video(video).codec == "h264"  # still a valid MP4 after the padding
    sha256 = sha256_file(video)

    resp = http.post("/v1/drives", json=drive_body(), headers=fleet.headers("device"))
    assert resp.status_code == 201, resp.text
    drive_id = resp.json()["id"]
    metadata = {"drive_id": drive_id, "kind": "video", "filename": video.name, "sha256": sha256}

    upstream = urlparse(base_url)
    assert upstream.hostname is not None and upstream.port is not None
    cut_offsets = spread_cut_offsets(seed, size, CUTS)
    measured_rss = reset_peak_rss()
    rss_before_kib = _status_kib("VmRSS")
    with CutProxy((upstream.hostname, upstream.port), cut_offsets) as proxy:
        url, failures = upload_with_resume(
            f"{proxy.url}/v1/uploads", fleet.device, video, metadata, checksum=checksum
        )
    peak_growth_bytes = (_status_kib("VmHWM") - rss_before_kib) * 1024

    # The proxy really cut at every offset, and each cut cost the client a failed request.
    assert proxy.cuts_done == cut_offsets
    assert len(proxy.cuts_done) >= 10
    assert len(failures) >= len(proxy.cuts_done), failures
    assert proxy.forwarded_bytes >= size

    upload_id = url.rstrip("/").rsplit("/", 1)[-1]
    upload = http.get(f"/v1/uploads/{upload_id}", headers=fleet.headers("device")).json()
    assert upload["state"] == "complete", upload
    assert upload["offset_bytes"] == upload["length_bytes"] == size

    drive = http.get(f"/v1/drives/{drive_id}", headers=fleet.headers("device")).json()
    assert [(f["kind"], f["sha256"], f["size_bytes"]) for f in drive["files"]] == [
        ("video", sha256, size)
    ]
    assert [u["id"] for u in drive["uploads"]] == [upload_id]  # every resume reused the one
    # Completion moved the bytes into the blob store and left no partial or lock file behind.
    assert not any(p.exists() for p in partial_paths(settings.resolved_upload_dir, upload_id))

    # The stored blob is the file, byte for byte.
    blob_root = Path(url2pathname(urlparse(settings.resolved_storage_url).path))
    assert same_bytes(blob_root / blob_key(sha256), video)

    # The server (in this process) streamed to disk: the peak grew far less than the file.
    if measured_rss:
        assert peak_growth_bytes < RSS_GROWTH_LIMIT_BYTES, peak_growth_bytes / MIB
