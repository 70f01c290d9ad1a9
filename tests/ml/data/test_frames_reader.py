"""ml.data.frames: the reader stays light (no decoder, no optical flow) and reads the writer's
output."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from ml.data.frames import FrameStore, read_decode_stats

REPO = Path(__file__).resolve().parents[3]
HEAVY = ("cv2", "av", "torch", "scipy", "ml.sync", "ml.motion", "ml.frames", "ml.video")


def _imported(statement: str) -> set[str]:
    """Modules a fresh interpreter imports for statement, from -X importtime's report."""
    done = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", statement],
        check=True,
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    names = {
        line.rsplit("|", 1)[-1].strip()
        for line in done.stderr.splitlines()
        if line.startswith("import time:") and "|" in line
    }
    assert "numpy" in names, done.stderr[-2000:]  # the report was parsed
    return names


def test_reading_frames_imports_no_decoder_and_no_optical_flow() -> None:
    names = _imported(
        "import ml.data.frames, ml.data.record, ml.data.splits, ml.data.labels, ml.data.cache"
    )
    heavy = sorted(n for n in names if n in HEAVY or n.split(".")[0] in HEAVY)
    assert heavy == []


def test_reader_reads_the_writers_folder(frames_dir: Path) -> None:
    store = FrameStore(frames_dir)
    assert len(store) == 30  # 3 s at 30 fps, sampled at 10 fps
    rgb, past, t_s = store[10]
    assert rgb.shape == (36, 64, 3) and past.shape == (3, 27, 48)
    assert t_s == store.t_s[10]
    # Frame i of the video is flat at 20 + 2 i: the sample is the decoded frame it names.
    assert abs(float(rgb.mean()) - (20 + 2 * int(store.frame_no[10]))) < 3
    assert read_decode_stats(frames_dir) == store.stats
    assert store.stats.frames_decoded == 90
    # Shards of 8 frames: frame 10 is the second shard's third; both sizes are readable.
    assert sorted(p.name for p in (frames_dir / "rgb_64x36").iterdir())[:2] == [
        "00000.u8",
        "00001.u8",
    ]
    assert FrameStore(frames_dir, rgb_size_px=(32, 18))[10][0].shape == (18, 32, 3)


def test_motion_is_loaded_on_demand(frames_dir: Path) -> None:
    series = FrameStore(frames_dir).motion()
    assert len(series.t_s) > 0 and np.all(np.diff(series.t_s) > 0)
