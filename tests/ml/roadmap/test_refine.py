"""ml.roadmap.refine: corrections per drive, their file, and labels moved by them."""

import numpy as np
import pytest

from ml.annotate import AnnotateConfig, annotate_track
from ml.geo import LocalFrame
from ml.roadmap.refine import (
    MAX_EXTRAPOLATION_S,
    DriveCorrection,
    clip_passes,
    corrections_npz,
    drive_corrections,
    load_corrections,
    refine_labels,
)
from ml.track import Track

AREA = LocalFrame(60.17, 24.94)


def _straight_track(bias_m: tuple[float, float]) -> Track:
    """120 s east at 10 m/s, 1 Hz, no noise, every fix off by bias_m (area frame)."""
    t = np.arange(0.0, 120.0)
    lat, lon = AREA.to_wgs84(10.0 * t + bias_m[0], np.full(t.size, bias_m[1]))
    nan = np.full(t.size, np.nan)
    return Track(1.8e9 + t, lat, lon, nan, nan, nan, nan, "csv")


def test_correction_known_only_near_its_samples() -> None:
    corr = DriveCorrection(np.array([0.0, 10.0, 100.0]), np.array([[1.0, 0], [3.0, 0], [5.0, 0]]))
    err, known = corr.at([5.0, 10.0, 50.0, 100.0 + MAX_EXTRAPOLATION_S + 1])
    np.testing.assert_allclose(err[:2, 0], [2.0, 3.0])
    assert known.tolist() == [True, True, False, False]
    assert (err[~known] == 0).all()


def test_drive_corrections_join_pieces_in_time_order_and_round_trip() -> None:
    t1, t2 = np.arange(50.0, 60.0, 0.1), np.arange(0.0, 10.0, 0.1)
    xy1, xy2 = np.zeros((t1.size, 2)), np.ones((t2.size, 2))
    corr = drive_corrections(
        ["d1", "d1", "d2"],
        [t1, t2, t2],
        [xy1 + np.array([2.0, -1.0]), xy2, xy2],
        [xy1, xy2 - 0.5, xy2],
        smooth_s=0.0,
    )
    assert sorted(corr) == ["d1", "d2"]
    np.testing.assert_array_equal(corr["d1"].t_s, np.concatenate((t2, t1)))
    np.testing.assert_allclose(corr["d1"].at([5.0, 55.0])[0], [[0.5, 0.5], [2.0, -1.0]])
    back, frame = load_corrections(corrections_npz(corr, AREA))
    assert frame == AREA and sorted(back) == ["d1", "d2"]
    np.testing.assert_allclose(back["d1"].err_m, corr["d1"].err_m, atol=1e-6)


def test_smoothing_keeps_a_constant_error() -> None:
    t = np.arange(0.0, 60.0, 0.1)
    xy = np.zeros((t.size, 2))
    corr = drive_corrections(["d"], [t], [xy + np.array([3.0, 1.0])], [xy])["d"]
    np.testing.assert_allclose(corr.err_m, np.tile([3.0, 1.0], (t.size, 1)), atol=1e-9)


def test_refine_labels_takes_the_error_off_in_another_frame() -> None:
    bias = (4.0, -3.0)
    track = _straight_track(bias)
    label_frame = LocalFrame.for_track(track)  # the drive's own frame, not the area's
    t = np.arange(track.t_s[0], track.t_s[-1], 0.5)
    labels, _ = annotate_track(track, t, AnnotateConfig(), label_frame)
    dense = np.arange(track.t_s[0], track.t_s[-1] + 0.05, 0.1)
    corr = DriveCorrection(dense, np.tile(bias, (dense.size, 1)).astype(float))
    out = refine_labels(labels, label_frame, corr, AREA)
    ok = labels["state_valid"]
    assert out["map_refined"][ok].all() and not out["map_refined"][~ok].any()
    x0, y0 = AREA.to_local(labels["lat_deg"][ok], labels["lon_deg"][ok])
    x1, y1 = AREA.to_local(out["lat_deg"][ok], out["lon_deg"][ok])
    np.testing.assert_allclose(x0 - x1, bias[0], atol=1e-3)
    np.testing.assert_allclose(y0 - y1, bias[1], atol=1e-3)
    # x, y stay in the label frame and agree with the new lat/lon there.
    lx, ly = label_frame.to_local(out["lat_deg"][ok], out["lon_deg"][ok])
    np.testing.assert_allclose(out["x_m"][ok], lx, atol=1e-6)
    np.testing.assert_allclose(out["y_m"][ok], ly, atol=1e-6)
    for name in ("heading_rad", "future_xy_m", "future_speed_mps", "future_steering_rad"):
        np.testing.assert_array_equal(out[name], labels[name])
    assert np.isnan(out["x_m"][~ok]).all()
    # The input is not modified.
    x_again, _ = AREA.to_local(labels["lat_deg"][ok], labels["lon_deg"][ok])
    np.testing.assert_array_equal(x_again, x0)


def test_clip_passes_splits_a_pass_that_leaves_the_box() -> None:
    t = np.arange(0.0, 30.0)
    x = np.concatenate((np.arange(10.0), np.full(10, 50.0), np.arange(10.0)))
    pieces = clip_passes([(t, np.stack((x, np.zeros(30)), axis=1))], (0.0, -1.0, 20.0, 1.0))
    assert [p[0].tolist() for p in pieces] == [t[:10].tolist(), t[20:].tolist()]


def test_local_frame_round_trips_its_dict() -> None:
    assert LocalFrame.from_dict(AREA.to_dict()) == AREA
    with pytest.raises(ValueError, match="tmerc"):
        LocalFrame.from_dict({"proj": "utm"})
