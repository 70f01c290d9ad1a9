"""Phone GPS model: error statistics, clock offset, and files that ml.gps parses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ml.gps import parse_gps
from ml.sim.phone_gps import GPS_WRITERS, GpsConfig, gauss_markov_2d, sample_gps, to_track


def test_gauss_markov_sigma_and_correlation_time() -> None:
    err = gauss_markov_2d(200_000, 1.0, 4.0, 30.0, np.random.default_rng(0))
    assert np.std(err, axis=0) == pytest.approx([4.0, 4.0], rel=0.1)
    lag = 30
    corr = np.corrcoef(err[:-lag, 0], err[lag:, 0])[0, 1]
    assert corr == pytest.approx(math.exp(-1.0), abs=0.05)


def _straight_drive(duration_s: float) -> tuple[np.ndarray, ...]:
    t = np.arange(0.0, duration_s, 0.1)
    return t, 10.0 * t, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 10.0)


def test_sampled_fixes_have_configured_sigma_and_offset() -> None:
    config = GpsConfig(multipath_per_s=0.0, dropout_per_s=0.0)
    t, x, y, h, v = _straight_drive(20_000.0)
    gps = sample_gps(t, x, y, h, v, 1.78e9, 2.5, config, np.random.default_rng(1))
    err = np.stack([gps.x_m - gps.true_x_m, gps.y_m - gps.true_y_m], axis=1)
    assert np.std(err, axis=0) == pytest.approx([4.0, 4.0], rel=0.1)
    # Fixes are stamped at whole GPS seconds; the truth at t_gps - offset is where the car was.
    assert np.allclose(gps.t_gps_s % 1.0, 0.0)
    assert np.allclose(gps.true_x_m, 10.0 * (gps.t_gps_s - 2.5 - 1.78e9), atol=1e-6)
    assert np.all(np.diff(gps.t_gps_s) > 0)


def test_dropouts_and_multipath_happen() -> None:
    config = GpsConfig(multipath_per_s=0.02, dropout_per_s=0.02)
    t, x, y, h, v = _straight_drive(2_000.0)
    gps = sample_gps(t, x, y, h, v, 1.78e9, 0.0, config, np.random.default_rng(2))
    gaps = np.diff(gps.t_gps_s)
    assert gaps.max() >= 2.0
    err = np.hypot(gps.x_m - gps.true_x_m, gps.y_m - gps.true_y_m)
    assert err.max() > 15.0


@pytest.mark.parametrize("fmt", sorted(GPS_WRITERS))
def test_every_written_format_parses_back(fmt: str) -> None:
    t, x, y, h, v = _straight_drive(60.0)
    gps = sample_gps(t, x, y, h, v, 1.78e9, -1.2, GpsConfig(), np.random.default_rng(3))
    lat = 60.17 + gps.y_m / 111_000.0
    lon = 24.94 + gps.x_m / 55_000.0
    track = to_track(gps, lon, lat)
    writer, _ = GPS_WRITERS[fmt]
    parsed = parse_gps(writer(track))
    assert parsed.source_format == {"csv": "gpslogger_csv"}.get(fmt, fmt)
    assert np.array_equal(parsed.t_s, track.t_s)
    assert np.allclose(parsed.lat_deg, track.lat_deg, atol=2e-6)
    assert np.allclose(parsed.lon_deg, track.lon_deg, atol=2e-6)
    assert np.allclose(parsed.speed_mps, track.speed_mps, atol=0.02)
    assert np.all(np.isfinite(parsed.accuracy_m))
