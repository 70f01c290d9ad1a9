"""The demo's second half (issue 17): retrain through the API, evaluate, promote, then drive a
held-out drive through `/v1/localize` and `/v1/navigate` as a phone would, and write a report.

Everything goes through HTTP with the fleet's keys, as an admin and a driver would: the admin
asks for one localizer and one navigator on the area's active map, the worker trains and
scores them on the area's held-out drives, the admin promotes them; then the phone of a drive
the nets never saw sends its frames (JPEG, 5 per second) with a session id, and every few
seconds asks for guidance to a node ahead. The world's truth (poses.csv, per video frame) is
only read here, to score the answers: the report (report.html with its PNGs) shows the
predicted against the true path, the position error over time and the predicted 7 s
trajectories against the true future.
"""

import csv
import html
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import numpy.typing as npt
from rich.console import Console
from rich.progress import Progress

from app.client import api
from ml.geo import LocalFrame

FloatArray = npt.NDArray[np.float64]

SEND_FPS = 5.0  # the phone's localize rate: the navigator's 3 past frames lie on this grid
DRIVE_S = 60.0  # how much of the held-out drive the phone sends
NAVIGATE_EVERY_S = 3.0
PAST_OFFSETS_S = (0.7, 1.3, 2.0)  # newest first: ml.frames.FramesConfig's default, as trained
JPEG_QUALITY = 90
STEPS = 600  # per net: about 2 minutes each on 2 cores
TRAIN_TIMEOUT_S = 900.0


def train_configs(steps: int = STEPS) -> list[dict[str, Any]]:
    """The nets the demo trains: the paper's Ours2 localizer and its trajectory net, small."""
    return [
        {
            "kind": "localizer",
            "name": "demo-ours2",
            "task_options": {"method": "ours2", "saliency_steps": 40, "saliency_images": 64},
            "steps": steps,
            "batch_size": 16,
        },
        {
            "kind": "navigator",
            "name": "demo-ours",
            "task_options": {"method": "ours"},
            "steps": steps,
            "batch_size": 16,
        },
    ]


def _wait_job(
    base_url: str, key: str, job_id: str, progress: Progress, label: str
) -> dict[str, Any]:
    task = progress.add_task(label, total=1.0)
    deadline = time.monotonic() + TRAIN_TIMEOUT_S
    while time.monotonic() < deadline:
        job: dict[str, Any] = api(base_url, key, "GET", f"/v1/jobs/{job_id}")
        progress.update(task, completed=float(job.get("progress") or 0.0))
        if job["status"] not in ("queued", "running"):
            progress.update(task, completed=1.0)
            return job
        time.sleep(1.0)
    raise RuntimeError(f"{label}: job {job_id} did not end within {TRAIN_TIMEOUT_S:.0f} s")


def train_and_promote(
    base_url: str,
    admin_key: str,
    area_id: str,
    drive_ids: list[str],
    console: Console,
    steps: int = STEPS,
) -> list[dict[str, Any]]:
    """POST /v1/areas/{id}/train, wait for the training and evaluation jobs, promote each
    candidate; returns the promoted models as the API reads them."""
    body = {"configs": train_configs(steps), "drive_ids": drive_ids}
    queued = api(base_url, admin_key, "POST", f"/v1/areas/{area_id}/train", json=body)
    promoted = []
    with Progress(console=console) as progress:
        for model in queued["models"]:
            name = f"{model['kind']} {model['config_name']}"
            job = _wait_job(base_url, admin_key, model["train_job_id"], progress, f"train {name}")
            if job["status"] != "succeeded":
                raise RuntimeError(f"training {name} {job['status']}: {job.get('error')}")
            read = api(base_url, admin_key, "GET", f"/v1/models/{model['id']}")
            if read.get("eval_job_id"):
                _wait_job(base_url, admin_key, read["eval_job_id"], progress, f"evaluate {name}")
            promoted.append(
                api(
                    base_url,
                    admin_key,
                    "POST",
                    f"/v1/models/{model['id']}/promote",
                    json={"reason": "make demo"},
                )
            )
    return promoted


@dataclass
class Truth:
    """The world's pose per video frame (poses.csv), in a local frame of its own."""

    frame: LocalFrame
    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray

    @classmethod
    def read(cls, poses_csv: Path) -> "Truth":
        with poses_csv.open() as f:
            rows = list(csv.DictReader(f))
        lat = np.array([float(r["lat_deg"]) for r in rows])
        lon = np.array([float(r["lon_deg"]) for r in rows])
        frame = LocalFrame(float(lat.mean()), float(lon.mean()))
        x, y = frame.to_local(lat, lon)
        return cls(
            frame,
            np.array([float(r["t_s"]) for r in rows]),
            np.asarray(x, np.float64),
            np.asarray(y, np.float64),
            np.array([float(r["heading_rad"]) for r in rows]),
        )

    def at(self, t_s: float) -> tuple[float, float]:
        return float(np.interp(t_s, self.t_s, self.x_m)), float(np.interp(t_s, self.t_s, self.y_m))

    def ego(self, t_s: float, points_m: FloatArray) -> FloatArray:
        """Local points in the true car frame at t_s (x ahead, y left)."""
        heading = float(np.interp(t_s, self.t_s, np.unwrap(self.heading_rad)))
        c, s = math.cos(heading), math.sin(heading)
        d = points_m - np.array(self.at(t_s))
        return np.stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]), axis=1)


@dataclass
class DriveLog:
    """What the phone sent and got back, beside the truth (local metres of Truth.frame)."""

    t_s: list[float] = field(default_factory=list)
    true_xy_m: list[tuple[float, float]] = field(default_factory=list)
    pred_xy_m: list[tuple[float, float] | None] = field(default_factory=list)
    heading_err_deg: list[float] = field(default_factory=list)
    reasons: dict[str, int] = field(default_factory=dict)
    # Per /v1/navigate call: (t_s, predicted 7 points, true 7 points), local metres.
    trajectories: list[tuple[float, FloatArray, FloatArray]] = field(default_factory=list)
    # The same in the car frame (x ahead, y left): the navigator's own error, without the
    # localization's offset that the lat/lon points carry.
    ego_errors_m: list[float] = field(default_factory=list)
    routes: list[str] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)


def _frames(video: Path, every_s: float, until_s: float) -> list[tuple[float, bytes]]:
    """(video time, JPEG) every `every_s` seconds of the MP4, as the phone's camera gives them."""
    import av

    out: list[tuple[float, bytes]] = []
    next_t = 0.0
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            if frame.time is None or frame.time + 1e-6 < next_t:
                continue
            if frame.time > until_s:
                break
            bgr = frame.to_ndarray(format="bgr24")
            ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if ok:
                out.append((float(frame.time), jpeg.tobytes()))
            next_t += every_s
    return out


def _destination(doc: dict[str, Any], truth: Truth, t_s: float) -> str:
    """The map node nearest where the car really is 20 s after t_s: somewhere ahead."""
    map_frame = LocalFrame(doc["frame"]["origin_lat_deg"], doc["frame"]["origin_lon_deg"])
    lat, lon = truth.frame.to_wgs84(*truth.at(min(t_s + 20.0, float(truth.t_s[-1]))))
    x, y = map_frame.to_local(lat, lon)
    node = min(doc["nodes"], key=lambda n: math.hypot(n["x_m"] - float(x), n["y_m"] - float(y)))
    return str(node["id"])


def _local(truth: Truth, lat: float, lon: float) -> tuple[float, float]:
    x, y = truth.frame.to_local(lat, lon)
    return float(x), float(y)


def drive_held_out(
    base_url: str,
    driver_key: str,
    area_id: str,
    video: Path,
    truth: Truth,
    doc: dict[str, Any],
    console: Console,
) -> DriveLog:
    """Send the held-out drive's frames through /v1/localize (one session) and ask
    /v1/navigate every NAVIGATE_EVERY_S seconds; log the answers beside the truth."""
    log = DriveLog()
    frames = _frames(video, 1.0 / SEND_FPS, DRIVE_S)
    headers = {"Authorization": f"Bearer {driver_key}"}
    session = f"demo-{video.parent.name}"
    next_nav = 2.0  # the navigator needs 2 s of past frames in the session
    with (
        httpx.Client(base_url=base_url, headers=headers, timeout=120) as client,
        Progress(console=console) as progress,
    ):
        task = progress.add_task("driving the held-out drive (/v1/localize)", total=len(frames))
        for t_s, jpeg in frames:
            data = {"area_id": area_id, "session": session, "t_s": str(t_s)}
            files = {"frame": ("frame.jpg", jpeg, "image/jpeg")}
            resp, elapsed_ms = post_within_rate(client, "/v1/localize", data=data, files=files)
            log.latency_ms.append(elapsed_ms)
            resp.raise_for_status()
            body = resp.json()
            log.t_s.append(t_s)
            log.true_xy_m.append(truth.at(t_s))
            if body["localized"]:
                pos = body["position"]
                log.pred_xy_m.append(_local(truth, pos["lat"], pos["lon"]))
                true_heading = float(np.interp(t_s, truth.t_s, np.unwrap(truth.heading_rad)))
                pred_heading = math.radians(90.0 - float(body["heading_deg"]))
                diff = math.remainder(pred_heading - true_heading, 2 * math.pi)
                log.heading_err_deg.append(abs(math.degrees(diff)))
            else:
                log.pred_xy_m.append(None)
                log.reasons[body["reason"]] = log.reasons.get(body["reason"], 0) + 1
            if t_s >= next_nav and body["localized"]:
                next_nav = t_s + NAVIGATE_EVERY_S
                past = [_nearest(frames, t_s - offset) for offset in PAST_OFFSETS_S]
                _navigate(client, log, area_id, jpeg, past, t_s, truth, doc)
            progress.advance(task)
    return log


def post_within_rate(
    client: httpx.Client, url: str, max_waits: int = 60, **kwargs: Any
) -> tuple[httpx.Response, float]:
    """POST as a polite phone app does: on 429 wait Retry-After and send again. The demo
    sends a drive's frames faster than real time, so it meets the key's inference limit
    (NAVLOC_RATE_INFER_PER_S) that a phone at its frame rate never would. -> the answer and
    the latency of the request that got it (ms)."""
    for _ in range(max_waits):
        started = time.perf_counter()
        resp = client.post(url, **kwargs)
        elapsed_ms = (time.perf_counter() - started) * 1e3
        if resp.status_code != 429:
            return resp, elapsed_ms
        time.sleep(float(resp.headers.get("Retry-After", "1")))
    return resp, elapsed_ms


def _nearest(frames: list[tuple[float, bytes]], t_s: float) -> bytes:
    return min(frames, key=lambda f: abs(f[0] - t_s))[1]


def _navigate(
    client: httpx.Client,
    log: DriveLog,
    area_id: str,
    jpeg: bytes,
    past: list[bytes],
    t_s: float,
    truth: Truth,
    doc: dict[str, Any],
) -> None:
    """One /v1/navigate call with the frame and its 3 past frames in the request (the
    stateless form: a session's frames are on /v1/localize's clock)."""
    destination = _destination(doc, truth, t_s)
    files = [("frame", ("frame.jpg", jpeg, "image/jpeg"))] + [
        ("past", (f"past{k}.jpg", p, "image/jpeg")) for k, p in enumerate(past)
    ]
    resp, _ = post_within_rate(
        client, "/v1/navigate", data={"area_id": area_id, "destination": destination}, files=files
    )
    if resp.status_code != 200:
        log.routes.append(f"t={t_s:.1f} s to {destination}: {resp.json().get('detail')}")
        return
    body = resp.json()
    pred = np.array([_local(truth, p["lat"], p["lon"]) for p in body["trajectory"]])
    true = np.array([truth.at(t_s + p["t_s"]) for p in body["trajectory"]])
    log.trajectories.append((t_s, pred, true))
    pred_ego = np.array([(p["x_m"], p["y_m"]) for p in body["trajectory"]])
    log.ego_errors_m.append(float(np.mean(np.linalg.norm(pred_ego - truth.ego(t_s, true), axis=1))))
    route = body["route"]
    steps = ", ".join(
        f"{i['maneuver']} in {i['dist_m']:.0f} m" for i in route.get("instructions", [])
    )
    log.routes.append(
        f"t={t_s:.1f} s to {destination}: {route['length_m']:.0f} m, {steps or 'straight on'}; "
        f"speed {body['speed_mps'][0]:.1f} m/s"
    )


def summary(log: DriveLog) -> dict[str, Any]:
    """The report's headline numbers."""
    err = [
        math.dist(p, t) for p, t in zip(log.pred_xy_m, log.true_xy_m, strict=True) if p is not None
    ]
    ade = [float(np.mean(np.linalg.norm(p - t, axis=1))) for _, p, t in log.trajectories]
    fde = [float(np.linalg.norm(p[-1] - t[-1])) for _, p, t in log.trajectories]
    n = len(log.t_s)

    def stat(values: list[float], fn: Any) -> float | None:
        return round(float(fn(values)), 2) if values else None

    return {
        "frames": n,
        "response": round(len(err) / n, 3) if n else 0.0,
        "pos_mean_m": stat(err, np.mean),
        "pos_median_m": stat(err, np.median),
        "heading_median_deg": stat(log.heading_err_deg, np.median),
        "not_localized": log.reasons,
        "navigate_calls": len(log.trajectories),
        "ade_m": stat(ade, np.mean),
        "fde_m": stat(fde, np.mean),
        "ade_car_frame_m": stat(log.ego_errors_m, np.mean),
        "localize_p50_ms": stat(log.latency_ms, np.median),
    }


def _plots(log: DriveLog, out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    true = np.array(log.true_xy_m)
    pred = np.array([p if p is not None else (np.nan, np.nan) for p in log.pred_xy_m])
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(true[:, 0], true[:, 1], "k-", lw=2, label="true path")
    ax.plot(pred[:, 0], pred[:, 1], "o", ms=3, color="tab:red", label="/v1/localize")
    for k, (_, p, t) in enumerate(log.trajectories):
        ax.plot(
            t[:, 0], t[:, 1], "-", color="tab:green", alpha=0.7, label="true 7 s" if not k else None
        )
        ax.plot(
            p[:, 0],
            p[:, 1],
            "--",
            color="tab:blue",
            alpha=0.9,
            label="/v1/navigate 7 s" if not k else None,
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.legend(loc="best")
    ax.set_title("held-out drive: predicted against true")
    fig.tight_layout()
    fig.savefig(out_dir / "path.png", dpi=100)
    plt.close(fig)
    err = np.linalg.norm(pred - true, axis=1)
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(log.t_s, err, ".-")
    ax.set_xlabel("video time (s)")
    ax.set_ylabel("position error (m)")
    ax.set_title("/v1/localize error along the drive (gaps: no position)")
    fig.tight_layout()
    fig.savefig(out_dir / "error.png", dpi=100)
    plt.close(fig)
    return ["path.png", "error.png"]


def write_report(
    log: DriveLog, models: list[dict[str, Any]], out_dir: Path
) -> tuple[Path, dict[str, Any]]:
    """report.html (with its PNGs and summary.json) in out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = summary(log)
    (out_dir / "summary.json").write_text(json.dumps(figures, indent=2))
    images = _plots(log, out_dir)
    rows = "".join(
        f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(v))}</td></tr>"
        for k, v in figures.items()
    )
    model_rows = "".join(
        f"<tr><td>{html.escape(m['kind'])}</td><td>{html.escape(m['config_name'])}</td>"
        f"<td>v{m['version']}</td><td>{html.escape(m['state'])}</td>"
        f"<td>{html.escape(json.dumps(m.get('metrics') or {})[:300])}</td></tr>"
        for m in models
    )
    routes = "".join(f"<li>{html.escape(r)}</li>" for r in log.routes)
    pictures = "".join(f'<p><img src="{name}"></p>' for name in images)
    (out_dir / "report.html").write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>navloc demo</title></head>"
        "<body><h1>navloc demo: a held-out drive through /v1/localize and /v1/navigate</h1>"
        f"<h2>Headline</h2><table border=1>{rows}</table>"
        f"<h2>Models</h2><table border=1><tr><th>kind</th><th>config</th><th>version</th>"
        f"<th>state</th><th>metrics</th></tr>{model_rows}</table>"
        f"{pictures}<h2>Guidance</h2><ul>{routes}</ul></body></html>"
    )
    return out_dir / "report.html", figures
