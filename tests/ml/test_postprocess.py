"""Dot / half-dot decoding and Ours3 (projection + causal time smoothing) on hand-made data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ml.evaluate.localization import heading_errors_deg, position_errors_m
from ml.poly import fit_poly
from ml.postprocess import (
    Estimates,
    SmoothConfig,
    decode_dot,
    decode_frame,
    decode_frames,
    decode_heading,
    find_blobs,
    project_and_smooth,
    project_onto_map,
)
from ml.roadmap.graph import Intersection, NodeIndex, RoadId
from ml.roadmap.map import RoadMap, Segment
from ml.roadmap.project import MapProjector
from ml.roadmap.raster import AreaRaster
from tests.ml import junction

R = 10.0  # dot radius (px)


def _disc(
    shape: tuple[int, int], col: float, row: float, radius: float, value: float = 1.0
) -> np.ndarray:
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    return value * (np.hypot(cols - col, rows - row) <= radius)


def _half(
    shape: tuple[int, int], col: float, row: float, radius: float, heading_rad: float
) -> np.ndarray:
    """The half of the disc towards heading_rad (CCW from east; rows go south)."""
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    ahead = (cols - col) * math.cos(heading_rad) - (rows - row) * math.sin(heading_rad)
    return _disc(shape, col, row, radius) * (ahead > 1e-9)  # the diameter: neither side


SHAPE = (90, 160)


def test_decode_dot_centre_is_the_weighted_centroid() -> None:
    p = _disc(SHAPE, 60.0, 40.0, R, 0.9)
    assert decode_dot(p, R) == pytest.approx((60.0, 40.0), abs=1e-9)
    # Higher probabilities on the right half pull the weighted centre right.
    skew = p * np.where(np.arange(SHAPE[1])[None, :] > 60, 1.0, 0.6)
    col, row = decode_dot(skew, R)  # type: ignore[misc]
    assert col > 61.0
    assert row == pytest.approx(40.0, abs=1e-9)


def test_decode_dot_area_limits() -> None:
    # The perfect dot is pi 10^2 = 314 px: 25 % is 79 px (radius 5), 175 % 550 px (13.2).
    assert decode_dot(_disc(SHAPE, 60, 40, 4.0), R) is None  # 49 px: too small
    assert decode_dot(_disc(SHAPE, 60, 40, 6.0), R) is not None  # 113 px
    assert decode_dot(_disc(SHAPE, 60, 40, 13.0), R) is not None  # 529 px
    assert decode_dot(_disc(SHAPE, 60, 40, 14.0), R) is None  # 613 px: too large
    # Below the threshold there is no blob at all.
    assert decode_dot(_disc(SHAPE, 60, 40, R, 0.4), R) is None
    assert decode_dot(np.zeros(SHAPE), R) is None


def test_decode_dot_two_blobs_the_most_confident_wins() -> None:
    a = _disc(SHAPE, 30, 30, R, 0.6)
    b = _disc(SHAPE, 120, 60, R, 0.95)
    assert decode_dot(a + b, R) == pytest.approx((120.0, 60.0))
    # An invalid (too large) blob with more mass loses to a valid one.
    big = _disc(SHAPE, 40, 45, 16.0, 1.0)
    assert decode_dot(big + _disc(SHAPE, 130, 45, R, 0.7), R) == pytest.approx((130.0, 45.0))
    blobs = find_blobs(big + _disc(SHAPE, 130, 45, R, 0.7), math.pi * R**2)
    assert [b.valid for b in blobs] == [False, True]


@pytest.mark.parametrize("heading_deg", [30.0, 120.0, -150.0, -60.0, 0.0, 90.0, 180.0, -90.0])
def test_decode_heading_all_quadrants(heading_deg: float) -> None:
    h = math.radians(heading_deg)
    dot = _disc(SHAPE, 80.0, 45.0, R)
    half = _half(SHAPE, 80.0, 45.0, R, h)
    got = decode_heading(dot, half, R)
    assert got is not None
    assert heading_errors_deg([got], [h])[0] < 3.0
    # Through a grid (rows south, 0.5 px per m): the same angle in the map frame.
    grid = AreaRaster(np.zeros(SHAPE, np.uint8), 100.0, 200.0, 0.5)
    got_grid = decode_heading(dot, half, R, grid)
    assert got_grid is not None
    assert heading_errors_deg([got_grid], [got])[0] < 1e-6


def test_decode_heading_none_without_half_dot_or_dot() -> None:
    dot = _disc(SHAPE, 80.0, 45.0, R)
    assert decode_heading(dot, np.zeros(SHAPE), R) is None
    assert decode_heading(np.zeros(SHAPE), _half(SHAPE, 80, 45, R, 0.0), R) is None
    # A half-dot far from the dot belongs to something else.
    assert decode_heading(dot, _half(SHAPE, 20, 20, R, 0.0), R) is None


def test_decode_frame_in_metres() -> None:
    grid = AreaRaster(np.zeros(SHAPE, np.uint8), 100.0, 200.0, 0.5)
    e = decode_frame(_disc(SHAPE, 60, 40, R), _half(SHAPE, 60, 40, R, math.pi / 2), grid, R)
    assert (e.x_m, e.y_m) == pytest.approx((220.0, 120.0))
    assert e.valid and e.heading_valid
    assert e.heading_rad == pytest.approx(math.pi / 2, abs=0.05)
    none = decode_frame(np.zeros(SHAPE), None, grid, R)
    assert not none.valid and math.isnan(none.x_m)
    seq = decode_frames(np.stack([_disc(SHAPE, 60, 40, R), np.zeros(SHAPE)]), None, grid, R)
    assert seq.valid.tolist() == [True, False]
    assert seq.heading_valid.tolist() == [False, False]


# --------------------------------------------------------------------------- Ours3


def _curve_map() -> tuple[RoadMap, Segment]:
    """One curved road: y = 0.004 x^2 for x in 0 ... 200 m, as a polynomial of arc length."""
    x = np.linspace(0.0, 200.0, 2001)
    xy = np.stack((x, 0.004 * x**2), axis=1)
    d = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))))
    length = float(d[-1])
    poly = fit_poly(d, xy, 9, t0_s=length / 2, scale_s=length / 2)
    seg = Segment(RoadId("P", "Q"), length, poly, 1, d.size)
    nodes = NodeIndex.build([Intersection("P", -10, 0, 8), Intersection("Q", 210, 170, 8)])
    return RoadMap(nodes, {seg.seg_id: seg}), seg


def test_projection_puts_points_on_the_segment() -> None:
    rm, seg = _curve_map()
    d = np.array([20.0, 100.0, 180.0])
    truth = seg.xy_m(d)
    normal = np.stack((-seg.tangent(d)[:, 1], seg.tangent(d)[:, 0]), axis=1)
    est = Estimates.from_arrays(truth + 3.0 * normal)
    out = project_onto_map(est, rm, MapProjector.build(rm))
    assert np.max(position_errors_m(out.xy_m, truth)) < 0.05
    t = seg.tangent(d)
    assert np.max(heading_errors_deg(out.heading_rad, np.arctan2(t[:, 1], t[:, 0]))) < 0.5


def test_project_and_smooth_on_a_known_curve() -> None:
    rm, seg = _curve_map()
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 20.0, 0.2)
    d = 10.0 * t  # 10 m/s
    truth = seg.xy_m(d)
    tang = seg.tangent(d)
    true_h = np.arctan2(tang[:, 1], tang[:, 0])
    noisy = truth + rng.normal(0.0, 4.0, truth.shape)
    valid = rng.random(t.size) > 0.3  # a third of the frames without a dot
    valid[:3] = True
    noisy_h = true_h + rng.normal(0.0, math.radians(8.0), t.size)
    est = Estimates(
        np.where(valid[:, None], noisy, np.nan),
        np.where(valid, noisy_h, np.nan),
        valid,
        valid.copy(),
    )
    out = project_and_smooth(t, est, rm)  # the defaults: a line over 4 s (SmoothConfig)
    assert out.valid.all() and out.heading_valid.all()  # 100 % response
    raw_err = position_errors_m(noisy[valid], truth[valid]).mean()
    err = position_errors_m(out.xy_m, truth)
    assert err.mean() < 0.5 * raw_err
    assert err[~valid].mean() < 0.5 * raw_err  # the filled frames too
    assert np.median(heading_errors_deg(out.heading_rad, true_h)) < 2.0
    # Why the default is a line: a causal parabola over a short window, read at its end,
    # passes on more of the noise (SmoothConfig's docstring).
    parabola = project_and_smooth(t, est, rm, SmoothConfig(window_s=2.0, degree=2))
    assert position_errors_m(parabola.xy_m, truth).mean() > err.mean()


def test_project_and_smooth_is_causal() -> None:
    rm, seg = _curve_map()
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 10.0, 0.2)
    xy = seg.xy_m(10.0 * t) + rng.normal(0.0, 2.0, (t.size, 2))
    full = project_and_smooth(t, Estimates.from_arrays(xy), rm)
    # Changing the future leaves the past as it was.
    later = xy.copy()
    later[30:] += 25.0
    cut = project_and_smooth(t, Estimates.from_arrays(later), rm)
    np.testing.assert_array_equal(full.xy_m[:30], cut.xy_m[:30])


def test_project_and_smooth_takes_the_direction_the_car_drives() -> None:
    """On a two-way road, points between the lanes moving west land on the westbound one."""
    rm = junction.road_map()
    t = np.arange(0.0, 5.0, 0.2)
    xy = np.stack((-20.0 - 8.0 * t, np.full(t.size, 1.5)), axis=1)
    out = project_and_smooth(t, Estimates.from_arrays(xy), rm)
    projector = MapProjector.build(rm)
    names = {projector.seg_ids[int(k)] for k in out.segment[3:]}  # type: ignore[index]
    assert names == {junction.BA}
    assert np.allclose(out.heading_rad[3:], math.pi, atol=0.01) or np.allclose(
        np.abs(out.heading_rad[3:]), math.pi, atol=0.01
    )


def test_project_and_smooth_no_response_at_all() -> None:
    rm, _ = _curve_map()
    n = 5
    est = Estimates(
        np.full((n, 2), np.nan), np.full(n, np.nan), np.zeros(n, bool), np.zeros(n, bool)
    )
    out = project_and_smooth(np.arange(n, dtype=float), est, rm)
    assert not out.valid.any()
