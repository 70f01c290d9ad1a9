"""Ingest benchmark: one large tus upload over loopback, against a bare-socket baseline.

    python bench/ingest.py [--size-mib 1024] [--patch-mib 64] [--rounds 3] [--keep]
    python bench/ingest.py --against /tmp/old   # also an older checkout's server, paired

`--against CHECKOUT` runs a second server from another checkout (e.g. `git worktree add
/tmp/old HEAD~1`; same database schema) in every round, the two in alternating order, and
prints its MB/s and the speed-up of this checkout over it, round by round and in the median.

The server is the real app (embedded SQLite and file storage in a temp dir) on uvicorn in its
own process, so its memory can be read from /proc. The file is a small real H.264 MP4 followed
by a top-level MP4 `free` box of padding: a valid video, so completion (probe + finalize)
succeeds. The client is raw httpx: PATCHes with a streamed body and an explicit
Content-Length, so the client is not what limits the figure.

The baseline is the same bytes from a plain socket client to a plain socket server in another
process (accept, recv_into loop, os.write to a file on the same disk, fsync at the end). Runs
alternate, baseline then tus, for --rounds rounds (the disk's speed drifts as it absorbs
gigabytes: alternating exposes both to the same drift); medians are compared.

Figures: tus MB/s (transfer, without the completion), completion time (the final 1-byte PATCH:
fsync, probe, finalize; the whole-file SHA-256 is hashed while streaming), end-to-end MB/s,
their ratio to the baseline, and the server's peak RSS growth over its RSS before the upload
(VmHWM reset with /proc/<pid>/clear_refs). Targets: ratio >= 0.5, RSS growth <= 64 MiB.
"""

import argparse
import base64
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np

from app.auth import create_key, get_or_create_fleet
from app.config import Settings
from app.db import make_engine, make_sessionmaker, migrate, session_scope
from app.models import Role
from app.storage import sha256_file
from ml.sim.synthetic_video import write_test_video

MIB = 1 << 20
MB = 1_000_000
READ_BYTES = 1 * MIB  # client read size (both clients)
RATIO_TARGET = 0.5
RSS_TARGET_MIB = 64
REPO_ROOT = Path(__file__).resolve().parents[1]

# The tus server: the real app via app.server.serve_in_thread, in a child process that runs
# until its stdin closes.
SERVER_CODE = """
import sys
from pathlib import Path
from app.config import Settings
from app.main import create_app
from app.server import serve_in_thread

settings = Settings(data_dir=Path(sys.argv[1]), database_url="", storage_url="")
with serve_in_thread(create_app(settings)) as url:
    print(url, flush=True)
    sys.stdin.read()
"""

# The baseline: accept one connection, read an 8-byte length, then that many bytes to a file.
RAW_SERVER_CODE = """
import os, socket, struct, sys
out = sys.argv[1]
with socket.create_server(("127.0.0.1", 0)) as srv:
    print(srv.getsockname()[1], flush=True)
    conn, _ = srv.accept()
    with conn:
        header = b""
        while len(header) < 8:
            header += conn.recv(8 - len(header))
        left = struct.unpack(">Q", header)[0]
        buf = memoryview(bytearray(1 << 20))
        fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        while left:
            got = conn.recv_into(buf[: min(len(buf), left)])
            if not got:
                raise SystemExit("client went away")
            pos = 0
            while pos < got:
                pos += os.write(fd, buf[pos:got])
            left -= got
        os.fsync(fd)
        os.close(fd)
        conn.sendall(b"ok")
"""


@dataclass
class TusResult:
    transfer_s: float
    completion_s: float
    rss_before_kib: int
    rss_peak_kib: int
    server_cpu_s: float
    client_cpu_s: float

    @property
    def total_s(self) -> float:
        return self.transfer_s + self.completion_s

    @property
    def rss_growth_mib(self) -> float:
        return (self.rss_peak_kib - self.rss_before_kib) / 1024


# --------------------------------------------------------------------------- the file


def write_padded_mp4(path: Path, size_bytes: int) -> Path:
    """A real 1 s H.264 MP4, then one 64-bit `free` box padding the file to size_bytes."""
    small = write_test_video(path.with_suffix(".small.mp4"), duration_s=1.0)
    head = small.read_bytes()
    small.unlink()
    padding = size_bytes - len(head) - 16
    if padding < 0:
        raise SystemExit(f"--size-mib too small: the video alone is {len(head)} bytes")
    block = np.random.default_rng(0).bytes(16 * MIB)  # content is irrelevant; not zeros
    with path.open("wb") as out:
        out.write(head)
        out.write(struct.pack(">I4sQ", 1, b"free", 16 + padding))
        left = padding
        while left:
            n = min(left, len(block))
            out.write(block[:n])
            left -= n
        out.flush()
        os.fsync(out.fileno())  # no writeback of this file left to slow the timed runs
    return path


def read_range(path: Path, start: int, length: int) -> Iterator[bytes]:
    with path.open("rb") as f:
        f.seek(start)
        left = length
        while left:
            chunk = f.read(min(READ_BYTES, left))
            if not chunk:
                raise RuntimeError(f"{path} ended early")
            left -= len(chunk)
            yield chunk


# --------------------------------------------------------------------------- /proc


def proc_status_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise LookupError(f"{field} not in /proc/{pid}/status")


def reset_peak_rss(pid: int) -> None:
    """VmHWM := current RSS (Linux >= 4.0), so the peak is the upload's alone."""
    Path(f"/proc/{pid}/clear_refs").write_text("5")


def proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    # utime and stime are fields 14 and 15 of stat(5); [0] here is field 3.
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- baseline


def run_baseline(path: Path, work: Path) -> float:
    """Seconds for a plain socket client to send the file to a plain socket server (+fsync)."""
    out = work / "baseline.bin"
    size = path.stat().st_size
    server = subprocess.Popen(
        [sys.executable, "-c", RAW_SERVER_CODE, str(out)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert server.stdout is not None
        port = int(server.stdout.readline())
        start = time.perf_counter()
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.sendall(struct.pack(">Q", size))
            for chunk in read_range(path, 0, size):
                sock.sendall(chunk)
            if sock.recv(2) != b"ok":
                raise RuntimeError("baseline server did not confirm")
        elapsed = time.perf_counter() - start
        if server.wait(timeout=60) != 0:
            raise RuntimeError("baseline server failed")
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
        out.unlink(missing_ok=True)
    return elapsed


# --------------------------------------------------------------------------- tus


@dataclass
class Keys:
    device: str
    admin: str


def fleet_keys(settings: Settings) -> Keys:
    engine = make_engine(settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        fleet = get_or_create_fleet(session, f"bench-{uuid.uuid4().hex[:8]}")
        keys = Keys(
            device=create_key(session, fleet, Role.device, "bench")[1],
            admin=create_key(session, fleet, Role.admin, "bench")[1],
        )
    engine.dispose()
    return keys


def b64(text: str) -> str:
    return base64.b64encode(text.encode()).decode()


def patch(
    client: httpx.Client, url: str, path: Path, offset: int, length: int, auth: dict[str, str]
) -> int:
    resp = client.patch(
        url,
        content=read_range(path, offset, length),
        headers={
            **auth,
            "Tus-Resumable": "1.0.0",
            "Upload-Offset": str(offset),
            "Content-Type": "application/offset+octet-stream",
            "Content-Length": str(length),
        },
    )
    if resp.status_code != 204:
        raise RuntimeError(f"PATCH at {offset}: {resp.status_code} {resp.text}")
    return int(resp.headers["Upload-Offset"])


def run_tus(
    path: Path, sha256: str, base_url: str, keys: Keys, pid: int, patch_bytes: int
) -> TusResult:
    """One upload of `path` to a new drive; the drive (and so its blob) is deleted after."""
    size = path.stat().st_size
    auth = {"Authorization": f"Bearer {keys.device}"}
    with httpx.Client(base_url=base_url, timeout=600) as client:
        drive = client.post(
            "/v1/drives",
            headers=auth,
            json={
                "device_id": "bench-phone",
                "started_at": "2026-06-01T08:00:00+00:00",
                "camera": {
                    "fps": 30,
                    "width_px": 320,
                    "height_px": 180,
                    "hfov_deg": 65,
                    "mount_height_m": 1.3,
                },
            },
        )
        drive.raise_for_status()
        drive_id = drive.json()["id"]
        meta = {"drive_id": drive_id, "kind": "video", "filename": path.name}
        meta["sha256"] = sha256
        created = client.post(
            "/v1/uploads",
            headers={
                **auth,
                "Tus-Resumable": "1.0.0",
                "Upload-Length": str(size),
                "Upload-Metadata": ",".join(f"{k} {b64(v)}" for k, v in meta.items()),
            },
        )
        if created.status_code != 201:
            raise RuntimeError(f"POST /v1/uploads: {created.status_code} {created.text}")
        url = created.headers["Location"]

        rss_before = proc_status_kib(pid, "VmRSS")
        reset_peak_rss(pid)
        cpu_before = proc_cpu_s(pid)
        client_cpu_before = time.process_time()
        start = time.perf_counter()
        offset = 0
        while offset < size - 1:  # all but the last byte
            offset = patch(client, url, path, offset, min(patch_bytes, size - 1 - offset), auth)
        transferred = time.perf_counter()
        # The last byte alone: this PATCH's time is the completion (fsync, probe, finalize).
        offset = patch(client, url, path, offset, size - offset, auth)
        done = time.perf_counter()
        result = TusResult(
            transfer_s=transferred - start,
            completion_s=done - transferred,
            rss_before_kib=rss_before,
            rss_peak_kib=proc_status_kib(pid, "VmHWM"),
            server_cpu_s=proc_cpu_s(pid) - cpu_before,
            client_cpu_s=time.process_time() - client_cpu_before,
        )
        upload = client.get(url, headers=auth).json()
        if upload["state"] != "complete" or offset != size:
            raise RuntimeError(f"upload did not complete: {upload}")
        # Every round stores its blob anew (blobs are content-addressed and shared).
        client.delete(
            f"/v1/drives/{drive_id}", headers={"Authorization": f"Bearer {keys.admin}"}
        ).raise_for_status()
    return result


# --------------------------------------------------------------------------- main


def start_server(data_dir: Path, root: Path = REPO_ROOT) -> tuple[subprocess.Popen[str], str]:
    """The app of the checkout at `root` on uvicorn in a child process; (process, base URL)."""
    server = subprocess.Popen(
        [sys.executable, "-c", SERVER_CODE, str(data_dir)],
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert server.stdout is not None
    base_url = server.stdout.readline().strip()
    if not base_url.startswith("http://"):
        server.kill()
        server.wait()
        raise RuntimeError(f"server did not start: {base_url!r}")
    return server, base_url


@dataclass
class BenchServer:
    """One checkout's server with its own data dir and keys, and its upload results."""

    process: subprocess.Popen[str]
    url: str
    keys: Keys
    runs: list[TusResult]

    @classmethod
    def start(cls, data_dir: Path, root: Path) -> "BenchServer":
        settings = Settings(data_dir=data_dir, database_url="", storage_url="")
        migrate(settings)
        keys = fleet_keys(settings)
        process, url = start_server(settings.data_dir, root)
        return cls(process, url, keys, [])

    def upload(self, path: Path, sha256: str, patch_bytes: int) -> None:
        self.runs.append(run_tus(path, sha256, self.url, self.keys, self.process.pid, patch_bytes))


def stop_server(server: subprocess.Popen[str]) -> None:
    if server.stdin is not None:
        server.stdin.close()  # SERVER_CODE returns, uvicorn shuts down
    try:
        server.wait(timeout=30)
    except subprocess.TimeoutExpired:
        server.kill()
        server.wait()


def median(values: list[float]) -> float:
    return float(np.median(values))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size-mib", type=int, default=1024, help="file size (default 1024)")
    parser.add_argument("--patch-mib", type=int, default=64, help="bytes per PATCH (default 64)")
    parser.add_argument(
        "--rounds", type=int, default=3, help="baseline + tus pairs, alternating (default 3)"
    )
    parser.add_argument("--keep", action="store_true", help="keep the temp dir (file, DB, blobs)")
    parser.add_argument(
        "--against", type=Path, help="another checkout whose server also runs, paired"
    )
    args = parser.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="navloc-bench-"))
    size = args.size_mib * MIB
    baseline_s: list[float] = []
    servers: list[BenchServer] = []
    try:
        print(f"writing a {args.size_mib} MiB MP4 in {work} ...", flush=True)
        video = write_padded_mp4(work / "drive.mp4", size)
        t0 = time.perf_counter()
        sha256 = sha256_file(video)
        client_hash_s = time.perf_counter() - t0

        this = BenchServer.start(work / "var", REPO_ROOT)
        servers = [this]
        print(f"server {this.url} (pid {this.process.pid}); {args.rounds} rounds", flush=True)
        if args.against is not None:
            servers.append(BenchServer.start(work / "against", args.against.resolve()))
            print(f"server of {args.against}: {servers[1].url}", flush=True)
        for round_no in range(1, args.rounds + 1):
            baseline_s.append(run_baseline(video, work))
            # Who goes first alternates, so both meet the disk's drift alike.
            for bench_server in servers if round_no % 2 else servers[::-1]:
                bench_server.upload(video, sha256, args.patch_mib * MIB)
            line = (
                f"  round {round_no}: baseline {size / MB / baseline_s[-1]:.0f} MB/s,"
                f" tus {size / MB / this.runs[-1].transfer_s:.0f} MB/s"
            )
            if len(servers) > 1:
                line += f", against {size / MB / servers[1].runs[-1].transfer_s:.0f} MB/s"
            print(line, flush=True)
    finally:
        for bench_server in servers:
            stop_server(bench_server.process)
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)

    tus_runs = servers[0].runs
    against_runs = servers[1].runs if len(servers) > 1 else []
    base_mbps = size / MB / median(baseline_s)
    tus_mbps = size / MB / median([r.transfer_s for r in tus_runs])
    e2e_mbps = size / MB / median([r.total_s for r in tus_runs])
    completion_ms = 1000 * median([r.completion_s for r in tus_runs])
    ratio = tus_mbps / base_mbps
    rss_growth_mib = max(r.rss_growth_mib for r in tus_runs)

    def runs(values: list[float]) -> str:
        return ", ".join(f"{size / MB / v:.0f}" for v in values)

    rows = [
        ("file", f"{size / MB:,.0f} MB ({args.size_mib} MiB), PATCHes of {args.patch_mib} MiB"),
        (
            "baseline: bare sockets + fsync",
            f"{base_mbps:8.0f} MB/s  (median; runs {runs(baseline_s)})",
        ),
        (
            "tus: transfer (all but last byte)",
            f"{tus_mbps:8.0f} MB/s  (median; runs {runs([r.transfer_s for r in tus_runs])})",
        ),
        (
            "tus: completion (last PATCH)",
            f"{completion_ms:8.0f} ms    (fsync, probe, finalize; SHA-256 hashed while streaming)",
        ),
        ("tus: end to end", f"{e2e_mbps:8.0f} MB/s"),
        ("ratio tus / baseline", f"{ratio:8.2f}       (target >= {RATIO_TARGET})"),
        (
            "server peak RSS growth",
            f"{rss_growth_mib:8.1f} MiB   (worst round; RSS before"
            f" {tus_runs[0].rss_before_kib / 1024:.0f} MiB; target <= {RSS_TARGET_MIB} MiB)",
        ),
        (
            "server CPU per upload",
            f"{median([r.server_cpu_s for r in tus_runs]):8.2f} s     (median)",
        ),
        (
            "client (httpx) CPU per upload",
            f"{median([r.client_cpu_s for r in tus_runs]):8.2f} s     (median)",
        ),
        ("client SHA-256 of the file", f"{client_hash_s:8.2f} s     (before the runs, untimed)"),
    ]
    if against_runs:
        against_s = [r.transfer_s for r in against_runs]
        speedup = median(against_s) / median([r.transfer_s for r in tus_runs])
        faster = sum(
            t.transfer_s < a.transfer_s for t, a in zip(tus_runs, against_runs, strict=True)
        )
        rows += [
            (
                f"tus of {args.against}: transfer",
                f"{size / MB / median(against_s):8.0f} MB/s  (median; runs {runs(against_s)})",
            ),
            (
                "speed-up over it",
                f"{speedup:8.2f}x      (medians; this checkout faster in {faster} of"
                f" {len(against_runs)} rounds)",
            ),
        ]
    width = max(len(name) for name, _ in rows)
    print()
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    verdict = "PASS" if ratio >= RATIO_TARGET and rss_growth_mib <= RSS_TARGET_MIB else "MISS"
    print(
        f"\n{verdict}: ratio {ratio:.2f} (>= {RATIO_TARGET}), RSS growth {rss_growth_mib:.1f} MiB"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
