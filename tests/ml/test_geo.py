"""ml.geo: local frame round trips, axes, headings and ego-frame transforms."""

import math

import numpy as np
import pytest
from pyproj import Geod

from ml.geo import (
    LocalFrame,
    angle_diff_rad,
    bearing_deg_to_heading_rad,
    ego_to_world,
    heading_rad_to_bearing_deg,
    path_length_m,
    world_to_ego,
    wrap_angle_rad,
)
from ml.track import Track

ORIGIN = (44.4268, 26.1025)


def test_round_trip_under_a_millimetre() -> None:
    frame = LocalFrame(*ORIGIN)
    rng = np.random.default_rng(0)
    x = rng.uniform(-30_000, 30_000, 2000)
    y = rng.uniform(-30_000, 30_000, 2000)
    lat, lon = frame.to_wgs84(x, y)
    x2, y2 = frame.to_local(lat, lon)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 1e-3
    lat2, lon2 = frame.to_wgs84(x2, y2)
    x3, y3 = frame.to_local(lat2, lon2)
    assert np.max(np.hypot(x3 - x, y3 - y)) < 1e-3


def test_axes_are_east_north_metres() -> None:
    frame = LocalFrame(*ORIGIN)
    x0, y0 = frame.to_local(ORIGIN[0], ORIGIN[1])
    assert abs(float(x0)) < 1e-6 and abs(float(y0)) < 1e-6
    geod = Geod(ellps="WGS84")
    lon_e, lat_e, _ = geod.fwd(ORIGIN[1], ORIGIN[0], 90.0, 5000.0)  # 5 km east
    lon_n, lat_n, _ = geod.fwd(ORIGIN[1], ORIGIN[0], 0.0, 5000.0)  # 5 km north
    xe, ye = frame.to_local(lat_e, lon_e)
    xn, yn = frame.to_local(lat_n, lon_n)
    # Along the central meridian the scale is exactly 1; 5 km east it is 1 + 3e-7.
    assert float(xn) == pytest.approx(0.0, abs=1e-6) and float(yn) == pytest.approx(
        5000.0, abs=0.01
    )
    assert float(xe) == pytest.approx(5000.0, abs=0.01) and abs(float(ye)) < 2.0  # geodesic curves


def test_vectorised_shapes() -> None:
    frame = LocalFrame(*ORIGIN)
    lat = np.full((3, 4), ORIGIN[0]) + np.arange(12).reshape(3, 4) * 1e-4
    lon = np.full((3, 4), ORIGIN[1])
    x, y = frame.to_local(lat, lon)
    assert x.shape == (3, 4) and y.shape == (3, 4) and x.dtype == np.float64


def test_for_track_centres_on_centroid_and_validates() -> None:
    t = 1.7e9 + np.arange(3.0)
    lat = np.array([10.0, 10.001, 10.002])
    lon = np.array([20.0, 20.001, 20.002])
    nan = np.full(3, np.nan)
    track = Track(t, lat, lon, nan, nan, nan, nan, "csv")
    frame = LocalFrame.for_track(track)
    assert frame.origin_lat_deg == pytest.approx(10.001)
    assert frame.origin_lon_deg == pytest.approx(20.001)
    across = LocalFrame.for_points([0.0, 0.0], [179.5, -179.5])
    assert abs(abs(across.origin_lon_deg) - 180.0) < 1e-9  # not 0: the circular mean
    assert frame.to_dict()["origin_lat_deg"] == pytest.approx(10.001)
    with pytest.raises(ValueError):
        LocalFrame(89.0, 0.0)
    with pytest.raises(ValueError):
        LocalFrame(float("nan"), 0.0)


def test_heading_bearing_conversions() -> None:
    assert bearing_deg_to_heading_rad(0.0) == pytest.approx(math.pi / 2)  # north
    assert bearing_deg_to_heading_rad(90.0) == pytest.approx(0.0)  # east
    assert bearing_deg_to_heading_rad(180.0) == pytest.approx(-math.pi / 2)
    assert abs(float(bearing_deg_to_heading_rad(270.0))) == pytest.approx(math.pi)
    bearings = np.random.default_rng(1).uniform(0, 360, 1000)
    back = heading_rad_to_bearing_deg(bearing_deg_to_heading_rad(bearings))
    assert np.max(np.abs((back - bearings + 180) % 360 - 180)) < 1e-9
    assert np.all((back >= 0) & (back < 360))
    assert np.isnan(bearing_deg_to_heading_rad(np.nan))


def test_wrap_and_diff() -> None:
    a = np.linspace(-20, 20, 401)
    w = wrap_angle_rad(a)
    assert np.all((w >= -math.pi) & (w < math.pi))
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
    assert float(angle_diff_rad(math.radians(179), math.radians(-179))) == pytest.approx(
        math.radians(-2)
    )


def test_ego_frame_forward_left() -> None:
    # Facing north at (100, 50): 10 m north is straight ahead, 10 m west is to the left.
    f, left = world_to_ego([100.0, 90.0], [60.0, 50.0], 100.0, 50.0, math.pi / 2)
    assert np.allclose(f, [10.0, 0.0]) and np.allclose(left, [0.0, 10.0])


def test_ego_round_trip_broadcasts() -> None:
    rng = np.random.default_rng(2)
    px, py, ph = rng.normal(0, 100, (3, 5, 1))
    x, y = rng.normal(0, 100, (2, 5, 7))
    f, left = world_to_ego(x, y, px, py, ph)
    assert f.shape == (5, 7)
    x2, y2 = ego_to_world(f, left, px, py, ph)
    assert np.allclose(x2, x, atol=1e-9) and np.allclose(y2, y, atol=1e-9)
    # Rotation keeps distances.
    assert np.allclose(np.hypot(f, left), np.hypot(x - px, y - py))


def test_path_length() -> None:
    assert np.allclose(path_length_m([0, 3, 3], [0, 4, 10]), [0, 5, 11])
