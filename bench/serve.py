"""Serving benchmark (issue 17): /v1/localize and /v1/navigate over HTTP against the bare
forward pass, under uploads, with 1 and 2 workers, and torch against onnxruntime.

    python bench/serve.py [--quick] [--device cpu|cuda] [--backend onnx|torch] [--requests 200]
                          [--nets both|tiny|default]
    make bench-serve BENCH_ARGS=--quick

The served world is ml/sim/served.py's small town (simulated, prepared, a seg localizer and
the paper's navigator trained for a few dozen steps, exported), built once under --world-dir
(about 5 minutes on 2 cores) and reused after; app/served.py registers it in a fresh embedded
database (SQLite + local blobs in a temp dir) as an area with its active map and models.
Its nets are tiny (a width-8 localizer on a 64 x 64 grid: a forward of ~2 ms), the floor that
shows serving overhead most; --nets both (the default) also times the nets the product trains
by default (ml.sim.served.default_nets: width 16, 128 x 128, on the same town, built once
under --default-world-dir), what a driver's request costs with a real model.

Figures, each over --requests timed calls after a warm-up:
- latency: a real uvicorn on a real port in this process (app.server.serve_in_thread), a real
  httpx client with one keep-alive connection, multipart JPEG frames as a phone sends them
  (the world's frames, quality 90); against the baseline, ml.infer's call on the same decoded
  frame with the very model object the server loaded (its ModelCache), in this process. Blocks
  of HTTP and baseline alternate so both see the same load on a shared machine. Localize is
  timed without and with a session (5 frames/s), navigate with its 3 past frames in the
  request (stateless), its baseline both nets' ml.infer calls (localize_frame +
  navigate_frame; the route is planned outside the baseline). Target: p50 HTTP / forward
  <= 1.3. Served with the default backend (onnx), then localize and navigate again with the
  other one.
- CPU per request of ever larger parts of the path (GET /v1/health, an unknown area's 404,
  the whole request) and of the baseline: on a loaded machine wall time is mostly waiting for
  a core, CPU time is the work: where the time goes.
- under uploads: the same HTTP p99 with 4 tus uploads in flight (tuspy, the world's MP4 files
  in 256 KiB chunks, each a new drive with new bytes, looping), from a child process so the
  uploads' client does not share this process's interpreter lock. Target: <= 2 x idle.
- throughput: `uvicorn app.main:app --workers N` (N = 1, then 2) as an operator runs it, one
  SQLite file and one blob folder for both, sessions in Redis (127.0.0.1:6379, when it
  answers; else stateless requests), 4 concurrent clients, a new connection per request so
  the kernel spreads them over the workers, requests/s.
- backends: torch (its default threads, and one) against onnxruntime (one thread, as the
  runtime serves it) per net, on the same real inputs (captured from ml.infer's calls):
  p50/p99, CPU per call, and the max abs difference of their outputs.
Per-key rate limits are raised far above what the bench sends (they run, never refuse).
Everything is printed, with ratios against the in-run baseline, and written to --out.
"""

import argparse
import json
import os
import platform
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
from rich.console import Console
from rich.table import Table

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from app.auth import create_key, get_or_create_fleet  # noqa: E402
from app.config import Settings  # noqa: E402
from app.db import make_engine, make_sessionmaker, migrate, session_scope  # noqa: E402
from app.main import create_app  # noqa: E402
from app.models import Role  # noqa: E402
from app.runtime.service import Runtime, decode_image, serving  # noqa: E402
from app.served import ServedArea, register_served  # noqa: E402
from app.server import free_port, serve_in_thread  # noqa: E402
from ml.data.frames import FrameStore  # noqa: E402
from ml.geo import bearing_deg_to_heading_rad  # noqa: E402
from ml.sim.served import Served, default_nets, served_world  # noqa: E402

JPEG_QUALITY = 90
SEND_FPS = 5.0  # the phone's localize rate (app/demo_loop.py)
PAST_BACK = (3, 6, 10)  # frames back at 5 sampled frames/s: ~0.6, 1.2, 2.0 s (as trained)
UPLOADS = 4
UPLOAD_CHUNK_BYTES = 256 * 1024
CLIENTS = 4  # concurrent clients of the throughput figure
BLOCKS = 4  # alternating HTTP / baseline blocks per figure
RATIO_TARGET = 1.3
UPLOAD_P99_TARGET = 2.0
REDIS_URL = "redis://127.0.0.1:6379/14"
NETS = ("tiny", "default", "both")


# --------------------------------------------------------------------------- stats


def pct(values_s: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values_s) * 1e3, q))


def stats_ms(values_s: list[float]) -> dict[str, float]:
    return {
        "n": len(values_s),
        "p50_ms": round(pct(values_s, 50), 3),
        "p99_ms": round(pct(values_s, 99), 3),
        "mean_ms": round(float(np.mean(values_s)) * 1e3, 3),
    }


def timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def alternate(
    n: int, first: Callable[[], object], second: Callable[[], object]
) -> tuple[list[float], list[float]]:
    """n timed calls of each, in BLOCKS alternating blocks (first, second, first, ...)."""
    a: list[float] = []
    b: list[float] = []
    per = max(1, n // BLOCKS)
    while len(a) < n:
        k = min(per, n - len(a))
        a += [timed(first) for _ in range(k)]
        b += [timed(second) for _ in range(k)]
    return a, b


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Frames:
    jpeg: list[bytes]  # as the phone sends them
    rgb: list[np.ndarray]  # the same, decoded as the server decodes them


def load_frames(served: Served) -> Frames:
    store = FrameStore(served.seen_frames)
    jpeg = []
    for i in range(len(store)):
        rgb, _, _ = store[i]
        bgr = cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise RuntimeError(f"could not encode frame {i} as JPEG")
        jpeg.append(buf.tobytes())
    return Frames(jpeg, [decode_image(j, "frame") for j in jpeg])


def jpeg_part(name: str, data: bytes) -> tuple[str, tuple[str, bytes, str]]:
    return (name, (f"{name}.jpg", data, "image/jpeg"))


# --------------------------------------------------------------------------- setup


@dataclass
class World:
    settings: Settings
    fleet_id: str
    driver_key: str
    device_key: str
    area: ServedArea
    served: Served


def setup(data_dir: Path, served: Served, cache_url: str = "") -> World:
    settings = Settings(data_dir=data_dir, database_url="", storage_url="", cache_url=cache_url)
    migrate(settings)
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    with session_scope(factory) as session:
        fleet = get_or_create_fleet(session, "bench")
        _, driver = create_key(session, fleet, Role.driver, "bench driver")
        _, device = create_key(session, fleet, Role.device, "bench phone")
        fleet_id = fleet.id
    area = register_served(settings, fleet_id, served)
    return World(settings, fleet_id, driver, device, area, served)


def headers(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def machine_facts() -> dict[str, Any]:
    import onnxruntime
    import torch

    return {
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "onnxruntime_version": onnxruntime.__version__,
        "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cuda": torch.cuda.is_available(),
    }


# --------------------------------------------------------------------------- the calls


class Calls:
    """The HTTP requests and their ml.infer baselines, on one server."""

    def __init__(self, world: World, frames: Frames, base_url: str) -> None:
        self.world, self.frames = world, frames
        self.http = httpx.Client(base_url=base_url, timeout=60, headers=headers(world.driver_key))
        self.k = 0  # the phone's frame counter
        self.session = uuid.uuid4().hex
        self.pairs: list[tuple[int, str, dict[str, Any]]] = []  # frame, node, body

    def _next(self) -> int:
        self.k += 1
        return max(PAST_BACK) + self.k % (len(self.frames.jpeg) - max(PAST_BACK))

    def localize(self, session: bool = False) -> httpx.Response:
        i = self._next()
        data: dict[str, str] = {"area_id": self.world.area.area_id}
        if session:
            data |= {"session": self.session, "t_s": f"{self.k / SEND_FPS:.3f}"}
        r = self.http.post(
            "/v1/localize", files=[jpeg_part("frame", self.frames.jpeg[i])], data=data
        )
        if r.status_code != 200:
            raise RuntimeError(f"/v1/localize: {r.status_code} {r.text}")
        return r

    def _navigate_files(self, i: int) -> list[tuple[str, tuple[str, bytes, str]]]:
        return [
            jpeg_part("frame", self.frames.jpeg[i]),
            *(jpeg_part("past", self.frames.jpeg[i - b]) for b in PAST_BACK),
        ]

    def navigate_raw(self, i: int, node: str) -> httpx.Response:
        data = {"area_id": self.world.area.area_id, "destination": node}
        return self.http.post("/v1/navigate", files=self._navigate_files(i), data=data)

    def find_pairs(self, want: int, budget: int = 400) -> None:
        """(frame, node) pairs the models localize and route: the navigate workload."""
        tried = 0
        for i in range(max(PAST_BACK), len(self.frames.jpeg), 3):
            for node in self.world.served.nodes:
                tried += 1
                r = self.navigate_raw(i, node)
                if r.status_code == 200:
                    self.pairs.append((i, node, r.json()))
                    break
                if r.json().get("code") == "not_localized" or tried > budget:
                    break
            if len(self.pairs) >= want or tried > budget:
                break
        if not self.pairs:
            raise RuntimeError("no frame of the served world was localized and routed")

    def navigate(self) -> httpx.Response:
        self.k += 1
        i, node, _ = self.pairs[self.k % len(self.pairs)]
        r = self.navigate_raw(i, node)
        if r.status_code != 200:
            raise RuntimeError(f"/v1/navigate: {r.status_code} {r.text}")
        return r


class Baselines:
    """ml.infer's calls on the decoded frames with the server's own loaded models."""

    def __init__(self, world: World, runtime: Runtime, calls: Calls) -> None:
        from ml import infer

        self.infer = infer
        factory = make_sessionmaker(make_engine(world.settings.resolved_database_url))
        with session_scope(factory) as session:
            area = world.area.area_id
            loc = serving(session, runtime, world.fleet_id, area, "localizer")
            nav = serving(session, runtime, world.fleet_id, area, "navigator")
            # The same objects the routes use (ModelCache), not a second copy.
            self.localizer = runtime.models.localizer(_ref(loc.model), loc.model_map)
            self.navigator = runtime.models.navigator(_ref(nav.model), nav.model_map)
            self.road_map = nav.active_map.road_map
        self.calls = calls
        self.k = 0
        by_name = {str(s): s for s in self.road_map.segments}
        # Per guided pair: its decoded frames, and the pose and route the server answered
        # with (the route is planned outside the baseline: it is serving work, not a net's).
        self.nav_inputs = []
        for i, _, body in calls.pairs:
            loc = body["localization"]
            heading = float(bearing_deg_to_heading_rad(loc["heading_deg"] or 0.0))
            pose = (float(loc["position"]["x_m"]), float(loc["position"]["y_m"]), heading)
            segments = [by_name[s] for s in body["route"]["segments"]]
            past = [calls.frames.rgb[i - b] for b in PAST_BACK]
            self.nav_inputs.append((calls.frames.rgb[i], past, pose, segments))

    def localize(self) -> None:
        self.k += 1
        n = len(self.calls.frames.rgb) - max(PAST_BACK)
        rgb = self.calls.frames.rgb[max(PAST_BACK) + self.k % n]
        self.infer.localize_frame(self.localizer, rgb)

    def navigate(self) -> None:
        self.k += 1
        rgb, past, pose, segments = self.nav_inputs[self.k % len(self.nav_inputs)]
        self.infer.localize_frame(self.localizer, rgb)
        self.infer.navigate_frame(self.navigator, self.road_map, rgb, past, pose, segments)


def _ref(model: Any) -> Any:
    from app.runtime.service import model_ref

    return model_ref(model)


# --------------------------------------------------------------------------- latency


ROUTES = ("localize", "localize_session", "navigate")


def warmed_up(world: Any, frames: Any, base_url: str, app: Any) -> tuple["Calls", "Baselines"]:
    """HTTP calls and bare forward passes on one served app, each run 10 times first (model
    loads, ONNX sessions, caches), and the (frame, destination) pairs navigate will use."""
    calls = Calls(world, frames, base_url)
    for _ in range(10):
        calls.localize()
        calls.localize(session=True)
    calls.find_pairs(want=6, budget=120)
    base = Baselines(world, app.state.runtime, calls)
    for _ in range(10):
        calls.navigate()
        base.localize()
        base.navigate()
    return calls, base


def latency(
    calls: Calls,
    base: Baselines,
    n: int,
    say: Callable[[str], None],
    forward: bool = True,
    routes: tuple[str, ...] = ROUTES,
) -> dict[str, Any]:
    """HTTP and baseline per route, alternating blocks; ratios of the p50s. forward=False:
    HTTP only."""
    out: dict[str, Any] = {}
    every = {
        "localize": (calls.localize, base.localize),
        "localize_session": (lambda: calls.localize(session=True), base.localize),
        "navigate": (calls.navigate, base.navigate),
    }
    for name in routes:
        http, fwd = every[name]
        if not forward:
            h = [timed(http) for _ in range(n)]
            out[name] = {"http": stats_ms(h)}
            say(f"  {name}: HTTP p50 {pct(h, 50):.2f} / p99 {pct(h, 99):.2f} ms")
            continue
        h, f = alternate(n, http, fwd)
        out[name] = {
            "http": stats_ms(h),
            "forward": stats_ms(f),
            "p50_ratio": round(pct(h, 50) / pct(f, 50), 3),
            "p99_ratio": round(pct(h, 99) / pct(f, 99), 3),
        }
        r = out[name]
        say(
            f"  {name}: HTTP p50 {r['http']['p50_ms']:.2f} / p99 {r['http']['p99_ms']:.2f} ms, "
            f"forward p50 {r['forward']['p50_ms']:.2f} / p99 {r['forward']['p99_ms']:.2f} ms, "
            f"p50 ratio {r['p50_ratio']:.2f}"
        )
    return out


# --------------------------------------------------------------------------- where it goes


def cpu_per_call_ms(fn: Callable[[], object], n: int) -> dict[str, float]:
    """CPU per call of this process (server and client) and of this thread (the client, or
    the baseline itself): on a loaded machine wall time is mostly waiting for a core, CPU
    time is the work."""
    p0, t0, w0 = time.process_time(), time.thread_time(), time.perf_counter()
    for _ in range(n):
        fn()
    p1, t1, w1 = time.process_time(), time.thread_time(), time.perf_counter()
    return {
        "process_cpu_ms": round((p1 - p0) / n * 1e3, 3),
        "caller_cpu_ms": round((t1 - t0) / n * 1e3, 3),
        "wall_ms": round((w1 - w0) / n * 1e3, 3),
    }


def where_it_goes(calls: Calls, base: Baselines, n: int) -> dict[str, Any]:
    """CPU per request of ever larger parts of the localize path: the HTTP floor (GET
    /v1/health: uvicorn, FastAPI, one DB session, the client), the same with the frame's
    multipart upload, the key's check and the area lookup (an unknown area: 404), the whole
    request, and ml.infer's call alone."""
    frame = calls.frames.jpeg[max(PAST_BACK)]

    def unknown_area() -> None:
        calls.http.post(
            "/v1/localize", files=[jpeg_part("frame", frame)], data={"area_id": "no-such-area"}
        )

    parts = {
        "health": lambda: calls.http.get("/v1/health"),
        "localize_unknown_area": unknown_area,
        "localize": calls.localize,
        "localize_session": lambda: calls.localize(session=True),
        "forward_localize": base.localize,
        "navigate": calls.navigate,
        "forward_navigate": base.navigate,
    }
    out = {name: cpu_per_call_ms(fn, n) for name, fn in parts.items()}
    fwd = out["forward_localize"]["process_cpu_ms"]
    for row in out.values():
        row["server_cpu_ms"] = round(row["process_cpu_ms"] - row["caller_cpu_ms"], 3)
        row["process_cpu_vs_forward"] = round(row["process_cpu_ms"] / fwd, 3)
    return out


# --------------------------------------------------------------------------- uploads


def upload_loop(base_url: str, key: str, uploads_dir: Path) -> None:
    """The child process: UPLOADS threads, each uploading the world's videos with tus to a new
    drive, again and again, until stdin closes; prints what it did as JSON."""
    from app.client import create_drive, upload_file

    drives = sorted(p for p in uploads_dir.iterdir() if (p / "metadata.json").is_file())
    stop = threading.Event()
    done = {"uploads": 0, "bytes": 0, "errors": 0}
    lock = threading.Lock()

    scratch = Path(tempfile.mkdtemp(prefix="navloc-bench-uploads-"))

    def unique_copy(video: Path, worker: int, k: int) -> Path:
        """The video with a top-level MP4 `free` box of random bytes after it: still a valid
        video, and new content every time (the same bytes finalised twice at once race on the
        blob row: see the report of the first run)."""
        out = scratch / f"w{worker}.mp4"
        tail = os.urandom(16)
        out.write_bytes(video.read_bytes() + struct.pack(">I4s", 8 + len(tail), b"free") + tail)
        return out

    def run(worker: int) -> None:
        k = worker
        while not stop.is_set():
            folder = drives[k % len(drives)]
            k += 1
            meta = json.loads((folder / "metadata.json").read_text())
            video = unique_copy(folder / meta["video_file"], worker, k)
            try:
                drive = create_drive(
                    base_url,
                    key,
                    {
                        "device_id": f"bench-phone-{worker}",
                        "started_at": meta["started_at"],
                        "camera": meta["camera"],
                    },
                )
                upload_file(
                    base_url, key, drive["id"], "video", video, chunk_size_bytes=UPLOAD_CHUNK_BYTES
                )
                with lock:
                    done["uploads"] += 1
                    done["bytes"] += video.stat().st_size
            except Exception as exc:  # a failed upload is counted, and the loop goes on
                with lock:
                    done["errors"] += 1
                print(f"upload failed: {exc}", file=sys.stderr)

    threads = [threading.Thread(target=run, args=(w,), daemon=True) for w in range(UPLOADS)]
    for t in threads:
        t.start()
    print("started", flush=True)
    sys.stdin.read()
    stop.set()
    deadline = time.monotonic() + 30  # the uploads in flight finish; daemons past this die
    for t in threads:
        t.join(timeout=max(0.0, deadline - time.monotonic()))
    shutil.rmtree(scratch, ignore_errors=True)
    print(json.dumps(done), flush=True)


@contextmanager
def uploads_in_flight(base_url: str, world: World) -> Iterator[dict[str, Any]]:
    """4 tus uploads in flight for the block's duration; yields what they did, filled at the
    end."""
    proc = subprocess.Popen(
        [
            sys.executable,
            str(Path(__file__).resolve()),
            "--upload-loop",
            base_url,
            world.device_key,
            str(world.served.prepared.parent / "world" / "uploads"),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO_ROOT,
    )
    assert proc.stdin is not None and proc.stdout is not None
    if proc.stdout.readline().strip() != "started":
        raise RuntimeError("the upload process did not start")
    time.sleep(1.0)  # let the first PATCHes flow before timing
    report: dict[str, Any] = {}
    try:
        yield report
    finally:
        out, _ = proc.communicate("", timeout=120)
        report.update(json.loads(out.strip().splitlines()[-1]))


# --------------------------------------------------------------------------- throughput


@contextmanager
def uvicorn_workers(world: World, workers: int, backend: str, cache_url: str) -> Iterator[str]:
    """`uvicorn app.main:app --workers N` on the bench's data dir, as an operator runs it."""
    port = free_port()
    env = {
        **os.environ,
        "NAVLOC_DATA_DIR": str(world.settings.data_dir),
        "NAVLOC_DATABASE_URL": "",
        "NAVLOC_STORAGE_URL": "",
        "NAVLOC_CACHE_URL": cache_url,
        "NAVLOC_INFERENCE_BACKEND": backend,
    }
    cmd = [sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1"]
    cmd += ["--port", str(port), "--workers", str(workers), "--log-level", "warning"]
    proc = subprocess.Popen(cmd, env=env, cwd=REPO_ROOT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/v1/health", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"uvicorn --workers {workers} did not start")
            time.sleep(0.2)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def throughput(world: World, frames: Frames, url: str, n: int, sessions: bool) -> dict[str, Any]:
    """CLIENTS threads, n requests in all; a new connection per request, so the kernel spreads
    them over the workers as a load balancer would (a kept-alive client sticks to one)."""

    def client(count: int, out: list[float]) -> None:
        calls = Calls(world, frames, url)
        calls.http = httpx.Client(
            base_url=url,
            timeout=60,
            headers=headers(world.driver_key),
            limits=httpx.Limits(max_keepalive_connections=0),
        )
        for _ in range(count):
            out.append(timed(lambda: calls.localize(session=sessions)))

    def run(total: int) -> tuple[float, list[float]]:
        per: list[list[float]] = [[] for _ in range(CLIENTS)]
        threads = [
            threading.Thread(target=client, args=(total // CLIENTS, per[c])) for c in range(CLIENTS)
        ]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
        return wall, [x for p in per for x in p]

    run(max(CLIENTS * 5, n // 10))  # warm-up: every worker loads its models
    wall, each = run(n)
    return {"requests": len(each), "wall_s": round(wall, 3), "rps": round(len(each) / wall, 2)}


def redis_answers(url: str) -> bool:
    try:
        import redis

        return bool(redis.Redis.from_url(url, socket_timeout=1).ping())
    except Exception:  # no Redis here: the throughput figure runs without sessions
        return False


# --------------------------------------------------------------------------- backends


class Capture:
    """A Forward that records its inputs and answers with the real net's outputs: the real
    inputs of ml.infer's calls, to feed both backends the same arrays."""

    def __init__(self, forward: Any) -> None:
        self.forward = forward
        self.inputs: list[tuple[np.ndarray, ...]] = []

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        self.inputs.append(tuple(np.array(x) for x in inputs))
        return tuple(self.forward(*inputs))


def real_inputs(base: Baselines) -> dict[str, list[tuple[np.ndarray, ...]]]:
    from ml import infer

    loc = Capture(base.localizer.forward)
    nav = Capture(base.navigator.forward)
    localizer = infer.LoadedLocalizer(loc, base.localizer.spec, base.localizer.grid)
    navigator = infer.LoadedNavigator(nav, base.navigator.spec, base.navigator.all_roads)
    for rgb, past, pose, segments in base.nav_inputs:
        infer.localize_frame(localizer, rgb)
        infer.navigate_frame(navigator, base.road_map, rgb, past, pose, segments)
    for rgb in base.calls.frames.rgb[:: max(1, len(base.calls.frames.rgb) // 16)]:
        infer.localize_frame(localizer, rgb)
    return {"localizer": loc.inputs, "navigator": nav.inputs}


def backends(world: World, base: Baselines, n: int, device: str) -> dict[str, Any]:
    """torch (on `device`, torch's threads) against onnxruntime (CPU; 1 intra-op thread as the
    runtime serves it, and torch's thread count) per net, on the same real inputs."""
    import torch

    from ml import infer

    inputs = real_inputs(base)
    default_threads = torch.get_num_threads()
    out: dict[str, Any] = {}
    for kind, run in world.served.runs.items():
        xs = inputs[kind]
        # torch with its default intra-op threads (as the torch backend serves) and with one;
        # onnxruntime as the runtime serves it (1 intra-op thread). On a loaded machine
        # torch's 2-thread barriers spin-wait for a core: its CPU per call shows it.
        module = infer.TorchForward(infer.load_module(run), device)
        runners: dict[str, Callable[..., tuple[np.ndarray, ...]]] = {
            f"torch_{device}_{default_threads}_threads": module,
            f"torch_{device}_1_thread": module,
            "onnx_cpu_1_thread": infer.OnnxForward(run / "model.onnx", threads=1),
        }
        threads = {name: 1 if "_1_thread" in name else default_threads for name in runners}
        names = list(runners)
        diff = 0.0
        for x in xs:
            ref = runners[names[0]](*x)
            for other in names[1:]:
                got = runners[other](*x)
                diff = max(
                    diff,
                    *(float(np.max(np.abs(a - b))) for a, b in zip(ref, got, strict=True)),
                )
        for fn in runners.values():  # warm-up
            for x in xs[:5]:
                fn(*x)
        times: dict[str, list[float]] = {name: [] for name in names}
        cpu_s: dict[str, float] = dict.fromkeys(names, 0.0)
        per = max(1, n // BLOCKS)
        k = 0
        while len(times[names[0]]) < n:
            for name in names:  # alternating blocks, the same inputs in the same order
                torch.set_num_threads(threads[name])
                for j in range(min(per, n - len(times[name]))):
                    fn, x = runners[name], xs[(k + j) % len(xs)]
                    c0, t0 = time.process_time(), time.perf_counter()
                    fn(*x)
                    times[name].append(time.perf_counter() - t0)
                    cpu_s[name] += time.process_time() - c0
            k += per
        torch.set_num_threads(default_threads)
        ref_p50 = pct(times[names[0]], 50)
        out[kind] = {
            "inputs": len(xs),
            "max_abs_diff": diff,
            **{
                name: {
                    **stats_ms(t),
                    "process_cpu_ms": round(cpu_s[name] / len(t) * 1e3, 3),
                    "p50_vs_torch": round(pct(t, 50) / ref_p50, 3),
                }
                for name, t in times.items()
            },
        }
    return out


# --------------------------------------------------------------------------- report


def print_tables(console: Console, result: dict[str, Any]) -> None:
    table = Table(title="HTTP against the bare forward pass (ml.infer, same model, same input)")
    for col in ("route", "HTTP p50", "HTTP p99", "forward p50", "forward p99", "p50 ratio"):
        table.add_column(col, justify="right" if col != "route" else "left")
    table.add_column("under 4 uploads: p99 (x idle)", justify="right")
    other = next(k for k in result if k.startswith("latency_"))
    rows = [(f"{n} ({result['backend']})", n, r) for n, r in result["latency"].items()]
    rows += [(f"{n} ({other[8:]})", None, r) for n, r in result[other].items()]
    for label, name, row in rows:
        loaded = result["under_uploads"]["latency"].get(name) if name else None
        table.add_row(
            label,
            f"{row['http']['p50_ms']:.2f} ms",
            f"{row['http']['p99_ms']:.2f} ms",
            f"{row['forward']['p50_ms']:.2f} ms",
            f"{row['forward']['p99_ms']:.2f} ms",
            f"{row['p50_ratio']:.2f} (target <= {RATIO_TARGET})",
            (
                f"{loaded['http']['p99_ms']:.2f} ms ({loaded['p99_vs_idle']:.2f}x)"
                if loaded
                else "-"
            ),
        )
    console.print(table)
    if "default_nets" in result:
        table = Table(title="the default nets: HTTP against the bare forward pass")
        for col in ("route", "HTTP p50", "HTTP p99", "forward p50", "p50 ratio"):
            table.add_column(col, justify="right" if col != "route" else "left")
        for name, row in result["default_nets"]["latency"].items():
            table.add_row(
                name,
                f"{row['http']['p50_ms']:.2f} ms",
                f"{row['http']['p99_ms']:.2f} ms",
                f"{row['forward']['p50_ms']:.2f} ms",
                f"{row['p50_ratio']:.2f} (target <= {RATIO_TARGET})",
            )
        console.print(table)
    table = Table(title="CPU per request (this process: server + client), against the forward")
    for col in ("call", "process CPU", "server CPU", "client/caller CPU", "wall", "x forward"):
        table.add_column(col, justify="right" if col != "call" else "left")
    for name, row in result["cpu_per_request"].items():
        table.add_row(
            name,
            f"{row['process_cpu_ms']:.2f} ms",
            f"{row['server_cpu_ms']:.2f} ms",
            f"{row['caller_cpu_ms']:.2f} ms",
            f"{row['wall_ms']:.2f} ms",
            f"{row['process_cpu_vs_forward']:.2f}",
        )
    console.print(table)
    tp = result["throughput"]
    table = Table(title=f"throughput: {CLIENTS} clients, {tp['mode']}")
    for col in ("workers", "requests", "wall", "requests/s", "x 1 worker"):
        table.add_column(col, justify="right")
    for workers, row in tp["workers"].items():
        table.add_row(
            workers,
            str(row["requests"]),
            f"{row['wall_s']:.1f} s",
            f"{row['rps']:.1f}",
            f"{row['rps'] / tp['workers']['1']['rps']:.2f}",
        )
    console.print(table)
    table = Table(title="torch against onnxruntime (same real inputs)")
    for col in ("net", "backend", "p50", "p99", "CPU/call", "p50 / torch", "max abs diff"):
        table.add_column(col, justify="right" if col not in ("net", "backend") else "left")
    for kind, row in result["backends"].items():
        for name, r in row.items():
            if isinstance(r, dict):
                table.add_row(
                    kind,
                    name,
                    f"{r['p50_ms']:.3f} ms",
                    f"{r['p99_ms']:.3f} ms",
                    f"{r['process_cpu_ms']:.3f} ms",
                    f"{r['p50_vs_torch']:.2f}",
                    f"{row['max_abs_diff']:.2e}",
                )
    console.print(table)


# --------------------------------------------------------------------------- main


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a short smoke run (40 per figure)")
    p.add_argument("--requests", type=int, default=200, help="timed requests per figure")
    p.add_argument("--device", default="cpu", help="cpu or cuda: where torch runs the nets")
    p.add_argument("--backend", default=None, help="the API's backend (default: settings)")
    p.add_argument(
        "--nets",
        choices=NETS,
        default="both",
        help="tiny: the served world's small nets (every figure); default: the product's "
        "default nets (every figure); both: every figure on tiny, then latency, CPU per "
        "request and backends on the default nets (default_nets in the result)",
    )
    p.add_argument("--world-dir", type=Path, default=REPO_ROOT / "var" / "bench" / "served")
    p.add_argument(
        "--default-world-dir",
        type=Path,
        default=REPO_ROOT / "var" / "bench" / "served_default",
        help="the default nets' world: --world-dir's town, its nets trained with the product's "
        "default configs (ml.sim.served.default_nets; built once, ~5 min CPU)",
    )
    p.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results" / "serve.json")
    p.add_argument("--upload-loop", nargs=3, metavar=("URL", "KEY", "DIR"), help=argparse.SUPPRESS)
    return p.parse_args()


def settings_for(world: World, backend: str) -> Settings:
    return Settings(
        data_dir=world.settings.data_dir,
        database_url="",
        storage_url="",
        inference_backend=backend,
    )


def git_state() -> dict[str, Any]:
    def git(*cmd: str) -> str:
        run = subprocess.run(["git", *cmd], cwd=REPO_ROOT, capture_output=True, text=True)
        return run.stdout.strip()

    dirty = git("status", "--porcelain", "--", "app", "ml", "bench/serve.py")
    return {"commit": git("rev-parse", "HEAD"), "serving_code_dirty": bool(dirty)}


def main() -> None:
    args = parse_args()
    if args.upload_loop:
        upload_loop(args.upload_loop[0], args.upload_loop[1], Path(args.upload_loop[2]))
        return
    n = 40 if args.quick else args.requests
    console = Console()
    facts = machine_facts()
    t_start = time.monotonic()

    def say(text: str) -> None:
        console.print(f"[{time.monotonic() - t_start:5.0f} s] {text}")

    say(f"[bold]bench/serve.py[/]: {n} per figure, machine {facts}")
    tiny = served_world(args.world_dir)
    default = (
        served_world(args.default_world_dir, default_nets(), reuse=tiny)
        if args.nets != "tiny"
        else None
    )
    served = default if args.nets == "default" and default is not None else tiny
    say(f"served worlds: tiny {args.world_dir}, default nets {args.default_world_dir}")
    # Per-key rate limits (app/ratelimit.py) are a policy, not serving cost: set far above
    # what the bench sends, so the limiter runs (and is timed) but never refuses.
    os.environ.setdefault("NAVLOC_RATE_INFER_PER_S", "1000000")
    os.environ.setdefault("NAVLOC_RATE_INFER_BURST", "1000000")
    os.environ.setdefault("NAVLOC_RATE_UPLOAD_PER_MIN", "100000000")
    os.environ.setdefault("NAVLOC_RATE_UPLOAD_BURST", "1000000")
    # The nets on a GPU run in torch; onnxruntime here has the CPU provider only.
    backend = args.backend or ("torch" if args.device != "cpu" else Settings().inference_backend)
    other = "torch" if backend == "onnx" else "onnx"
    data_dir = Path(tempfile.mkdtemp(prefix="navloc-bench-serve-"))
    try:
        world = setup(data_dir, served)
        frames = load_frames(served)
        result: dict[str, Any] = {
            "machine": facts,
            "git": git_state(),
            "requests_per_figure": n,
            "device": args.device,
            "backend": backend,
            "nets": "default" if served is default else "tiny",
            "served": {
                "world": served_world_facts(served),
                "frames": len(frames.jpeg),
                "jpeg_quality": JPEG_QUALITY,
                "frame_px": list(frames.rgb[0].shape[1::-1]),
            },
        }
        app = create_app(settings_for(world, backend))
        with serve_in_thread(app) as base_url:
            if args.device != "cpu":
                on_device(app, args.device)
            calls, base = warmed_up(world, frames, base_url, app)
            say(f"{len(calls.pairs)} guided (frame, destination) pairs; latency ({backend})")
            result["navigate_pairs"] = len(calls.pairs)
            result["latency"] = latency(calls, base, n, say)
            say(f"latency with {UPLOADS} uploads in flight")
            with uploads_in_flight(base_url, world) as uploads:
                loaded = latency(
                    calls, base, n, say, forward=False, routes=("localize", "navigate")
                )
            for name, row in loaded.items():
                idle = result["latency"][name]["http"]["p99_ms"]
                row["p99_vs_idle"] = round(row["http"]["p99_ms"] / idle, 3)
            result["under_uploads"] = {"uploads": UPLOADS, "done": uploads, "latency": loaded}
            say("CPU per request: where the time goes")
            result["cpu_per_request"] = where_it_goes(calls, base, max(20, n // 4))
            say("torch against onnxruntime")
            result["backends"] = backends(world, base, n, args.device)
        # The whole request with the other backend: what the default buys end to end.
        app = create_app(settings_for(world, other))
        with serve_in_thread(app) as base_url:
            if args.device != "cpu":
                on_device(app, args.device)
            other_calls = Calls(world, frames, base_url)
            other_calls.pairs = calls.pairs
            for _ in range(10):
                other_calls.localize()
                other_calls.navigate()
            other_base = Baselines(world, app.state.runtime, other_calls)
            say(f"latency ({other})")
            result[f"latency_{other}"] = latency(
                other_calls, other_base, n, say, routes=("localize", "navigate")
            )
        if args.nets == "both" and default is not None:
            say("the default nets: latency, CPU per request, backends")
            result["default_nets"] = nets_pass(default, backend, n, say, args.device)
        say("throughput, 1 and 2 workers")
        sessions = redis_answers(REDIS_URL)
        if sessions:
            import redis

            redis.Redis.from_url(REDIS_URL).flushdb()
        tp: dict[str, Any] = {
            "mode": "localize with sessions in Redis" if sessions else "localize, no sessions",
            "clients": CLIENTS,
            "store": "one SQLite file + one local blob folder for all workers",
            "backend": backend,
            "workers": {},
        }
        for workers in (1, 2):
            with uvicorn_workers(world, workers, backend, REDIS_URL if sessions else "") as url:
                tp["workers"][str(workers)] = throughput(world, frames, url, 2 * n, sessions)
        tp["rps_ratio_2_over_1"] = round(tp["workers"]["2"]["rps"] / tp["workers"]["1"]["rps"], 3)
        result["throughput"] = tp
        result["wall_s"] = round(time.monotonic() - t_start, 1)
        result["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
        print_tables(console, result)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        say(f"wrote {args.out}")
    finally:
        shutil.rmtree(data_dir, ignore_errors=True)


def nets_pass(
    served: Served, backend: str, n: int, say: Callable[[str], None], device: str
) -> dict[str, Any]:
    """Latency, CPU per request and backends on another served world (the default nets),
    in a fresh embedded database of its own, like the main run's."""
    data_dir = Path(tempfile.mkdtemp(prefix="navloc-bench-serve-nets-"))
    try:
        world = setup(data_dir, served)
        frames = load_frames(served)
        out: dict[str, Any] = {
            "served": {"world": served_world_facts(served), "frames": len(frames.jpeg)}
        }
        app = create_app(settings_for(world, backend))
        with serve_in_thread(app) as base_url:
            if device != "cpu":
                on_device(app, device)
            calls, base = warmed_up(world, frames, base_url, app)
            out["navigate_pairs"] = len(calls.pairs)
            out["latency"] = latency(calls, base, n, say)
            out["cpu_per_request"] = where_it_goes(calls, base, max(20, n // 4))
            out["backends"] = backends(world, base, n, device)
        return out
    finally:
        shutil.rmtree(data_dir, ignore_errors=True)


def served_world_facts(served: Served) -> dict[str, Any]:
    """The world and the two runs' configs, as trained."""
    out: dict[str, Any] = {"nodes": len(served.nodes)}
    world_json = served.prepared.parent / "world" / "world.json"
    if world_json.is_file():
        out["world"] = json.loads(world_json.read_text()).get("config")
    for kind, run in served.runs.items():
        config = json.loads((run / "config.json").read_text())
        out[kind] = {
            "task_options": {k: v for k, v in config["task_options"].items() if k != "manifest"},
            "steps": config.get("steps"),
            "serving": json.loads((run / "serving.json").read_text()),
        }
    return out


def on_device(app: Any, device: str) -> None:
    """The API's models on `device`: a fresh ModelCache there in the app's runtime (before
    any model is loaded), as app/main.py builds it."""
    from dataclasses import replace

    from app.runtime.models import ModelCache

    runtime: Runtime = app.state.runtime
    models = runtime.models
    cache = ModelCache(models.storage, models.root, models.backend, device=device)
    app.state.runtime = replace(runtime, models=cache)


if __name__ == "__main__":
    main()
