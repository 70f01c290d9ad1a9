"""A real frames folder (extract_frames on a real H.264 MP4) and labels file for ml.data tests."""

from pathlib import Path

import av
import numpy as np
import pytest

from ml.frames import FramesConfig, extract_frames

START_S = 1_700_000_000.0
SMALL = FramesConfig(rgb_sizes_px=((64, 36), (32, 18)), gray_size_px=(48, 27), shard_frames=8)


def _write_video(path: Path, n_frames: int, fps: int = 30) -> Path:
    """Frame i is flat gray at level 20 + 2 i, so a stored frame names its decoded frame."""
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=fps, options={"preset": "veryfast"})
        stream.width, stream.height, stream.pix_fmt = 64, 36, "yuv420p"
        for i in range(n_frames):
            rgb = np.full((36, 64, 3), 20 + 2 * i, dtype=np.uint8)
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return path


@pytest.fixture(scope="session")
def frames_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("frames")
    video = _write_video(root / "drive.mp4", n_frames=90)
    return extract_frames(SMALL, video, START_S, root / "frames")


def write_labels(path: Path, n: int) -> Path:
    """A labels.npz with every key of ml.data.record.LABEL_KEYS, one row per frame."""
    t_s = START_S + np.arange(n) / 10.0
    arrays = {
        "frame_index": np.arange(n),
        "t_s": t_s,
        "x_m": np.linspace(0.0, 30.0, n),
        "y_m": np.zeros(n),
        "lat_deg": np.full(n, 60.17),
        "lon_deg": np.full(n, 24.94),
        "heading_rad": np.zeros(n),
        "speed_mps": np.full(n, 10.0),
        "accel_mps2": np.zeros(n),
        "yaw_rate_radps": np.zeros(n),
        "segment": np.zeros(n, dtype=np.int64),
        "state_valid": np.ones(n, dtype=bool),
        "future_valid": np.ones(n, dtype=bool),
        "future_xy_m": np.zeros((n, 7, 2)),
        "future_speed_mps": np.full((n, 7), 10.0),
        "future_steering_rad": np.zeros((n, 7)),
    }
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
    return path
