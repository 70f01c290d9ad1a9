"""ml.sync: video-GPS clock offset from optical flow against GPS heading rate and speed.

The drives are rendered here with known camera motion (a pinhole camera over a textured
ground plane under a textured panorama, 160x90, 30 fps, real H.264), run through the same
single pass as production (`ml.frames.extract_frames`), and matched with a 1 Hz GPS track of
the same motion carrying a known clock offset and sigma = 4 m Gauss-Markov position noise.

Bounds: at sigma = 4 m and bearings from the noisy fixes, a 40 s drive holds only ~6 turns;
the spread of the estimate there is ~0.2 s (bench/annotate_video.py measures it over seeds,
and reaches the issue's 0.1 s on drives of minutes). So the test asserts 0.1 s where the GPS
carries enough information for it (sigma = 1 m) and a looser 0.5 s at sigma = 4 m.
"""

from __future__ import annotations

import csv
import math
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from ml.data.frames import FrameStore
from ml.frames import FramesConfig, extract_frames
from ml.gps import track_from_mp4
from ml.motion import MotionConfig, MotionSeries
from ml.sim.synthetic import SyntheticMotion, synthetic_motion, synthetic_track
from ml.sim.synthetic_video import render_synthetic_video
from ml.sync import SyncConfig, apply_offset, estimate_offset
from ml.track import Track
from tests.conftest import SHARED_DATA

GOPRO_DIR = SHARED_DATA / "gopro_gpmf_walk"
START_S = 1_700_000_000.0
# Only the flow is needed here; small RGB keeps the pass quick.
CONFIG = FramesConfig(rgb_sizes_px=((64, 36),), gray_size_px=(160, 90))


def _drive(tmp: Path, seed: int, video_s: float, kind: str) -> tuple[SyntheticMotion, MotionSeries]:
    motion = synthetic_motion(seed, video_s=video_s, kind=kind)  # type: ignore[arg-type]
    video = render_synthetic_video(tmp / f"{kind}{seed}.mp4", motion, seed=seed)
    return motion, FrameStore(
        extract_frames(CONFIG, video, START_S, tmp / f"f_{kind}{seed}")
    ).motion()


@pytest.fixture(scope="module")
def curvy(tmp_path_factory: pytest.TempPathFactory) -> tuple[SyntheticMotion, MotionSeries]:
    return _drive(tmp_path_factory.mktemp("curvy"), seed=0, video_s=40.0, kind="curvy")


def test_flow_yaw_and_speed_proxies_follow_the_true_motion(
    curvy: tuple[SyntheticMotion, MotionSeries],
) -> None:
    motion, series = curvy
    assert len(series) == pytest.approx(400, abs=2)  # 10 Hz over 40 s
    true_yaw = np.interp(series.t_s - START_S, motion.t_s, motion.yaw_rate_rps)
    true_speed = np.interp(series.t_s - START_S, motion.t_s, motion.speed_mps)
    assert np.corrcoef(true_yaw, series.yaw_rate_rps)[0, 1] > 0.98
    # The field of view is known here, so the yaw proxy is a yaw rate in rad/s.
    gain = np.polyfit(true_yaw, series.yaw_rate_rps, 1)[0]
    assert 0.8 < gain < 1.25
    assert np.corrcoef(true_speed, series.speed_proxy_ps)[0, 1] > 0.85


@pytest.mark.parametrize(
    ("offset_s", "sigma_m", "bound_s"),
    [(1.7, 1.0, 0.1), (-3.2, 1.0, 0.1), (1.7, 4.0, 0.5), (-3.2, 4.0, 0.5)],
)
def test_offset_recovered_and_applied(
    curvy: tuple[SyntheticMotion, MotionSeries], offset_s: float, sigma_m: float, bound_s: float
) -> None:
    motion, series = curvy
    track = synthetic_track(motion, START_S, offset_s, seed=0, sigma_m=sigma_m)
    result = estimate_offset(series, track)
    assert abs(result.offset_s - offset_s) < bound_s, result
    assert result.confident, result.reason
    assert result.peak_corr > 0.8 and "yaw" in result.signals
    # The jackknife error bar is honest: the true error is within a few of it.
    assert abs(result.offset_s - offset_s) < 4 * result.offset_std_s + 0.05
    np.testing.assert_allclose(apply_offset(series.t_s, result), series.t_s + result.offset_s)
    assert result.to_json()["applied_offset_s"] == result.offset_s


def test_offset_from_positions_only(curvy: tuple[SyntheticMotion, MotionSeries]) -> None:
    """A GPX without bearing or speed: headings come from the chords between fixes."""
    motion, series = curvy
    full = synthetic_track(motion, START_S, 0.8, seed=0, sigma_m=1.0)
    nan = np.full(len(full), np.nan)
    bare = Track(full.t_s, full.lat_deg, full.lon_deg, nan, nan, nan, nan, "gpx")
    result = estimate_offset(series, bare)
    assert abs(result.offset_s - 0.8) < 0.15 and result.confident, result


def test_offset_outside_the_window_is_not_trusted(
    curvy: tuple[SyntheticMotion, MotionSeries],
) -> None:
    motion, series = curvy
    track = synthetic_track(motion, START_S, 1.7, seed=0, sigma_m=1.0)
    result = estimate_offset(series, track, SyncConfig(search_s=1.0))
    assert not result.confident
    assert apply_offset(series.t_s, result) is not series.t_s
    np.testing.assert_array_equal(apply_offset(series.t_s, result), series.t_s)


@pytest.mark.parametrize("kind", ["straight", "still"])
def test_no_motion_signal_gives_low_confidence(tmp_path: Path, kind: str) -> None:
    motion, series = _drive(tmp_path, seed=3, video_s=15.0, kind=kind)
    result = estimate_offset(series, synthetic_track(motion, START_S, 1.7, seed=3))
    assert not result.confident and result.reason
    assert result.applied_offset_s == 0.0
    np.testing.assert_array_equal(apply_offset(series.t_s, result), series.t_s)


def test_too_short_a_track_is_flagged(curvy: tuple[SyntheticMotion, MotionSeries]) -> None:
    motion, series = curvy
    track = synthetic_track(motion, START_S, 0.0, seed=0)
    t = track
    short = Track(
        t.t_s[:5], t.lat_deg[:5], t.lon_deg[:5], t.alt_m[:5], t.speed_mps[:5],
        t.bearing_deg[:5], t.accuracy_m[:5], "csv",
    )  # fmt: skip
    result = estimate_offset(series, short)
    assert not result.confident and "GPS fixes" in result.reason


def test_configs_validate() -> None:
    with pytest.raises(ValueError):
        SyncConfig(step_s=0.1)
    with pytest.raises(ValueError):
        SyncConfig(search_s=0)
    with pytest.raises(ValueError):
        MotionConfig(hfov_deg=5)
    with pytest.raises(ValueError):
        MotionConfig(far_rows=(0.2, 0.7))


def _gopro_video_start_s(name: str) -> float:
    """UTC of the video's pts 0 from the telemetry: median of GPSU - packet pts over packets
    after the first (the first GPSU of a recording is stale: 1.43 s early on the MAX file)."""
    first_pts_by_gpsu: dict[str, float] = {}
    with (GOPRO_DIR / f"{name}_gps.csv").open() as fh:
        for row in csv.DictReader(fh):
            first_pts_by_gpsu.setdefault(row["gpsu_utc_packet"], float(row["t_video_s"]))
    starts = []
    for gpsu, pts_s in list(first_pts_by_gpsu.items())[1:]:
        whole, frac = gpsu.split(".")
        utc = datetime.strptime(whole, "%y%m%d%H%M%S").replace(tzinfo=UTC)
        starts.append(utc.timestamp() + float("0." + frac) - pts_s)
    return float(np.median(starts))


@pytest.mark.skipif(not GOPRO_DIR.is_dir(), reason="shared GoPro samples absent")
@pytest.mark.parametrize("name", ["gopro_hero7_walk", "gopro_max_heromode_walk"])
def test_gopro_walk_end_to_end(tmp_path: Path, name: str) -> None:
    """Real camera, embedded GPS (GPMF), pedestrian: frames + sync run end to end.

    With the video start taken from the telemetry packets' GPSU the true offset is ~0 (to
    the camera's GPS latency). Walking is hard: ~1.5 m/s, small turns, a bobbing camera, and
    ~10 s give ~10 fixes at 1 Hz spacing, below the speed a car's motion signal needs: both
    walks are flagged "no motion signal" (no turns, no speed changes above the walking
    threshold) and nothing is applied. The test pins exactly that, so a sync that starts
    to apply an offset to a walk, or fails another way, shows.
    """
    video = GOPRO_DIR / f"{name}.mp4"
    track = track_from_mp4(video)
    assert track is not None
    start_s = _gopro_video_start_s(name)
    store = FrameStore(extract_frames(FramesConfig(), video, start_s, tmp_path / "f"))
    stats = store.stats
    assert stats.width_px == 848 and stats.corrupt_packets == 0
    assert stats.frames_sampled == pytest.approx(stats.frames_decoded / 3, abs=2)
    assert store[len(store) - 1][0].shape == (180, 320, 3)
    result = estimate_offset(store.motion(), track, SyncConfig(min_speed_mps=1.0))  # walking
    assert not result.confident, result
    assert result.reason.startswith("no motion signal"), result
    assert (result.applied_offset_s, result.pairs) == (0.0, 0)


def test_baselines_never_span_a_dropout() -> None:
    """A loop during a 6 s dropout: the short-way heading step across it would be wrong, so
    no yaw-rate baseline may include that step (short ones on either side stay)."""
    from ml.sync import _rates

    t = np.concatenate([np.arange(0.0, 10.0), np.arange(16.0, 26.0)])
    heading = np.concatenate([np.zeros(10), np.full(10, math.radians(270.0))])
    samples = _rates(t, heading, np.full(t.size, 10.0), max_gap_s=2.5, lags=5)
    spans_gap = (samples.a_s < 10.0) & (samples.b_s >= 16.0)
    assert spans_gap.any()
    assert np.all(~np.isfinite(samples.value[spans_gap]) | (samples.weight[spans_gap] == 0))
    inside = ~spans_gap
    assert np.all(np.isfinite(samples.value[inside]) & (samples.weight[inside] > 0))
