"""ml.frames: one streaming decode pass into memmap shards, read back by FrameStore.

The videos here are real H.264 MP4s whose every frame is flat gray at a level that names the
frame (20 + 3 * (index % 70)), so a stored frame can be traced back to the decoded frame it
came from, and the 'past' frames can be checked by time and by content.
"""

from __future__ import annotations

import json
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from ml import frames as frames_mod
from ml.data.frames import FrameStore, read_decode_stats
from ml.frames import FramesConfig, extract_frames
from ml.sim.synthetic_video import write_test_video

START_S = 1_700_000_000.0
LEVEL_PERIOD = 70  # > 2 s of frames at 30 fps, so the levels in any past window are distinct


def _level(index: int) -> int:
    return 20 + 3 * (index % LEVEL_PERIOD)


def _frame_of_level(level: float, near: int) -> int:
    """The frame index with this level closest to `near` (levels repeat every 70 frames)."""
    k = round((level - 20) / 3)
    return min(
        (k + LEVEL_PERIOD * j for j in range(-2, near // LEVEL_PERIOD + 3)),
        key=lambda i: abs(i - near),
    )


def write_level_video(path: Path, pts_ms: list[int], size: tuple[int, int] = (96, 54)) -> Path:
    """Flat frames at _level(i), at the given presentation times (ms): VFR, gaps allowed."""
    w, h = size
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=30, options={"preset": "veryfast"})
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.codec_context.time_base = Fraction(1, 1000)
        for i, t_ms in enumerate(pts_ms):
            rgb = np.full((h, w, 3), _level(i), dtype=np.uint8)
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts, frame.time_base = t_ms, Fraction(1, 1000)
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return path


def cfr_ms(n: int, fps: float = 30.0) -> list[int]:
    return [round(i * 1000 / fps) for i in range(n)]


SMALL = FramesConfig(rgb_sizes_px=((64, 36), (32, 18)), gray_size_px=(48, 27))


@pytest.fixture(scope="module")
def level_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_level_video(tmp_path_factory.mktemp("v") / "levels.mp4", cfr_ms(300))


@pytest.fixture(scope="module")
def store(level_video: Path, tmp_path_factory: pytest.TempPathFactory) -> FrameStore:
    out = extract_frames(SMALL, level_video, START_S, tmp_path_factory.mktemp("f") / "frames")
    return FrameStore(out)


def test_round_trip_shapes_times_and_stats(store: FrameStore) -> None:
    assert len(store) == 100  # 10 of 30 fps over 10 s
    rgb, past, t_s = store[0]
    assert rgb.shape == (36, 64, 3) and rgb.dtype == np.uint8
    assert past.shape == (3, 27, 48) and past.dtype == np.uint8
    # Frame times are the container's pts plus the start time; sampled every 3rd frame.
    np.testing.assert_allclose(store.t_s - START_S, np.arange(100) * 0.1, atol=1e-3)
    np.testing.assert_array_equal(store.frame_no, np.arange(100) * 3)
    assert t_s == store.t_s[0]
    s = store.stats
    assert (s.frames_decoded, s.frames_sampled, s.corrupt_packets) == (300, 100, 0)
    assert s.width_px == 96 and s.codec == "h264" and s.mean_fps == pytest.approx(30, rel=1e-3)
    assert read_decode_stats(store.root) == s
    assert len(store.motion()) > 0  # the sync signals came out of the same pass


def test_rgb_is_the_sampled_frame(store: FrameStore) -> None:
    for i in (0, 1, 37, 99):
        rgb, _, _ = store[i]
        assert abs(float(rgb.mean()) - _level(int(store.frame_no[i]))) <= 2


def test_past_gray_frames_are_the_right_ones_by_time_and_content(store: FrameStore) -> None:
    offsets = np.asarray(SMALL.past_offsets_s)
    for i in range(len(store)):
        _, past, t_s = store[i]
        for k, offset_s in enumerate(offsets):
            if not store.past_valid[i, k]:
                # Only before the video's start (plus half a sample of tolerance).
                assert t_s - offset_s < START_S - 0.04
                assert not past[k].any()
                continue
            j = int(store.past_idx[i, k])
            assert abs(store.gray_t_s[j] - (t_s - offset_s)) <= 1 / 60 + 1e-6
            want = round((store.gray_t_s[j] - START_S) * 30)
            got = _frame_of_level(float(past[k].mean()), want)
            assert got == want, (i, k)
    assert store.past_valid[20:].all()
    # The default offsets sit on the 10 fps grid, so past frames are sampled frames: compact.
    assert store.stats.gray_frames_stored <= len(store)


def test_random_access_matches_sequential_and_negative_index(store: FrameStore) -> None:
    seq = [store[i] for i in range(len(store))]
    order = np.random.default_rng(0).permutation(len(store))
    for i in order[:40]:
        rgb, past, t_s = store[int(i)]
        np.testing.assert_array_equal(rgb, seq[i][0])
        np.testing.assert_array_equal(past, seq[i][1])
        assert t_s == seq[i][2]
    np.testing.assert_array_equal(store[-1][0], seq[-1][0])
    with pytest.raises(IndexError):
        store[len(store)]


def test_second_resolution_and_unknown_size(store: FrameStore) -> None:
    small = FrameStore(store.root, rgb_size_px=(32, 18))
    rgb, _, _ = small[5]
    assert rgb.shape == (18, 32, 3)
    assert abs(float(rgb.mean()) - _level(int(store.frame_no[5]))) <= 2
    with pytest.raises(KeyError):
        FrameStore(store.root, rgb_size_px=(320, 180))


def test_shards_split_and_read_back(level_video: Path, tmp_path: Path) -> None:
    config = FramesConfig(rgb_sizes_px=((64, 36),), gray_size_px=(48, 27), shard_frames=16)
    s = FrameStore(extract_frames(config, level_video, START_S, tmp_path / "f"))
    assert len(list((s.root / "rgb_64x36").iterdir())) == 7  # ceil(100 / 16)
    for i in (0, 15, 16, 99):
        assert abs(float(s[i][0].mean()) - _level(int(s.frame_no[i]))) <= 2


def test_variable_frame_rate_and_gap(tmp_path: Path) -> None:
    # Jittery phone timestamps, then a 1.5 s gap (dropped frames / paused recording).
    rng = np.random.default_rng(1)
    pts = [round(i * 33.3667 + rng.uniform(-4, 4)) for i in range(60)]
    pts += [pts[-1] + 1500 + round(i * 33.3667) for i in range(60)]
    video = write_level_video(tmp_path / "vfr.mp4", pts)
    s = FrameStore(extract_frames(SMALL, video, START_S, tmp_path / "f"))
    # Times are exactly pts * time_base + start (to the container's 1/16000 s time base).
    np.testing.assert_allclose(s.t_s - START_S, np.asarray(pts)[s.frame_no] / 1000, atol=1e-4)
    steps = np.diff(s.t_s)
    assert steps.min() > 0.06 and np.median(steps) == pytest.approx(0.1, abs=0.02)
    assert s.stats.max_frame_gap_s == pytest.approx(1.5, abs=0.01)
    assert s.stats.frames_decoded == 120
    # Past frames that would come from across the gap are marked invalid and zero.
    far = np.nan_to_num(np.abs(s.past_dt_s), nan=9.0) > 0.05
    assert far.any() and not s.past_valid[far].any()
    i, k = np.argwhere(far & (s.past_idx >= 0))[0]
    assert not s[int(i)][1][k].any()
    assert s.past_valid[~far].all()


def test_idempotent_skip_and_rebuild_on_other_inputs(level_video: Path, tmp_path: Path) -> None:
    out = tmp_path / "f"
    progress: list[tuple[int, float]] = []
    extract_frames(SMALL, level_video, START_S, out, lambda n, t: progress.append((n, t)))
    assert [n for n, _ in progress] == [300]
    assert progress[0][1] == pytest.approx(299 / 30, abs=1e-3)
    meta = out / "meta.json"
    stamp = meta.stat().st_mtime_ns
    assert extract_frames(SMALL, level_video, START_S, out) == out
    assert meta.stat().st_mtime_ns == stamp  # skipped: same video bytes, start and config
    extract_frames(SMALL, level_video, START_S + 1.0, out)  # another start time: rebuilt
    assert FrameStore(out).start_s == START_S + 1.0
    assert json.loads(meta.read_text())["start_s"] == START_S + 1.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]  # nothing left beside it


def test_crash_leaves_no_half_result(
    level_video: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "f"
    extract_frames(SMALL, level_video, START_S, out)
    before = FrameStore(out)[7][0].copy()
    calls = {"n": 0}
    real_add = frames_mod._Pass.add

    def crashing_add(self: frames_mod._Pass, frame: av.VideoFrame) -> None:
        calls["n"] += 1
        if calls["n"] == 150:
            raise RuntimeError("simulated crash mid-pass")
        real_add(self, frame)

    monkeypatch.setattr(frames_mod._Pass, "add", crashing_add)
    with pytest.raises(RuntimeError, match="simulated crash"):
        extract_frames(SMALL, level_video, START_S + 5.0, out)
    # The old complete result is untouched and nothing half-written is left around.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]
    assert FrameStore(out).start_s == START_S
    np.testing.assert_array_equal(FrameStore(out)[7][0], before)
    calls["n"] = 0
    with pytest.raises(RuntimeError):
        extract_frames(SMALL, level_video, START_S, tmp_path / "g")
    assert not (tmp_path / "g").exists()


def test_refuses_to_replace_a_foreign_directory(level_video: Path, tmp_path: Path) -> None:
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "precious.txt").write_text("not frames")
    with pytest.raises(FileExistsError):
        extract_frames(SMALL, level_video, START_S, tmp_path / "f")
    assert (tmp_path / "f" / "precious.txt").exists()


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        FramesConfig(sample_fps=0)
    with pytest.raises(ValueError):
        FramesConfig(rgb_sizes_px=())
    with pytest.raises(ValueError):
        FramesConfig(gray_size_px=(4, 4))
    with pytest.raises(ValueError):
        FramesConfig(past_offsets_s=(0.0,))
    with pytest.raises(ValueError):
        FramesConfig(shard_frames=0)


# VmHWM, not ru_maxrss: Linux carries ru_maxrss across fork + exec, so a child would report
# the (bigger) pytest parent's peak and the comparison would pass vacuously.
_RSS_CHILD = """
import sys
from pathlib import Path
from ml.frames import FramesConfig, extract_frames
extract_frames(FramesConfig(), Path(sys.argv[1]), 0.0, Path(sys.argv[2]))
lines = Path("/proc/self/status").read_text().splitlines()
print(next(int(line.split()[1]) for line in lines if line.startswith("VmHWM")) // 1024)
"""


def _peak_rss_mb(video: Path, out: Path) -> int:
    done = subprocess.run(
        [sys.executable, "-c", _RSS_CHILD, str(video), str(out)],
        check=True,
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    return int(done.stdout.split()[-1])


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_memory_is_bounded_by_the_pass_not_the_video(tmp_path: Path) -> None:
    short = write_test_video(tmp_path / "short.mp4", width_px=320, height_px=180, duration_s=4)
    long = write_test_video(tmp_path / "long.mp4", width_px=320, height_px=180, duration_s=36)
    rss_short = _peak_rss_mb(short, tmp_path / "fs")
    rss_long = _peak_rss_mb(long, tmp_path / "fl")
    # 9x the frames (360 sampled RGB frames, 60 MB written) must not grow the process.
    stored_mb = sum(f.stat().st_size for f in (tmp_path / "fl").rglob("*.u8")) / 1e6
    assert stored_mb > 60
    print("peak RSS MB short/long:", rss_short, rss_long)
    assert 50 < rss_short < 400, rss_short  # a real figure, not an inherited one
    assert rss_long - rss_short < 25, (rss_short, rss_long)


def _quadrant_video(path: Path, rotation_deg: int) -> Path:
    """Top-left quadrant bright, the rest dark, with a display rotation in the container."""
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=30, options={"preset": "veryfast"})
        stream.width, stream.height, stream.pix_fmt = 64, 36, "yuv420p"
        stream.set_display_rotation(rotation_deg)
        for i in range(30):
            rgb = np.zeros((36, 64, 3), dtype=np.uint8)
            rgb[:18, :32] = 200
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return path


def test_upside_down_phone_is_turned_back(tmp_path: Path) -> None:
    video = _quadrant_video(tmp_path / "r180.mp4", 180)
    s = FrameStore(extract_frames(SMALL, video, START_S, tmp_path / "f"))
    assert abs(s.stats.rotation_deg) == 180
    rgb, _, _ = s[0]
    assert rgb[27:, 48:].mean() > 150 and rgb[:9, :16].mean() < 50  # bright corner moved


def test_portrait_video_is_refused_cleanly(tmp_path: Path) -> None:
    video = _quadrant_video(tmp_path / "r90.mp4", 90)
    with pytest.raises(frames_mod.FramesError) as info:
        extract_frames(SMALL, video, START_S, tmp_path / "f")
    assert info.value.code == "portrait_video"
    assert list(tmp_path.iterdir()) == [video]
