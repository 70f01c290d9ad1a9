"""One simulated drive: what a phone uploads (MP4 + GPS + metadata) and, apart, its truth.

Layout written by `simulate_drive`:

    <upload_dir>/video.mp4       H.264, yuv420p, constant fps, creation_time = started_at
    <upload_dir>/gps.<ext>       GPX / NMEA / GPSLogger CSV / GeoJSON, on the GPS clock
    <upload_dir>/metadata.json   camera, started_at (ISO 8601 with zone), device_id, files
    <truth_dir>/poses.csv        per frame: t_s, pose (net frame + WGS84), speed, edge, flags
    <truth_dir>/truth.json       true clock offset, light, traffic, route, config

Ground truth never goes into the upload directory: the server must not see it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import queue
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime, timedelta, timezone
from fractions import Fraction
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ml.sim.phone_gps import GPS_WRITERS, GpsConfig, GpsSample, sample_gps, to_track
from ml.sim.render import CameraConfig, Renderer, light_for
from ml.sim.synthetic_video import DETERMINISTIC_X264_OPTIONS
from ml.sim.town import Town
from ml.sim.traffic import (
    VEHICLE_KINDS,
    EgoTrace,
    Traffic,
    TrafficConfig,
    VehiclesNow,
    run_traffic,
)

FloatArray = npt.NDArray[np.float64]
HELSINKI_SUMMER = timezone(timedelta(hours=3))
# Occluder test (issue 3 "truck directly ahead"): a truck or bus this close in the ego lane.
AHEAD_MAX_M = 15.0
AHEAD_HALF_WIDTH_M = 2.0


@dataclass(frozen=True)
class DriveConfig:
    index: int
    seed: int
    duration_s: float
    hour: float  # local time of day, drives light and window lighting
    overcast: float
    fog_density_per_m: float
    traffic: TrafficConfig
    camera: CameraConfig = field(default_factory=CameraConfig)
    gps: GpsConfig = field(default_factory=GpsConfig)
    gps_format: str = "gpx"
    day: str = "2026-06-15"
    device_id: str = "sim-phone-00"
    crf: int = 23

    def __post_init__(self) -> None:
        if self.gps_format not in GPS_WRITERS:
            raise ValueError(f"gps_format must be one of {sorted(GPS_WRITERS)}")
        if self.duration_s <= 0 or not 0 <= self.hour < 24:
            raise ValueError(f"invalid DriveConfig duration/hour: {self.duration_s}, {self.hour}")

    @property
    def started_at(self) -> datetime:
        base = datetime.fromisoformat(self.day).replace(tzinfo=HELSINKI_SUMMER)
        return base + timedelta(seconds=round(self.hour * 3600))


@dataclass(frozen=True)
class DriveResult:
    upload_dir: Path
    truth_dir: Path
    frame_count: int
    duration_s: float
    frames_md5: str  # md5 over the per-frame md5 hex digests, for determinism checks
    render_s: float
    encode_s: float


def _truck_ahead(x_m: float, y_m: float, heading_rad: float, v: VehiclesNow) -> bool:
    big = np.isin(v.kind, [i for i, k in enumerate(VEHICLE_KINDS) if k.name in ("truck", "bus")])
    dx, dy = v.x_m[big] - x_m, v.y_m[big] - y_m
    fwd = dx * math.cos(heading_rad) + dy * math.sin(heading_rad)
    lat = -dx * math.sin(heading_rad) + dy * math.cos(heading_rad)
    return bool(np.any((fwd > 0) & (fwd < AHEAD_MAX_M) & (np.abs(lat) < AHEAD_HALF_WIDTH_M)))


def rgb_to_yuv420p(img: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """(H, W, 3) RGB -> (3H/2, W) planar YUV 4:2:0 (BT.601), the layout PyAV reads flat.

    Converting with OpenCV instead of letting PyAV's swscale do it keeps the bitstream
    reproducible: swscale picks SIMD or C paths by buffer alignment and they round
    differently, so identical frames gave different MP4 bytes from run to run. OpenCV's
    colour conversions are bit-exact across its code paths.
    """
    import cv2

    out: npt.NDArray[np.uint8] = np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2YUV_I420), np.uint8)
    return out


class _Encoder:
    """H.264 encoding on its own thread, fed through a bounded queue.

    Render and encode then overlap on two cores.
    """

    def __init__(self, path: Path, cam: CameraConfig, started: datetime, crf: int) -> None:
        self._queue: queue.Queue[npt.NDArray[np.uint8] | None] = queue.Queue(maxsize=16)
        self._error: BaseException | None = None
        self._busy_s = 0.0
        self._args = (path, cam, started, crf)
        self._thread = threading.Thread(target=self._run, name="navloc-sim-encoder", daemon=True)
        self._thread.start()

    def put(self, img: npt.NDArray[np.uint8]) -> None:
        if self._error is not None:
            raise RuntimeError("video encoder failed") from self._error
        self._queue.put(img)

    def close(self) -> float:
        """Flush and wait; returns the seconds spent encoding."""
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            raise RuntimeError("video encoder failed") from self._error
        return self._busy_s

    def _run(self) -> None:
        try:
            self._encode()
        except BaseException as exc:  # re-raised on the caller's thread
            self._error = exc
            while self._queue.get() is not None:
                pass

    def _encode(self) -> None:
        import time

        import av

        path, cam, started, crf = self._args
        rate = Fraction(cam.fps).limit_denominator(1001)
        with av.open(str(path), mode="w", format="mp4") as container:
            container.metadata["creation_time"] = started.astimezone(UTC).strftime(
                "%Y-%m-%dT%H:%M:%S.000000Z"
            )
            stream = container.add_stream(
                "libx264", rate=rate, options=DETERMINISTIC_X264_OPTIONS | {"crf": str(crf)}
            )
            stream.width, stream.height, stream.pix_fmt = cam.width_px, cam.height_px, "yuv420p"
            # One keyframe per second, like phones.
            stream.codec_context.gop_size = max(1, round(rate))
            # PyAV otherwise asks FFmpeg for automatic threading, overriding "threads" above.
            stream.codec_context.thread_count = 1
            stream.codec_context.thread_type = "NONE"
            index = 0
            while (img := self._queue.get()) is not None:
                t0 = time.perf_counter()
                frame = av.VideoFrame.from_ndarray(rgb_to_yuv420p(img), format="yuv420p")
                frame.pts = index
                container.mux(stream.encode(frame))
                index += 1
                self._busy_s += time.perf_counter() - t0
            container.mux(stream.encode(None))


def camera_pitch_rad(
    t_s: FloatArray, speed_mps: FloatArray, rng: np.random.Generator
) -> FloatArray:
    """Phone pitch on its mount: the body dives when braking, squats when accelerating
    (~0.25 deg per m/s^2), and the road shakes it a little more the faster the car goes."""
    accel = np.gradient(speed_mps, t_s) if len(t_s) > 1 else np.zeros_like(t_s)
    phase = rng.uniform(0, 2 * math.pi, size=2)
    shake = 0.0015 * np.sin(2 * math.pi * 1.7 * t_s + phase[0]) + 0.001 * np.sin(
        2 * math.pi * 3.1 * t_s + phase[1]
    )
    pitch: FloatArray = np.radians(0.25) * np.clip(accel, -4, 4) + shake * np.clip(
        speed_mps / 10, 0, 1.5
    )
    return pitch


@dataclass(frozen=True)
class _Rendered:
    frame_md5: list[str]
    truck_ahead: list[bool]
    render_s: float
    encode_s: float


def _render_video(
    town: Town,
    traffic: Traffic,
    poses: tuple[FloatArray, ...],
    config: DriveConfig,
    video_path: Path,
    on_frame: Callable[[int, int], None] | None,
) -> _Rendered:
    """Render every frame, encode it on the side, and write video_path atomically."""
    import time

    t_frames, x, y, heading, pitch = poses
    n_frames = len(t_frames)
    renderer = Renderer(town, config.camera, seed=0)
    renderer.set_light(light_for(config.hour, config.overcast, config.fog_density_per_m))
    part = video_path.with_name(video_path.name + ".part")
    encoder = _Encoder(part, config.camera, config.started_at, config.crf)
    frame_md5: list[str] = []
    ahead: list[bool] = []
    render_s = 0.0
    try:
        for i in range(n_frames):
            t0 = time.perf_counter()
            vehicles = traffic.at(float(t_frames[i]))
            img = renderer.render(
                float(x[i]), float(y[i]), float(heading[i]), vehicles, float(pitch[i])
            )
            render_s += time.perf_counter() - t0
            frame_md5.append(hashlib.md5(img.data).hexdigest())
            ahead.append(_truck_ahead(float(x[i]), float(y[i]), float(heading[i]), vehicles))
            encoder.put(img)
            if on_frame is not None:
                on_frame(i + 1, n_frames)
    finally:
        encode_s = encoder.close()
        renderer.release()
    os.replace(part, video_path)
    return _Rendered(frame_md5, ahead, render_s, encode_s)


def _write_gps_and_metadata(
    town: Town, ego: EgoTrace, config: DriveConfig, offset_s: float, upload_dir: Path
) -> GpsSample:
    """The phone's GPS file (on its own clock) and the upload's metadata.json."""
    rng = np.random.default_rng([config.seed, 2])
    gps = sample_gps(
        ego.t_s,
        ego.x_m,
        ego.y_m,
        ego.heading_rad,
        ego.speed_mps,
        config.started_at.timestamp(),
        offset_s,
        config.gps,
        rng,
    )
    lon, lat = town.to_lonlat(gps.x_m, gps.y_m)
    writer, gps_name = GPS_WRITERS[config.gps_format]
    (upload_dir / gps_name).write_bytes(writer(to_track(gps, lon, lat)))
    metadata = {
        "camera": config.camera.to_json(),
        "started_at": config.started_at.isoformat(),
        "device_id": config.device_id,
        "video_file": "video.mp4",
        "gps_file": gps_name,
        "gps_format": config.gps_format,
    }
    (upload_dir / "metadata.json").write_text(json.dumps(metadata, indent=2) + "\n")
    return gps


def _write_truth(
    town: Town,
    ego: EgoTrace,
    poses: tuple[FloatArray, ...],
    speed: FloatArray,
    rendered: _Rendered,
    gps: GpsSample,
    truth: dict[str, object],
    truth_dir: Path,
) -> None:
    t_frames, x, y, heading, pitch = poses
    edge_idx = np.clip(np.searchsorted(ego.t_s, t_frames), 0, len(ego.edge_id) - 1)
    lon, lat = town.to_lonlat(x, y)
    rows = [
        "frame,t_s,x_m,y_m,lat_deg,lon_deg,heading_rad,speed_mps,pitch_rad,edge_id,"
        "truck_ahead,frame_md5"
    ]
    for i in range(len(t_frames)):
        rows.append(
            f"{i},{t_frames[i]:.6f},{x[i]:.3f},{y[i]:.3f},{lat[i]:.8f},{lon[i]:.8f},"
            f"{heading[i]:.5f},{speed[i]:.3f},{pitch[i]:.5f},{ego.edge_id[edge_idx[i]]},"
            f"{int(rendered.truck_ahead[i])},{rendered.frame_md5[i]}"
        )
    (truth_dir / "poses.csv").write_text("\n".join(rows) + "\n")
    gps_rows = ["t_gps_s,x_m,y_m,true_x_m,true_y_m"]
    for i in range(len(gps.t_gps_s)):
        gps_rows.append(
            f"{gps.t_gps_s[i]:.3f},{gps.x_m[i]:.3f},{gps.y_m[i]:.3f},"
            f"{gps.true_x_m[i]:.3f},{gps.true_y_m[i]:.3f}"
        )
    (truth_dir / "gps_truth.csv").write_text("\n".join(gps_rows) + "\n")
    # truth.json last: its presence marks the drive complete (see load_done_drive).
    tmp = truth_dir / "truth.json.part"
    tmp.write_text(json.dumps(truth, indent=2) + "\n")
    os.replace(tmp, truth_dir / "truth.json")


def simulate_drive(
    town: Town,
    roads: list[int],
    config: DriveConfig,
    upload_dir: Path,
    truth_dir: Path,
    on_frame: Callable[[int, int], None] | None = None,
) -> DriveResult:
    """Run traffic, render and encode the video, sample the GPS; write both directories.

    Idempotent: a drive whose truth.json records the same config is returned as is.
    """
    done = load_done_drive(config, roads, upload_dir, truth_dir)
    if done is not None:
        return done
    upload_dir.mkdir(parents=True, exist_ok=True)
    truth_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(config.seed)
    ego, traffic = run_traffic(town, roads, config.duration_s, config.traffic)
    cam = config.camera
    n_frames = max(1, math.floor(min(config.duration_s, ego.duration_s) * cam.fps))
    t_frames = np.arange(n_frames) / cam.fps
    x, y, heading, speed = ego.at(t_frames)
    poses = (t_frames, x, y, heading, camera_pitch_rad(t_frames, speed, rng))
    rendered = _render_video(town, traffic, poses, config, upload_dir / "video.mp4", on_frame)
    offset_s = float(rng.uniform(-config.gps.max_clock_offset_s, config.gps.max_clock_offset_s))
    gps = _write_gps_and_metadata(town, ego, config, offset_s, upload_dir)
    frames_md5 = hashlib.md5("".join(rendered.frame_md5).encode()).hexdigest()
    truth: dict[str, object] = {
        "true_clock_offset_s": offset_s,
        "offset_meaning": (
            "GPS clock minus video clock: a fix at t_gps shows the car at video time t_gps - offset"
        ),
        "video_start_unix_s": config.started_at.timestamp(),
        "frame_count": n_frames,
        "duration_s": n_frames / cam.fps,
        "frames_md5": frames_md5,
        "truck_ahead_share": float(np.mean(rendered.truck_ahead)),
        "route_roads": roads,
        "render_s": round(rendered.render_s, 3),
        "encode_s": round(rendered.encode_s, 3),
        "config": _config_json(config),
    }
    _write_truth(town, ego, poses, speed, rendered, gps, truth, truth_dir)
    return DriveResult(
        upload_dir,
        truth_dir,
        n_frames,
        n_frames / cam.fps,
        frames_md5,
        rendered.render_s,
        rendered.encode_s,
    )


def load_done_drive(
    config: DriveConfig, roads: list[int], upload_dir: Path, truth_dir: Path
) -> DriveResult | None:
    """The finished drive for this exact config and route, or None (then simulate it)."""
    path = truth_dir / "truth.json"
    if not path.exists() or not (upload_dir / "video.mp4").exists():
        return None
    truth = json.loads(path.read_text())
    same = truth.get("config") == json.loads(json.dumps(_config_json(config)))
    if not same or truth.get("route_roads") != roads:
        return None
    return DriveResult(
        upload_dir,
        truth_dir,
        int(truth["frame_count"]),
        float(truth["duration_s"]),
        str(truth["frames_md5"]),
        float(truth.get("render_s", 0.0)),
        float(truth.get("encode_s", 0.0)),
    )


def _config_json(config: DriveConfig) -> dict[str, object]:
    data = asdict(config)
    data["started_at"] = config.started_at.isoformat()
    return data
