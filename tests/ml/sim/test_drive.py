"""Simulated drives end to end: files, video, motion plausibility, determinism."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from ml.gps import parse_gps
from ml.sim.render import CameraConfig, Renderer, light_for
from ml.sim.town import Town
from ml.sim.world import simulate_world
from tests.ml.sim.conftest import TINY


def _poses(world_dir: Path, name: str) -> dict[str, np.ndarray]:
    with (world_dir / "truth" / name / "poses.csv").open() as f:
        rows = list(csv.DictReader(f))
    cols = ("t_s", "x_m", "y_m", "heading_rad", "speed_mps")
    out = {c: np.array([float(r[c]) for r in rows]) for c in cols}
    out["edge_id"] = np.array([r["edge_id"] for r in rows])
    return out


def _drives(world_dir: Path) -> list[str]:
    return sorted(p.name for p in (world_dir / "uploads").iterdir())


def test_upload_dir_has_exactly_what_a_phone_sends(world_dir: Path) -> None:
    for name in _drives(world_dir):
        files = {p.name for p in (world_dir / "uploads" / name).iterdir()}
        meta = json.loads((world_dir / "uploads" / name / "metadata.json").read_text())
        assert files == {"video.mp4", "metadata.json", meta["gps_file"]}
        assert set(meta["camera"]) == {"fps", "width_px", "height_px", "hfov_deg", "mount_height_m"}
        assert meta["started_at"].endswith("+03:00")
        assert meta["device_id"]
    split = json.loads((world_dir / "split.json").read_text())
    assert sorted(split["train"] + split["test"]) == _drives(world_dir)
    assert split["test"]


def test_gps_files_parse_and_sit_near_the_truth(world_dir: Path, town: Town) -> None:
    for name in _drives(world_dir):
        meta = json.loads((world_dir / "uploads" / name / "metadata.json").read_text())
        truth = json.loads((world_dir / "truth" / name / "truth.json").read_text())
        track = parse_gps((world_dir / "uploads" / name / meta["gps_file"]).read_bytes())
        assert len(track) >= 15
        assert abs(truth["true_clock_offset_s"]) <= 3.0
        poses = _poses(world_dir, name)
        t_video = track.t_s - truth["true_clock_offset_s"] - truth["video_start_unix_s"]
        x, y = town.to_xy(track.lon_deg, track.lat_deg)
        inside = (t_video >= 0) & (t_video <= poses["t_s"][-1])
        tx = np.interp(t_video[inside], poses["t_s"], poses["x_m"])
        ty = np.interp(t_video[inside], poses["t_s"], poses["y_m"])
        assert np.median(np.hypot(x[inside] - tx, y[inside] - ty)) < 15.0


def test_mp4_decodes_at_the_right_fps_and_frame_count(world_dir: Path) -> None:
    for name in _drives(world_dir):
        truth = json.loads((world_dir / "truth" / name / "truth.json").read_text())
        path = world_dir / "uploads" / name / "video.mp4"
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            assert stream.codec_context.name == "h264"
            assert float(stream.average_rate) == pytest.approx(30.0)
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        assert len(frames) == truth["frame_count"] == (20 * 30)
        assert frames[0].shape == (TINY.height_px, TINY.width_px, 3)
        cap = cv2.VideoCapture(str(path))
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0)
        count = 0
        while cap.read()[0]:
            count += 1
        assert count == truth["frame_count"]


def test_motion_is_physically_plausible(world_dir: Path, town: Town) -> None:
    for name in _drives(world_dir):
        p = _poses(world_dir, name)
        dt = np.diff(p["t_s"])
        accel = np.diff(p["speed_mps"]) / dt
        yaw_rate = np.diff(p["heading_rad"]) / dt
        lateral = p["speed_mps"][1:] * yaw_rate
        assert np.max(np.abs(accel)) <= 4.0
        assert np.max(np.abs(lateral)) <= 4.0
        limits = np.array(
            [town.edges[e].speed_limit_mps if e in town.edges else np.inf for e in p["edge_id"]]
        )
        # The limit in force around the car: SUMO applies a lane's limit at the front bumper,
        # the pose is the (smoothed) centre, so the previous second's limit still counts.
        window = 30
        padded = np.concatenate([np.full(window - 1, limits[0]), limits])
        recent = np.lib.stride_tricks.sliding_window_view(padded, window).max(axis=1)
        assert np.all(p["speed_mps"] <= recent * 1.1)
        # Position and speed agree (no teleports): distance moved ~ integral of speed.
        moved = np.hypot(np.diff(p["x_m"]), np.diff(p["y_m"]))
        assert np.max(moved / dt) <= np.max(p["speed_mps"]) * 1.1 + 0.5
        assert p["speed_mps"].max() > 2.0  # it actually drives


def test_frames_are_not_degenerate(town: Town) -> None:
    """At noon, looking down a road: sky on top, grey road at the bottom, facades between."""
    cam = CameraConfig(width_px=160, height_px=90)
    renderer = Renderer(town, cam)
    renderer.set_light(light_for(12.0, 0.0, 0.001))
    road = max(town.roads, key=lambda r: r.length_m)
    a, b = road.shape_m[0], road.shape_m[1]
    heading = float(np.arctan2(b[1] - a[1], b[0] - a[0]))
    img = renderer.render(float(a[0]), float(a[1]), heading, None).astype(np.float64)
    renderer.release()
    top, bottom = img[:22].reshape(-1, 3), img[-10:, 60:100].reshape(-1, 3)
    assert np.mean(top[:, 2] > top[:, 0] + 30) > 0.1  # blue sky above the street
    assert np.mean(top[:, 2] > top[:, 0] + 30) < 0.9  # and facades beside it
    assert np.mean(np.abs(bottom[:, 0] - bottom[:, 2])) < 15  # grey asphalt
    middle = img[25:55]
    assert middle.std() > 20  # structure, not a flat fill
    assert len(np.unique(img.astype(np.uint8).reshape(-1, 3), axis=0)) > 200


def test_same_seed_same_bytes(world_dir: Path, town: Town, tmp_path: Path) -> None:
    again = tmp_path / "again"
    simulate_world(TINY, again, town=town)
    for name in _drives(world_dir):
        for rel in ("uploads/{}/metadata.json", "truth/{}/poses.csv", "uploads/{}/video.mp4"):
            a = (world_dir / rel.format(name)).read_bytes()
            b = (again / rel.format(name)).read_bytes()
            assert hashlib.md5(a).hexdigest() == hashlib.md5(b).hexdigest(), rel
        meta = json.loads((world_dir / "uploads" / name / "metadata.json").read_text())
        gps = meta["gps_file"]
        assert (world_dir / "uploads" / name / gps).read_bytes() == (
            again / "uploads" / name / gps
        ).read_bytes()


def test_rerun_skips_finished_drives(world_dir: Path, town: Town) -> None:
    videos = sorted((world_dir / "uploads").glob("*/video.mp4"))
    before = [p.stat().st_mtime_ns for p in videos]
    results = simulate_world(TINY, world_dir, town=town)
    assert [p.stat().st_mtime_ns for p in videos] == before
    assert [r.frame_count for r in results] == [600, 600]
