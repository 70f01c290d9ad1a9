"""The whole annotation step on a real GoPro MP4 with embedded GPS."""

import json
from pathlib import Path

import numpy as np
import pytest

from ml.data.frames import FrameStore
from ml.drive_annotation import FIGURE, LABELS, REPORT, DriveAnnotationConfig, annotate_drive
from ml.gps import track_from_mp4
from tests.conftest import SHARED_DATA

HERO7 = SHARED_DATA / "gopro_gpmf_walk" / "gopro_hero7_walk.mp4"


@pytest.fixture(scope="module")
def annotated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not HERO7.is_file():
        pytest.skip("../shared/data is not present")
    track = track_from_mp4(HERO7)
    assert track is not None
    out = tmp_path_factory.mktemp("ann") / "drive"
    config = DriveAnnotationConfig().with_camera(hfov_deg=118)
    return annotate_drive(config, HERO7, track, float(track.t_s[0]), out)


def test_outputs_are_complete(annotated: Path) -> None:
    report = json.loads((annotated / REPORT).read_text())
    labels = np.load(annotated / LABELS)
    store = FrameStore(annotated / "frames")
    # 11.7 s of video sampled at 10 fps.
    assert 110 <= len(store) <= 120
    assert labels["t_s"].shape == (len(store),)
    assert labels["future_xy_m"].shape == (len(store), 7, 2)
    assert report["frames"]["frames_decoded"] == 352
    assert set(report["sync"]) >= {"offset_s", "confident", "applied_offset_s"}
    # A 10 s walk has no 7 s future past its end for most frames; the mask says so.
    assert labels["future_valid"].sum() < len(store)
    assert (annotated / FIGURE).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rerun_with_the_same_inputs_is_skipped(annotated: Path) -> None:
    track = track_from_mp4(HERO7)
    assert track is not None
    before = (annotated / REPORT).stat().st_mtime_ns
    config = DriveAnnotationConfig().with_camera(hfov_deg=118)
    annotate_drive(config, HERO7, track, float(track.t_s[0]), annotated)
    assert (annotated / REPORT).stat().st_mtime_ns == before
