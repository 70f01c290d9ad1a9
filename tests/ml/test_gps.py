"""ml.gps: every real GPS file in shared/data parses, every hostile input fails with its code."""

from __future__ import annotations

import json
import math
import re
import struct
from datetime import UTC, datetime
from functools import reduce
from pathlib import Path

import av
import numpy as np
import pytest

from ml.gps import (
    HDOP_TO_ACCURACY_M,
    KNOTS_TO_MPS,
    GpsError,
    gpmf,
    parse_gps,
    sniff_gps_format,
    track_from_mp4,
)
from tests.conftest import SHARED_DATA

FIXTURES = Path(__file__).resolve().parents[1] / "data" / "gps"

# Every point of the real files must come through; tolerances are the brief's.
GOPRO_CASES = [
    ("gopro_max_heromode_walk", 191, "2019-11-18T23:45:14Z"),
    ("gopro_hero7_walk", 199, "2019-05-06T18:15:07Z"),
]


def _shared(rel: str) -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data directory {SHARED_DATA} is absent")
    return SHARED_DATA / rel


def _utc_s(iso: str) -> float:
    return datetime.fromisoformat(iso).timestamp()


def _error(data: bytes, fmt: str | None = None) -> GpsError:
    with pytest.raises(GpsError) as info:
        parse_gps(data, fmt)
    err = info.value
    assert err.detail, "detail must say what is wrong"
    assert err.fix, "fix must tell the user what to do"
    return err


def _nmea(body: str) -> str:
    checksum = reduce(lambda acc, ch: acc ^ ord(ch), body, 0)
    return f"${body}*{checksum:02X}"


def _nmea_coord(value_deg: float, width: int, pos: str, neg: str) -> tuple[str, str]:
    hemi = pos if value_deg >= 0 else neg
    value_deg = abs(value_deg)
    whole = int(value_deg)
    minutes = (value_deg - whole) * 60.0
    return f"{whole:0{width}d}{minutes:09.6f}", hemi


# --------------------------------------------------------------------------- real data


def test_real_gpx_car_drive() -> None:
    track = parse_gps(_shared("gps_traces_misc/gpxpy_around-visnjan-with-car.gpx").read_bytes())
    assert len(track) == 104
    assert track.source_format == "gpx"
    assert track.t_s[0] == _utc_s("2020-12-18T06:15:50Z")
    assert track.lat_deg[0] == pytest.approx(45.2735188510, abs=1e-12)
    assert track.alt_m[0] == pytest.approx(211.15)
    assert np.all(np.diff(track.t_s) > 0)


@pytest.mark.parametrize(("name", "n_fixes", "first_utc"), GOPRO_CASES)
def test_real_gopro_gpmf(name: str, n_fixes: int, first_utc: str) -> None:
    track = track_from_mp4(_shared(f"gopro_gpmf_walk/{name}.mp4"))
    assert track is not None
    assert track.source_format == "gpmf"
    assert len(track) == n_fixes
    ref = np.genfromtxt(_shared(f"gopro_gpmf_walk/{name}_gps.csv"), delimiter=",", names=True)
    np.testing.assert_allclose(track.lat_deg, ref["lat_deg"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(track.lon_deg, ref["lon_deg"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(track.alt_m, ref["alt_m"], rtol=0, atol=1e-3)
    np.testing.assert_allclose(track.speed_mps, ref["speed2d_mps"], rtol=0, atol=1e-3)
    np.testing.assert_allclose(track.accuracy_m, ref["dop"] * HDOP_TO_ACCURACY_M, atol=1e-9)
    assert abs(track.t_s[0] - _utc_s(first_utc)) <= 1.1
    # ~18 Hz over ~11 s: the spread must stay on the recording's time scale.
    assert 0.03 < float(np.median(np.diff(track.t_s))) < 0.08
    assert track.t_s[-1] - track.t_s[0] == pytest.approx(ref["t_video_s"][-1], abs=1.5)


def _comma_qcom() -> np.ndarray:
    path = _shared("comma2k19_example1_seg40/processed_log/GNSS/live_gnss_qcom/value")
    with path.open("rb") as fh:
        value: np.ndarray = np.load(fh)
    assert value.shape == (30, 6)
    return value


def _comma_to_nmea(value: np.ndarray) -> str:
    """Columns: lat, lon, speed m/s, utc_ms, alt m, bearing deg (README of the segment)."""
    lines = []
    for lat, lon, speed_mps, utc_ms, alt_m, bearing_deg in value:
        stamp = datetime.fromtimestamp(utc_ms / 1000.0, tz=UTC)
        hhmmss = stamp.strftime("%H%M%S.") + f"{stamp.microsecond // 10000:02d}"
        lat_txt, ns = _nmea_coord(float(lat), 2, "N", "S")
        lon_txt, ew = _nmea_coord(float(lon), 3, "E", "W")
        knots = speed_mps / KNOTS_TO_MPS
        ddmmyy = stamp.strftime("%d%m%y")
        pos = f"{lat_txt},{ns},{lon_txt},{ew}"
        lines.append(_nmea(f"GPGGA,{hhmmss},{pos},1,09,0.9,{alt_m:.1f},M,-30.0,M,,"))
        lines.append(_nmea(f"GPRMC,{hhmmss},A,{pos},{knots:.3f},{bearing_deg:.2f},{ddmmyy},,,A"))
    return "\r\n".join(lines) + "\r\n"


def test_real_comma2k19_phone_gnss_as_nmea(tmp_path: Path) -> None:
    value = _comma_qcom()
    path = tmp_path / "qcom.nmea"
    path.write_text(_comma_to_nmea(value), encoding="ascii")
    data = path.read_bytes()
    assert sniff_gps_format(data) == "nmea"
    track = parse_gps(data)
    assert len(track) == 30
    assert track.source_format == "nmea"
    np.testing.assert_allclose(track.lat_deg, value[:, 0], atol=1e-7)
    np.testing.assert_allclose(track.lon_deg, value[:, 1], atol=1e-7)
    np.testing.assert_allclose(track.t_s, value[:, 3] / 1000.0, atol=0.011)
    np.testing.assert_allclose(track.speed_mps, value[:, 2], atol=1e-3)
    np.testing.assert_allclose(track.bearing_deg, value[:, 5], atol=0.01)
    np.testing.assert_allclose(track.alt_m, value[:, 4], atol=0.05)
    assert np.all(track.accuracy_m == pytest.approx(0.9 * HDOP_TO_ACCURACY_M))


def test_real_comma2k19_phone_gnss_as_csv(tmp_path: Path) -> None:
    value = _comma_qcom()
    rows = ["t_s,lat_deg,lon_deg,speed_mps,alt_m,bearing_deg"]
    rows += [
        ",".join(repr(float(v)) for v in (utc_ms / 1000.0, lat, lon, speed, alt, bearing))
        for lat, lon, speed, utc_ms, alt, bearing in value
    ]
    path = tmp_path / "qcom.csv"
    path.write_text("\n".join(rows) + "\n", encoding="ascii")
    track = parse_gps(path.read_bytes())
    assert len(track) == 30
    assert track.source_format == "csv"
    np.testing.assert_array_equal(track.lat_deg, value[:, 0])
    np.testing.assert_array_equal(track.t_s, value[:, 3] / 1000.0)


def test_real_barefoot_drive_as_geojson(tmp_path: Path) -> None:
    points = json.loads(_shared("gps_traces_misc/barefoot_x0001-001.json").read_text())
    features = []
    for point in points:
        lon, lat = (float(v) for v in re.findall(r"-?\d+\.?\d*", point["point"]))
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [lon, lat]},
                "properties": {"time": point["time"], "id": point["id"]},
            }
        )
    path = tmp_path / "barefoot.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    data = path.read_bytes()
    assert sniff_gps_format(data) == "geojson"
    track = parse_gps(data)
    assert len(track) == 1194
    assert track.source_format == "geojson"
    # "2014-09-10 06:54:07+0200" in the source.
    assert track.t_s[0] == _utc_s("2014-09-10T04:54:07Z")
    assert track.lon_deg[0] == pytest.approx(11.564388282625075, abs=1e-12)
    assert track.lat_deg[0] == pytest.approx(48.16350662940509, abs=1e-12)


def test_barefoot_json_itself_is_not_a_supported_format() -> None:
    data = _shared("gps_traces_misc/barefoot_x0001-015.json").read_bytes()
    assert sniff_gps_format(data) is None
    assert _error(data).code == "unknown_format"


# --------------------------------------------------------------------------- fixtures


def test_fixture_nmea_merges_gga_rmc_and_crosses_midnight() -> None:
    track = parse_gps((FIXTURES / "drive.nmea").read_bytes())
    # 6 epochs: the void RMC and the bad-checksum RMC are skipped, GGA+RMC pairs merged.
    assert len(track) == 6
    assert track.t_s[0] == _utc_s("2024-05-12T23:59:57Z")  # GGA before any RMC
    assert track.t_s[3] == _utc_s("2024-05-13T00:00:00Z")  # GGA-only after midnight
    assert track.t_s[-1] == _utc_s("2024-05-13T00:00:02Z")  # BeiDou talker
    assert track.lat_deg[2] == pytest.approx(48 + 7.042 / 60, abs=1e-12)
    assert track.speed_mps[2] == pytest.approx(10.0 * KNOTS_TO_MPS)
    assert track.bearing_deg[2] == pytest.approx(84.4)
    assert track.alt_m[2] == pytest.approx(545.8)
    assert track.accuracy_m[2] == pytest.approx(1.1 * HDOP_TO_ACCURACY_M)
    assert math.isnan(track.speed_mps[3])


def test_nmea_south_west_hemispheres() -> None:
    text = "\n".join(
        [
            _nmea("GPRMC,101010,A,3352.1234,S,15112.5678,W,0.5,10.0,010120,,,A"),
            _nmea("GPRMC,101011,A,3352.1240,S,15112.5690,W,0.5,10.0,010120,,,A"),
        ]
    )
    track = parse_gps(text.encode())
    assert track.lat_deg[0] == pytest.approx(-(33 + 52.1234 / 60))
    assert track.lon_deg[0] == pytest.approx(-(151 + 12.5678 / 60))


def test_fixture_gpslogger_new_header() -> None:
    data = (FIXTURES / "gpslogger.csv").read_bytes()
    assert sniff_gps_format(data) == "gpslogger_csv"
    track = parse_gps(data)
    assert len(track) == 5
    assert track.t_s[0] == _utc_s("2024-05-14T07:31:02Z")
    assert track.t_s[4] == _utc_s("2024-05-14T07:31:06Z")  # written with +03:00
    assert track.accuracy_m[0] == pytest.approx(3.79)
    assert track.accuracy_m[3] == pytest.approx(2.4 * HDOP_TO_ACCURACY_M)  # network fix
    assert math.isnan(track.speed_mps[3])
    assert track.alt_m[0] == pytest.approx(18.8, abs=1e-6)


def test_fixture_gpslogger_v1_header() -> None:
    data = (FIXTURES / "gpslogger_v1.csv").read_bytes()
    assert sniff_gps_format(data) == "gpslogger_csv"
    track = parse_gps(data)
    assert len(track) == 3
    assert track.speed_mps[0] == pytest.approx(0.94605947)
    assert track.bearing_deg[0] == pytest.approx(219.93)


def test_fixture_generic_csv_synonyms_and_offsets() -> None:
    track = parse_gps((FIXTURES / "generic.csv").read_bytes())
    assert track.source_format == "csv"
    assert len(track) == 4
    np.testing.assert_array_equal(track.t_s - track.t_s[0], [0.0, 1.0, 2.0, 3.0])
    assert track.bearing_deg[0] == 90.0  # from "heading"
    assert track.accuracy_m[0] == pytest.approx(1.2 * HDOP_TO_ACCURACY_M)
    assert math.isnan(track.accuracy_m[2])


def test_fixture_gpx10_speed_course_hdop_and_duplicate() -> None:
    track = parse_gps((FIXTURES / "gpx10_speed.gpx").read_bytes())
    assert len(track) == 3  # the exact duplicate point is dropped, segments concatenated
    np.testing.assert_allclose(track.speed_mps, [7.25, 7.5, 7.75])
    assert track.bearing_deg[0] == pytest.approx(270.5)
    assert track.accuracy_m[0] == pytest.approx(1.2 * HDOP_TO_ACCURACY_M)
    assert math.isnan(track.accuracy_m[2])


def test_fixture_gpx11_extensions_ignore_waypoints() -> None:
    track = parse_gps((FIXTURES / "gpx11_garmin_ext.gpx").read_bytes())
    assert len(track) == 3
    assert track.t_s[0] == _utc_s("2021-06-01T08:00:00Z")
    assert track.speed_mps[1] == pytest.approx(11.4)
    assert track.bearing_deg[1] == pytest.approx(45.5)
    assert math.isnan(track.speed_mps[2])


def test_fixture_geojson_linestring_coord_times() -> None:
    track = parse_gps((FIXTURES / "track_line.geojson").read_bytes())
    assert len(track) == 4
    assert track.t_s[2] == _utc_s("2022-03-05T09:12:02.5Z")
    assert track.lon_deg[0] == pytest.approx(-122.4194155)
    assert math.isnan(track.alt_m[2])


def test_gpx_route_points_with_times_are_used_without_track() -> None:
    gpx = (
        '<?xml version="1.0"?><gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1">'
        '<rte><rtept lat="1.0" lon="2.0"><time>2020-01-01T00:00:00Z</time></rtept>'
        '<rtept lat="1.1" lon="2.1"><time>2020-01-01T00:00:05Z</time></rtept>'
        '<rtept lat="1.2" lon="2.2"></rtept></rte></gpx>'
    )
    assert len(parse_gps(gpx.encode())) == 2


def test_gpx_in_declared_latin1() -> None:
    gpx = (
        '<?xml version="1.0" encoding="ISO-8859-1"?>'
        '<gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1"><trk>'
        "<name>Fahrt nach M\u00fcnchen</name><trkseg>"
        '<trkpt lat="48.1" lon="11.5"><time>2021-06-01T08:00:00Z</time></trkpt>'
        '<trkpt lat="48.2" lon="11.6"><time>2021-06-01T08:00:01Z</time></trkpt>'
        "</trkseg></trk></gpx>"
    )
    assert len(parse_gps(gpx.encode("latin-1"))) == 2


def test_geojson_points_with_properties_and_multilinestring() -> None:
    doc = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [13.0, 45.0, 100.0]},
                "properties": {"timestamp": 1600000000, "speed": 3.5, "course": 12.0},
            },
            {
                "type": "Feature",
                "geometry": {
                    "type": "MultiLineString",
                    "coordinates": [[[13.1, 45.1], [13.2, 45.2]], [[13.3, 45.3]]],
                },
                "properties": {
                    "coordTimes": [
                        ["2020-09-13T12:26:41Z", "2020-09-13T12:26:42Z"],
                        ["2020-09-13T14:26:43+02:00"],
                    ]
                },
            },
        ],
    }
    track = parse_gps(json.dumps(doc).encode())
    assert len(track) == 4
    np.testing.assert_array_equal(track.t_s, 1600000000.0 + np.arange(4))
    assert track.speed_mps[0] == 3.5
    assert track.bearing_deg[0] == 12.0
    assert track.alt_m[0] == 100.0


# --------------------------------------------------------------------------- hostile


GPX_NO_TIMES = (
    '<?xml version="1.0"?><gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1">'
    '<trk><trkseg><trkpt lat="45.0" lon="13.0"/><trkpt lat="45.1" lon="13.1"/>'
    "</trkseg></trk></gpx>"
)
CSV_HEADER = "t_s,lat,lon\n"


@pytest.mark.parametrize(
    ("data", "code", "where"),
    [
        pytest.param(b"", "empty", "", id="empty"),
        pytest.param(b" \r\n\t\n", "empty", "", id="whitespace"),
        pytest.param(bytes(range(256)) * 8, "unknown_format", "", id="binary-garbage"),
        pytest.param(b"hello world\nthis is not gps\n", "unknown_format", "", id="text"),
        pytest.param(GPX_NO_TIMES.encode(), "no_timestamps", "trkpt", id="gpx-no-times"),
        pytest.param(
            GPX_NO_TIMES.replace(
                'lon="13.1"/>', 'lon="13.1"><time>2020-01-01T00:00:00Z</time></trkpt>'
            ).encode(),
            "no_timestamps",
            "trkpt 1",
            id="gpx-some-times",
        ),
        pytest.param(
            (CSV_HEADER + "1600000000,45.0,13.0\n1600000001,91.0,13.0\n").encode(),
            "coordinates_out_of_range",
            "line 3",
            id="lat-91",
        ),
        pytest.param(
            json.dumps(
                {
                    "type": "Feature",
                    "properties": {"coordTimes": ["2020-01-01T00:00:00Z"] * 2},
                    "geometry": {"type": "LineString", "coordinates": [[13, 45], [-181, 45]]},
                }
            ).encode(),
            "coordinates_out_of_range",
            "coordinate 1",
            id="lon-minus-181",
        ),
        pytest.param(
            (
                CSV_HEADER + "1600000000,45.0,13.0\n1600000002,45.1,13.1\n1600000001,45.2,13.2\n"
            ).encode(),
            "time_backwards",
            "line 4",
            id="time-backwards",
        ),
        pytest.param(
            (CSV_HEADER + "1600000000,45.0,13.0\n1600000000,45.1,13.1\n").encode(),
            "duplicate_time",
            "line 3",
            id="same-time-other-place",
        ),
        pytest.param(
            "\n".join(
                _nmea(f"GPGGA,12000{i},4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
                for i in range(3)
            ).encode(),
            "no_timestamps",
            "no RMC",
            id="nmea-only-gga",
        ),
        pytest.param(b"$GPRMC,123519,A,4807.038,N*00\n", "malformed", "checksum", id="nmea-bad"),
        pytest.param(
            b"time,lat,lon\n2024-01-01T10:00:00,45.0,13.0\n2024-01-01T10:00:01,45.0,13.1\n",
            "no_timezone",
            "line 2",
            id="csv-naive-time",
        ),
        pytest.param(
            b"time,lat,lon\n2024-01-01 at ten,45.0,13.0\n", "malformed", "line 2", id="csv-bad-time"
        ),
        pytest.param(
            (CSV_HEADER + "1600000000,north,13.0\n").encode(), "malformed", "line 2", id="csv-nan"
        ),
        pytest.param(
            (CSV_HEADER + "1600000000000,45.0,13.0\n").encode(),
            "time_out_of_range",
            "line 2",
            id="csv-milliseconds",
        ),
        pytest.param(
            (CSV_HEADER + "1600000000,45.0,13.0\n").encode(), "too_few_points", "1", id="single"
        ),
        pytest.param(
            (CSV_HEADER + "1600000000,45.0,13.0\n1600000000,45.0,13.0\n").encode(),
            "too_few_points",
            "1",
            id="single-repeated",
        ),
        pytest.param(
            (FIXTURES / "gpx10_speed.gpx").read_bytes()[:500], "malformed", "", id="truncated-xml"
        ),
        pytest.param(
            b'<?xml version="1.0"?><!DOCTYPE gpx [<!ENTITY a "aaaa">]><gpx version="1.1">&a;</gpx>',
            "malformed",
            "entities",
            id="xml-entities",
        ),
        pytest.param(
            (FIXTURES / "track_line.geojson").read_bytes()[:300],
            "malformed",
            "line",
            id="trunc-json",
        ),
        pytest.param(
            b'{"type": "Feature", "properties": {}, "geometry": {"type": "Point", '
            b'"coordinates": [13, 45]}}',
            "no_timestamps",
            "feature 0",
            id="geojson-point-no-time",
        ),
        pytest.param(
            b'{"type": "Feature", "properties": {"coordTimes": ["2020-01-01T00:00:00Z"]}, '
            b'"geometry": {"type": "LineString", "coordinates": [[13, 45], [13.1, 45]]}}',
            "malformed",
            "2 coordinates but 1 times",
            id="geojson-length-mismatch",
        ),
        pytest.param(b"t_s,lat,lon\n\xff\xfe1,2,3\n", "malformed", "line 2", id="not-utf8"),
    ],
)
def test_hostile_inputs(data: bytes, code: str, where: str) -> None:
    err = _error(data)
    assert err.code == code, err
    assert where in err.detail
    assert str(err).startswith(code)


def test_forced_format_mismatch_is_malformed() -> None:
    assert _error(b"t_s,lat,lon\n1,2,3\n", "gpx").code == "malformed"
    assert _error((FIXTURES / "drive.nmea").read_bytes(), "csv").code == "malformed"


def test_unknown_forced_format() -> None:
    assert _error(b"t_s,lat,lon\n", "kml").code == "unknown_format"
    assert _error(b"t_s,lat,lon\n", "gpmf").code == "unknown_format"


# --------------------------------------------------------------------------- sniffing


@pytest.mark.parametrize(
    ("name", "fmt"),
    [
        ("drive.nmea", "nmea"),
        ("gpslogger.csv", "gpslogger_csv"),
        ("gpslogger_v1.csv", "gpslogger_csv"),
        ("generic.csv", "csv"),
        ("track_line.geojson", "geojson"),
        ("gpx10_speed.gpx", "gpx"),
        ("gpx11_garmin_ext.gpx", "gpx"),
    ],
)
def test_sniff_fixtures(name: str, fmt: str) -> None:
    assert sniff_gps_format((FIXTURES / name).read_bytes()) == fmt


def test_sniff_edge_cases() -> None:
    assert sniff_gps_format(b"\xef\xbb\xbf\n  <?xml version='1.0'?>\n<gpx version='1.0'>") == "gpx"
    assert sniff_gps_format(b"<?xml version='1.0'?><kml><Document/></kml>") is None
    assert sniff_gps_format(b'{"type": "Topology"}') is None
    assert sniff_gps_format(b"t_s,lat_deg,lon_deg\n") == "csv"
    assert sniff_gps_format(b"name,lat,lon\nhome,1,2\n") is None  # no time column
    assert sniff_gps_format(b"") is None


def test_sniff_binary_heads() -> None:
    mp4 = _shared("gopro_gpmf_walk/gopro_hero7_walk.mp4")
    with mp4.open("rb") as fh:
        assert sniff_gps_format(fh.read(64 * 1024)) is None
    png = _shared("comma2k19_example1_seg40/preview.png")
    with png.open("rb") as fh:
        assert sniff_gps_format(fh.read(64 * 1024)) is None


# --------------------------------------------------------------------------- MP4 / GPMF


def test_mp4_without_gps_returns_none(tmp_path: Path) -> None:
    path = tmp_path / "phone.mp4"
    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for _ in range(3):
            frame = av.VideoFrame.from_ndarray(np.zeros((48, 64, 3), np.uint8), format="rgb24")
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    assert track_from_mp4(path) is None


def test_not_a_video_is_malformed(tmp_path: Path) -> None:
    path = tmp_path / "fake.mp4"
    path.write_bytes(b"this is not a video at all" * 10)
    with pytest.raises(GpsError) as info:
        track_from_mp4(path)
    assert info.value.code == "malformed"


def _klv(key: bytes, type_char: str, size: int, payload: bytes) -> bytes:
    repeat = len(payload) // size if size else 0
    header = key + struct.pack(">cBH", type_char.encode() if type_char else b"\0", size, repeat)
    return header + payload + b"\0" * (-len(payload) % 4)


def _nest(key: bytes, children: bytes) -> bytes:
    # Containers count 4-byte units: size 4, repeat = length / 4.
    return key + struct.pack(">BBH", 0, 4, len(children) // 4) + children


def _gps9_packet(days: int, fixes: tuple[int, ...]) -> bytes:
    scal = struct.pack(">9l", 10_000_000, 10_000_000, 1000, 1000, 100, 1, 1000, 100, 1)
    samples = b"".join(
        struct.pack(">7l2H", 331268403 + i, -1173274043, 12345, 1610, 163, days,
                    43_200_000 + 100 * i, 205, fix)
        for i, fix in enumerate(fixes)
    )  # fmt: skip
    strm = _klv(b"STNM", "c", 1, b"GPS9 test\0\0\0") + _klv(b"TYPE", "c", 1, b"lllllllSS")
    strm += _klv(b"SCAL", "l", 4, scal) + _klv(b"GPS9", "?", 32, samples)
    return _nest(b"DEVC", _nest(b"STRM", strm))


def _gps5_packet(gpsu: bytes, n: int, gpsf: int = 3) -> bytes:
    scal = struct.pack(">5l", 10_000_000, 10_000_000, 1000, 1000, 100)
    samples = b"".join(struct.pack(">5l", 331268403 + i, -1173274043, -19468, 1610, 163)
                       for i in range(n))  # fmt: skip
    strm = _klv(b"GPSF", "L", 4, struct.pack(">L", gpsf)) + _klv(b"GPSU", "U", 16, gpsu)
    strm += _klv(b"GPSP", "S", 2, struct.pack(">H", 205)) + _klv(b"SCAL", "l", 4, scal)
    strm += _klv(b"GPS5", "l", 20, samples)
    return _nest(b"DEVC", _nest(b"STRM", strm))


def test_gpmf_gps9_per_sample_utc() -> None:
    """HERO11+ GPS9 (no sample file ships): per-sample days-since-2000 + seconds of day."""
    days = (datetime(2023, 4, 5, tzinfo=UTC) - datetime(2000, 1, 1, tzinfo=UTC)).days
    fixes = gpmf.fixes_from_packets([(_gps9_packet(days, (3, 3, 0, 2)), 1.001)])
    assert fixes is not None
    assert fixes.t_s.shape == (3,)  # the no-fix sample is dropped
    assert fixes.t_s[0] == _utc_s("2023-04-05T12:00:00Z")
    assert fixes.t_s[1] == pytest.approx(_utc_s("2023-04-05T12:00:00.1Z"))
    assert fixes.lat_deg[0] == pytest.approx(33.1268403)
    assert fixes.dop[0] == pytest.approx(2.05)


def test_gpmf_gps5_spread_no_fix_and_corrupt_packets() -> None:
    packets = [
        (_gps5_packet(b"230405115959.000", 4, gpsf=0), 1.001),  # no lock yet: skipped
        (_gps5_packet(b"230405120000.000", 4), 1.001),
        (b"DEVC\0\x04\x00\x10" + b"\0" * 8, 1.001),  # truncated: skipped, not fatal
        (_gps5_packet(b"230405120000.900", 3), 1.001),
    ]
    fixes = gpmf.fixes_from_packets(packets)
    assert fixes is not None
    # The first packet's samples span the 0.9 s gap to the next GPSU, not the 1.001 s duration.
    np.testing.assert_allclose(
        fixes.t_s - _utc_s("2023-04-05T12:00:00Z"),
        [0.0, 0.225, 0.45, 0.675, 0.9, 0.9 + 1.001 / 3, 0.9 + 2 * 1.001 / 3],
        atol=1e-6,
    )
    assert fixes.alt_m[0] == pytest.approx(-19.468)
    with pytest.raises(gpmf.GpmfFormatError):
        gpmf.fixes_from_packets([packets[2]])
    assert gpmf.fixes_from_packets([packets[0]]) is None


def test_gpmf_truncated_klv_raises() -> None:
    with pytest.raises(gpmf.GpmfFormatError):
        list(gpmf.iter_klv(b"GPS5l\x14\x00\x10" + b"\0" * 8))
