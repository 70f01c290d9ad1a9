"""ml.track: the Track type and its storage CSV (exact round trip, damaged files refused)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ml.gps import parse_gps
from ml.track import TRACK_CSV_HEADER, Track, TrackCsvError, read_track_csv, write_track_csv

FIXTURES = Path(__file__).resolve().parents[1] / "data" / "gps"


# --------------------------------------------------------------------------- storage


def test_track_csv_round_trip() -> None:
    track = parse_gps((FIXTURES / "gpslogger.csv").read_bytes())
    data = write_track_csv(track)
    assert data.splitlines()[0].decode() == TRACK_CSV_HEADER
    assert b"nan" not in data.lower()
    back = read_track_csv(data, source_format="gpslogger_csv")
    assert back.source_format == "gpslogger_csv"
    assert len(back) == len(track)
    np.testing.assert_array_equal(back.t_s, track.t_s)
    np.testing.assert_allclose(back.lat_deg, track.lat_deg, rtol=0, atol=5e-10)
    np.testing.assert_allclose(back.lon_deg, track.lon_deg, rtol=0, atol=5e-10)
    np.testing.assert_array_equal(np.isnan(back.speed_mps), np.isnan(track.speed_mps))
    assert write_track_csv(back) == data  # exact at the printed precision
    assert parse_gps(data).source_format == "csv"  # storage CSV is a valid generic CSV


def test_track_csv_keeps_sub_microsecond_time() -> None:
    t_s = np.array([1557166507.395, 1557166507.4576875, 1700000000.123456789])
    track = Track(
        t_s=t_s,
        lat_deg=np.array([33.1268403, -0.0000000001, -89.999999999]),
        lon_deg=np.array([-117.3274043, 179.999999999, 0.0]),
        alt_m=np.full(3, np.nan),
        speed_mps=np.full(3, np.nan),
        bearing_deg=np.full(3, np.nan),
        accuracy_m=np.full(3, np.nan),
        source_format="gpmf",
    )
    back = read_track_csv(write_track_csv(track))
    np.testing.assert_array_equal(back.t_s, t_s)
    assert back.lat_deg[1] == 0.0
    assert back.lon_deg[1] == pytest.approx(179.999999999, abs=1e-12)
    assert np.all(np.isnan(back.alt_m))


def test_read_track_csv_rejects_other_headers() -> None:
    with pytest.raises(TrackCsvError, match="line 1: expected the header"):
        read_track_csv(b"t_s,lat,lon\n1,2,3\n")


def test_read_track_csv_names_the_bad_line() -> None:
    header = TRACK_CSV_HEADER.encode()
    with pytest.raises(TrackCsvError, match="line 3: 2 fields, expected 7"):
        read_track_csv(header + b"\n1700000000.0,60.1,24.9,,,,\n1700000001.0,60.1\n")
    with pytest.raises(TrackCsvError, match="line 2: lat_deg '' is not a number"):
        read_track_csv(header + b"\n1700000000.0,,24.9,,,,\n")
    with pytest.raises(TrackCsvError, match="line 2: speed_mps 'nan' is not a number"):
        read_track_csv(header + b"\n1700000000.0,60.1,24.9,,nan,,\n")
    with pytest.raises(TrackCsvError, match="strictly increasing"):
        read_track_csv(header + b"\n1700000001.0,60.1,24.9,,,,\n1700000000.0,60.1,24.9,,,,\n")


def test_read_track_csv_of_no_rows_is_an_empty_track() -> None:
    track = read_track_csv(TRACK_CSV_HEADER.encode() + b"\n", source_format="gpx")
    assert len(track) == 0
    assert track.source_format == "gpx"


def test_track_is_immutable_and_validated() -> None:
    track = parse_gps((FIXTURES / "generic.csv").read_bytes())
    with pytest.raises(ValueError, match="read-only"):
        track.lat_deg[0] = 0.0
    with pytest.raises(ValueError, match="strictly increasing"):
        Track(
            t_s=np.array([2.0, 1.0]),
            lat_deg=np.zeros(2),
            lon_deg=np.zeros(2),
            alt_m=np.zeros(2),
            speed_mps=np.zeros(2),
            bearing_deg=np.zeros(2),
            accuracy_m=np.zeros(2),
            source_format="csv",
        )
