"""Two more real formats: mapconstruction.org Chicago trips (benchmark input) and EXIF photos.

The real files come from ../shared/data (mapconstruction/, gps_traces_misc/); they are read
where they lie, without a skip: these tests are about those very files.
"""

from __future__ import annotations

import io
import zipfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from ml.gps import GpsError, parse_gps, sniff_gps_format, track_from_photos
from ml.roadmap.chicago import read_trips, read_truth_graph, read_xyt, trip_names
from tests.conftest import SHARED_DATA

TRACKS_ZIP = SHARED_DATA / "mapconstruction" / "tracks_chicago.zip"
MAPS_ZIP = SHARED_DATA / "mapconstruction" / "maps_chicago.zip"
PHOTO_1 = SHARED_DATA / "gps_traces_misc" / "mapillary_DSC00001_960x540.jpg"
PHOTO_497 = SHARED_DATA / "gps_traces_misc" / "mapillary_DSC00497_960x540.jpg"

# Chicago downtown / Near West Side, where the UIC shuttles run (generous box).
CHICAGO_LAT = (41.80, 41.95)
CHICAGO_LON = (-87.75, -87.55)


def _utc_s(iso: str) -> float:
    return datetime.fromisoformat(iso).astimezone(UTC).timestamp()


def _error(data: bytes, fmt: str | None = None) -> GpsError:
    with pytest.raises(GpsError) as info:
        parse_gps(data, fmt)
    return info.value


# --------------------------------------------------------------------------- Chicago trips


def test_all_chicago_trips_read() -> None:
    trips = read_trips(TRACKS_ZIP)
    # README of shared/data/mapconstruction: 889 trips, 118,360 points.
    assert len(trips) == 889
    assert sum(len(track) for _, track in trips) == 118_360
    lat = np.concatenate([t.lat_deg for _, t in trips])
    lon = np.concatenate([t.lon_deg for _, t in trips])
    assert np.all((lat > CHICAGO_LAT[0]) & (lat < CHICAGO_LAT[1]))
    assert np.all((lon > CHICAGO_LON[0]) & (lon < CHICAGO_LON[1]))
    for _, track in trips:
        assert track.source_format == "mapconstruction_xyt"
        assert np.all(np.diff(track.t_s) > 0)
        assert len(track) >= 100  # the shortest trip has 100 fixes
    dt_s = np.concatenate([np.diff(t.t_s) for _, t in trips])
    assert np.median(dt_s) == 3.0  # "median sampling 3 s"


def test_chicago_trip_1_values() -> None:
    with zipfile.ZipFile(TRACKS_ZIP) as zf:
        data = zf.read("chicago/trips/trip_1.txt")
    track = read_xyt(data)
    assert len(track) == 102
    # first line: 446318.628166 4636025.896151 1301919053.0 (Unix seconds, 2011-04-04 UTC)
    assert track.t_s[0] == _utc_s("2011-04-04T12:10:53Z")
    assert track.lat_deg[0] == pytest.approx(41.874332, abs=1e-6)
    assert track.lon_deg[0] == pytest.approx(-87.646915, abs=1e-6)
    assert np.all(np.isnan(track.speed_mps)) and np.all(np.isnan(track.alt_m))
    same = read_xyt(data, "EPSG:32616")
    np.testing.assert_array_equal(same.lat_deg, track.lat_deg)
    # The file names no zone: read in UTM 33N (Berlin) the same numbers land 54 km west of 15 E.
    berlin = read_xyt(data, "EPSG:32633")
    assert berlin.lon_deg[0] == pytest.approx(15.0 - 0.65, abs=0.1)


def test_chicago_trip_is_not_an_upload_format() -> None:
    """x y t files are benchmark input (issue 14): the upload parser refuses them."""
    with zipfile.ZipFile(TRACKS_ZIP) as zf:
        data = zf.read("chicago/trips/trip_1.txt")
    assert sniff_gps_format(data) is None
    assert _error(data).code == "unknown_format"
    forced = _error(data, "mapconstruction_xyt")
    assert forced.code == "unknown_format"
    assert "'mapconstruction_xyt' cannot be parsed" in forced.detail


def test_chicago_trips_lie_on_the_truth_map() -> None:
    """Trips and truth share the CRS: fixes are metres from OSM vertices (not km: wrong zone)."""
    from scipy.spatial import cKDTree

    truth = read_truth_graph(MAPS_ZIP)
    assert (truth.vertex_ids.size, truth.edges.shape[0]) == (9429, 11801)
    with zipfile.ZipFile(TRACKS_ZIP) as zf:
        name = trip_names(TRACKS_ZIP)[0]
        xyt = np.loadtxt(io.BytesIO(zf.read(name)))
    dist_m, _ = cKDTree(truth.xy_utm_m).query(xyt[:, :2])
    assert np.median(dist_m) < 60.0


def _xyt_lines(n: int, t0_s: float = 1301919053.0) -> bytes:
    return b"".join(
        f"{446318.6 - 20 * i:.1f} {4636025.8 - 10 * i:.1f} {t0_s + 3 * i:.1f}\n".encode()
        for i in range(n)
    )


def test_xyt_is_never_sniffed() -> None:
    for data in (_xyt_lines(2), _xyt_lines(5) + b"x y t\n", b"446318.6 4636025.8 13.0\n"):
        assert sniff_gps_format(data) is None
    assert len(read_xyt(_xyt_lines(2))) == 2


def test_xyt_bad_line_is_malformed_with_its_number() -> None:
    with pytest.raises(GpsError) as info:
        read_xyt(_xyt_lines(5) + b"\n446297.1 4636013.0\n")
    assert info.value.code == "malformed"
    assert info.value.detail.startswith("line 7:")


def test_xyt_time_backwards_is_refused() -> None:
    with pytest.raises(GpsError) as info:
        read_xyt(_xyt_lines(5) + _xyt_lines(1, t0_s=1301919000.0))
    assert info.value.code == "time_backwards"


def test_xyt_empty_file_has_too_few_points() -> None:
    with pytest.raises(GpsError) as info:
        read_xyt(b"\n\n")
    assert info.value.code == "too_few_points"


# --------------------------------------------------------------------------- EXIF photos


@pytest.mark.parametrize("path", [PHOTO_1, PHOTO_497])
def test_real_photo_is_sniffed_and_refused_as_a_single_fix(path: Path) -> None:
    data = path.read_bytes()
    assert sniff_gps_format(data[: 64 * 1024]) == "exif_jpeg"
    err = _error(data)
    assert err.code == "too_few_points"
    assert "single GPS fix (45.51" in err.detail  # the position is read, then refused


def test_real_photos_make_a_track_in_capture_order() -> None:
    track = track_from_photos([PHOTO_497, str(PHOTO_1)])  # given out of order
    assert len(track) == 2
    assert track.source_format == "exif_jpeg"
    assert np.all(np.diff(track.t_s) > 0)
    # DSC00001: GPS 45 31' 0.851" N, 122 34' 21.954" W, 2018-06-08 20:24:11 UTC (GPS time;
    # the camera clock says 13:24:10 -07:00), 22.95 km/h, track 270.89 T, DOP 1.78.
    assert track.t_s[0] == _utc_s("2018-06-08T20:24:11Z")
    assert abs(track.t_s[0] - _utc_s("2018-06-08T13:24:10-07:00")) <= 1.0
    assert track.lat_deg[0] == pytest.approx(45 + 31 / 60 + 0.851 / 3600, abs=1e-12)
    assert track.lon_deg[0] == pytest.approx(-(122 + 34 / 60 + 21.954 / 3600), abs=1e-12)
    assert track.speed_mps[0] == pytest.approx(22.95 / 3.6)
    assert track.bearing_deg[0] == pytest.approx(270.89)
    assert track.alt_m[0] == pytest.approx(70.3)
    assert track.accuracy_m[0] == pytest.approx(1.78 * 5.0)
    # Portland, OR (README) and 8 min 17 s later.
    assert np.all((track.lat_deg > 45.4) & (track.lat_deg < 45.6))
    assert np.all((track.lon_deg > -122.7) & (track.lon_deg < -122.5))
    assert track.t_s[1] - track.t_s[0] == 8 * 60 + 17


def _photo(gps: dict[int, Any], exif_ifd: dict[int, Any] | None = None) -> bytes:
    exif = Image.Exif()
    if gps:
        exif.get_ifd(0x8825).update(gps)
    if exif_ifd:
        exif.get_ifd(0x8769).update(exif_ifd)
    out = io.BytesIO()
    Image.new("RGB", (16, 16)).save(out, "jpeg", exif=exif)
    return out.getvalue()


_POS = {1: "N", 2: (41.0, 52.0, 30.0), 3: "W", 4: (87.0, 39.0, 0.5)}


def test_photo_time_falls_back_to_camera_clock_with_offset() -> None:
    a = _photo({**_POS, 5: b"\x01", 6: 12.5}, {0x9003: "2024:05:01 10:00:00", 0x9011: "-05:00"})
    b = _photo(_POS | {2: (41.0, 52.0, 31.0)}, {0x9003: "2024:05:01 10:00:02", 0x9011: "-05:00"})
    track = track_from_photos([b, a])
    np.testing.assert_array_equal(
        track.t_s, [_utc_s("2024-05-01T15:00:00Z"), _utc_s("2024-05-01T15:00:02Z")]
    )
    assert track.lat_deg[0] == pytest.approx(41.875)
    assert track.alt_m[0] == -12.5  # GPSAltitudeRef 1: below sea level


def test_photo_errors() -> None:
    plain = _photo({})
    assert sniff_gps_format(plain) is None  # a photo without GPS is not a GPS file
    assert _error(plain, "exif_jpeg").code == "no_position"
    no_zone = _photo(_POS, {0x9003: "2024:05:01 10:00:00"})
    assert _error(no_zone).code == "no_timezone"
    assert _error(_photo(_POS)).code == "no_timestamps"
    void = _photo({**_POS, 9: "V", 29: "2024:05:01", 7: (15.0, 0.0, 0.0)})
    assert _error(void).code == "no_position"
    same_time = {29: "2024:05:01", 7: (15.0, 0.0, 0.0)}
    a, b = _photo(_POS | same_time), _photo(_POS | same_time | {2: (41.0, 52.0, 40.0)})
    with pytest.raises(GpsError) as info:
        track_from_photos([a, b])
    assert info.value.code == "duplicate_time"
