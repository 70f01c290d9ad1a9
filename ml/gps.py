"""GPS tracks: sniff, parse and normalize the GPS a phone or camera recorded during a drive.

Every accepted format is turned into one :class:`Track` (UTC Unix seconds, WGS84 degrees,
SI units, NaN where the source has no value), and every client-caused problem into a
:class:`GpsError` that says where the file is wrong and how to fix it.

Accepted formats (``source_format``), recognised from content only, never the file name:

``gpx``
    GPX 1.0 / 1.1 (gpxpy). ``<trkpt>``; when a file has no track points, ``<rtept>`` and
    then ``<wpt>`` that carry a ``<time>``. ``<ele>`` -> alt_m; speed from GPX 1.0
    ``<speed>`` or an extension element named ``speed`` (m/s); bearing from ``<course>`` or
    an extension named ``course``/``bearing``/``heading``; accuracy_m from an extension
    named ``accuracy``/``hacc``, else ``<hdop>`` * ``HDOP_TO_ACCURACY_M``. Times without
    a zone are UTC, as the GPX schema defines.
``nmea``
    NMEA 0183 (pynmea2), talkers GP/GN/GL/GA/BD/GB/GQ. RMC gives date, time, position,
    speed (knots -> m/s) and course; GGA gives time, position, altitude (MSL) and HDOP.
    RMC and GGA of the same UTC time are merged into one fix; GGA takes its date from the
    nearest RMC. Void fixes (RMC status V, GGA quality 0) and lines that do not parse
    (bad checksum, ...) are skipped; a file where nothing parses is ``malformed``.
``gpslogger_csv``
    GPSLogger for Android CSV, both the 18-column header
    ``time,lat,lon,elevation,accuracy,bearing,speed,satellites,provider,hdop,vdop,pdop,
    geoidheight,ageofdgpsdata,dgpsid,activity,battery,annotation`` and the newer one that
    appends ``timestamp_ms,time_offset,distance,starttimestamp_ms,profile_name,
    battery_charging``. ``time`` is ISO 8601 with ``Z`` or an offset (``timestamp_ms``
    is used when ``time`` is empty).
``csv``
    Generic comma-separated file with one header line. Column names are matched
    case-insensitively; the first name in each list that is present is used:

    ============  ==================================================================
    field         accepted header names
    ============  ==================================================================
    time          ``t_s``, ``unix_s``, ``epoch_s`` (Unix seconds, UTC), or ``time``,
                  ``timestamp``, ``datetime``, ``time_utc`` (ISO 8601 with ``Z`` or an
                  offset such as ``+02:00``; a plain number there is Unix seconds)
    lat_deg       ``lat_deg``, ``lat``, ``latitude``
    lon_deg       ``lon_deg``, ``lon``, ``lng``, ``long``, ``longitude``
    alt_m         ``alt_m``, ``alt``, ``altitude``, ``altitude_m``, ``elevation``, ``ele``
    speed_mps     ``speed_mps``, ``speed``, ``speed_m_s`` (metres per second)
    bearing_deg   ``bearing_deg``, ``bearing``, ``course``, ``course_deg``, ``heading``,
                  ``heading_deg`` (clockwise from north)
    accuracy_m    ``accuracy_m``, ``accuracy``, ``hacc``, ``horizontal_accuracy_m``; else
                  ``hdop`` * ``HDOP_TO_ACCURACY_M``
    ============  ==================================================================

    ISO times without a zone are refused (``no_timezone``): a phone's local time would
    silently shift the whole drive. The storage format written by ``ml.track.write_track_csv``
    is itself a valid generic CSV.
``geojson``
    A FeatureCollection (or a single Feature) of Point features whose properties carry
    ``time``/``timestamp`` (ISO 8601 with zone, or Unix seconds), and/or LineString /
    MultiLineString / MultiPoint features whose properties carry ``coordTimes`` (the
    togeojson convention) or ``times``, one per coordinate. Coordinates are
    ``[lon, lat(, alt)]``. Optional Point properties: ``speed``/``speed_mps``,
    ``bearing``/``course``/``heading``, ``accuracy``/``accuracy_m``.
``gpmf``
    GPS in a GoPro MP4 (see :func:`track_from_mp4` and ``ml.gpmf``).
``mapconstruction_xyt``
    A mapconstruction.org trip file (Ahmed et al. 2015 benchmark): one fix a line,
    ``x y t`` separated by blanks, x/y metres in a UTM zone, t Unix seconds (UTC). The file
    does not name its zone, so ``parse_gps`` assumes the benchmark's Chicago convention,
    UTM 16N (``MAPCONSTRUCTION_CHICAGO_CRS``, checked in shared/data/mapconstruction's
    README); other cities go through :func:`parse_mapconstruction_trip` with their CRS.
    Recognised only when the first lines are three numbers with x, y in UTM range and t
    between 1980 and 2100 (relative-time trips are not sniffed).
``exif_jpeg``
    A JPEG photo with EXIF GPS (GPSLatitude/GPSLongitude; time from GPSDateStamp +
    GPSTimeStamp, which EXIF defines as UTC, else DateTimeOriginal + OffsetTimeOriginal).
    One photo is one fix, and a Track needs two, so ``parse_gps`` on a single JPEG always
    raises ``too_few_points`` (after checking the photo's GPS): the upload API takes one
    file per GPS track. A set of photos of one drive becomes a track with
    :func:`track_from_photos` (one point per photo, ordered by capture time). Sniffed only
    when the APP1 Exif segment in the first bytes points to a GPS IFD: other JPEGs are not
    GPS files.

Points are kept in file order. Exact consecutive repeats (same time and position) are
dropped; any other non-increasing time is an error naming the point.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import os
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, date, datetime, timedelta
from datetime import time as dtime
from typing import Any, TypeVar

import av
import gpxpy
import gpxpy.gpx
import numpy as np
import pynmea2
from pyproj import Transformer

from ml.gpmf import GpmfFixes, GpmfFormatError, read_gpmf_gps
from ml.track import TRACK_ARRAYS, Track

TEXT_FORMATS = ("gpx", "nmea", "gpslogger_csv", "csv", "geojson", "mapconstruction_xyt")
SNIFF_BYTES = 64 * 1024
# accuracy ~= HDOP x UERE; 5 m is a typical consumer-receiver user range error.
HDOP_TO_ACCURACY_M = 5.0
KNOTS_TO_MPS = 1852.0 / 3600.0

# Before GPS existed or after 2100 means a unit mix-up (ms vs s) or a broken clock.
_MIN_T_S = datetime(1980, 1, 1, tzinfo=UTC).timestamp()
_MAX_T_S = datetime(2100, 1, 1, tzinfo=UTC).timestamp()
_HALF_DAY = timedelta(hours=12)
_NAN = float("nan")
_T = TypeVar("_T")

_FIX_FORMATS = "Upload GPX, NMEA 0183 (RMC/GGA), GPSLogger CSV, CSV with time,lat,lon or GeoJSON."


class GpsError(ValueError):
    """A client-caused problem with a GPS file.

    code: short machine string; detail: what is wrong and where; fix: how the user fixes it.
    """

    def __init__(self, code: str, detail: str, fix: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail
        self.fix = fix


# --------------------------------------------------------------------------- collection


@dataclass
class _Rows:
    """Points as parsed, in file order, with a human label of where each came from."""

    where: list[str] = field(default_factory=list)
    cols: dict[str, list[float]] = field(
        default_factory=lambda: {name: [] for name in TRACK_ARRAYS}
    )

    def add(
        self,
        where: str,
        t_s: float,
        lat_deg: float,
        lon_deg: float,
        alt_m: float = _NAN,
        speed_mps: float = _NAN,
        bearing_deg: float = _NAN,
        accuracy_m: float = _NAN,
    ) -> None:
        self.where.append(where)
        values = (t_s, lat_deg, lon_deg, alt_m, speed_mps, bearing_deg, accuracy_m)
        for name, value in zip(TRACK_ARRAYS, values, strict=True):
            self.cols[name].append(value)

    def __len__(self) -> int:
        return len(self.where)


def _finalize(rows: _Rows, source_format: str) -> Track:
    """Validate parsed points and build the Track; every check names the first bad point."""
    if len(rows) == 0:
        raise GpsError("too_few_points", "the file contains no GPS points", _FIX_FORMATS)
    arrays = {name: np.asarray(values, dtype=np.float64) for name, values in rows.cols.items()}
    _check_coordinates(arrays["lat_deg"], arrays["lon_deg"], rows.where)
    _check_time_range(arrays["t_s"], rows.where)
    keep = _not_repeated(arrays["t_s"], arrays["lat_deg"], arrays["lon_deg"])
    arrays = {name: arr[keep] for name, arr in arrays.items()}
    where = [w for w, k in zip(rows.where, keep, strict=True) if k]
    _check_time_order(arrays["t_s"], arrays["lat_deg"], arrays["lon_deg"], where)
    if len(where) < 2:
        raise GpsError(
            "too_few_points",
            f"the file has {len(where)} distinct GPS point(s); a track needs at least 2",
            "Record for longer, or upload the whole track instead of a single fix.",
        )
    return Track(
        t_s=arrays["t_s"],
        lat_deg=arrays["lat_deg"],
        lon_deg=arrays["lon_deg"],
        alt_m=arrays["alt_m"],
        speed_mps=arrays["speed_mps"],
        bearing_deg=arrays["bearing_deg"],
        accuracy_m=arrays["accuracy_m"],
        source_format=source_format,
    )


def _check_coordinates(lat_deg: np.ndarray, lon_deg: np.ndarray, where: Sequence[str]) -> None:
    bad = ~((np.abs(lat_deg) <= 90.0) & (np.abs(lon_deg) <= 180.0))
    if not bad.any():
        return
    i = int(np.argmax(bad))
    raise GpsError(
        "coordinates_out_of_range",
        f"{where[i]}: lat={float(lat_deg[i])!r}, lon={float(lon_deg[i])!r} is outside "
        "lat -90..90 / lon -180..180",
        "Check that latitude and longitude are decimal degrees (WGS84) and not swapped.",
    )


def _check_time_range(t_s: np.ndarray, where: Sequence[str]) -> None:
    bad = ~((t_s >= _MIN_T_S) & (t_s < _MAX_T_S))
    if not bad.any():
        return
    i = int(np.argmax(bad))
    raise GpsError(
        "time_out_of_range",
        f"{where[i]}: time {float(t_s[i])!r} s is not between 1980 and 2100",
        "Write times as Unix seconds (not milliseconds) or ISO 8601, and check the clock.",
    )


def _not_repeated(t_s: np.ndarray, lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """Mask dropping points that repeat the previous one exactly (loggers re-emit fixes)."""
    keep = np.ones(t_s.shape[0], dtype=bool)
    same = (t_s[1:] == t_s[:-1]) & (lat_deg[1:] == lat_deg[:-1]) & (lon_deg[1:] == lon_deg[:-1])
    keep[1:] = ~same
    return keep


def _check_time_order(
    t_s: np.ndarray, lat_deg: np.ndarray, lon_deg: np.ndarray, where: Sequence[str]
) -> None:
    step = np.diff(t_s)
    if not (step <= 0).any():
        return
    i = int(np.argmax(step <= 0)) + 1
    if step[i - 1] < 0:
        raise GpsError(
            "time_backwards",
            f"{where[i]}: time {_iso(t_s[i])} is {-step[i - 1]:g} s earlier than the "
            f"previous point ({where[i - 1]}, {_iso(t_s[i - 1])})",
            "Upload one drive per file with points in recording order; merged or edited "
            "tracks must be sorted by time.",
        )
    here = f"{float(lat_deg[i])!r}, {float(lon_deg[i])!r}"
    before = f"{float(lat_deg[i - 1])!r}, {float(lon_deg[i - 1])!r}"
    raise GpsError(
        "duplicate_time",
        f"{where[i]}: same time {_iso(t_s[i])} as {where[i - 1]} but a different "
        f"position ({here} vs {before})",
        "Remove one of the two points, or log with sub-second timestamps.",
    )


def _iso(t_s: float) -> str:
    return datetime.fromtimestamp(float(t_s), tz=UTC).isoformat().replace("+00:00", "Z")


# --------------------------------------------------------------------------- sniffing

_JPEG_MAGIC = b"\xff\xd8\xff"
_BINARY_MAGIC = (b"\x89PNG", _JPEG_MAGIC, b"PK\x03\x04", b"\x1f\x8b", b"GIF8", b"%PDF")
_GPX_ROOT_RE = re.compile(r"<(?:[A-Za-z_][\w.-]*:)?gpx[\s/>]")
_GEOJSON_TYPE_RE = re.compile(
    r'"type"\s*:\s*"(?:FeatureCollection|Feature|LineString|MultiLineString|Point|MultiPoint)"'
)
_NMEA_TALKERS = ("GP", "GN", "GL", "GA", "BD", "GB", "GQ")
_NMEA_FIX_RE = re.compile(r"^\s*\$(?:" + "|".join(_NMEA_TALKERS) + r")(?:RMC|GGA),", re.MULTILINE)

# The columns every GPSLogger version writes (newer ones append more after annotation).
_GPSLOGGER_COLUMNS = frozenset(
    (
        "time",
        "lat",
        "lon",
        "elevation",
        "accuracy",
        "bearing",
        "speed",
        "satellites",
        "provider",
        "hdop",
    )
)


def sniff_gps_format(head: bytes) -> str | None:
    """Guess the format from the first bytes (up to SNIFF_BYTES); None when not a GPS file."""
    head = head[:SNIFF_BYTES]
    if head.startswith(_JPEG_MAGIC):
        return "exif_jpeg" if _jpeg_has_gps(head) else None
    if b"\0" in head or head.startswith(_BINARY_MAGIC) or head[4:8] == b"ftyp":
        return None
    text = head.decode("utf-8", errors="replace").lstrip("\ufeff \t\r\n")
    if text.startswith("<"):
        return "gpx" if _GPX_ROOT_RE.search(text) else None
    if text.startswith("{"):
        return "geojson" if _GEOJSON_TYPE_RE.search(text) else None
    if _NMEA_FIX_RE.search(text):
        return "nmea"
    return _sniff_csv(text) or _sniff_xyt(text)


def _sniff_csv(text: str) -> str | None:
    first_line = text.split("\n", 1)[0]
    names = set(_header_names(first_line))
    if names >= _GPSLOGGER_COLUMNS:
        return "gpslogger_csv"
    if _resolve_columns(names) is not None:
        return "csv"
    return None


def _header_names(line: str) -> list[str]:
    row = next(csv.reader([line]), [])
    return [name.strip().lstrip("\ufeff").lower() for name in row]


# --------------------------------------------------------------------------- entry point


def parse_gps(data: bytes, fmt: str | None = None) -> Track:
    """Parse a GPS file's bytes; fmt None sniffs the content. Raises GpsError."""
    if not data.strip():
        raise GpsError("empty", "the GPS file is empty", "Upload the GPS file the phone recorded.")
    if fmt is None:
        fmt = sniff_gps_format(data[:SNIFF_BYTES])
        if fmt is None:
            raise GpsError(
                "unknown_format",
                "the content is not GPX, NMEA, GPSLogger CSV, CSV or GeoJSON",
                _FIX_FORMATS,
            )
    parser = _PARSERS.get(fmt)
    if parser is None:
        raise GpsError(
            "unknown_format",
            f"format {fmt!r} cannot be parsed from bytes; use one of {', '.join(TEXT_FORMATS)}",
            "GoPro MP4 GPS is read from the video itself; otherwise " + _FIX_FORMATS,
        )
    return _finalize(parser(data), fmt)


def _decode_utf8(data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise GpsError(
            "malformed",
            f"line {line} (byte {exc.start}) is not valid UTF-8 text",
            "Export the file as UTF-8 text; binary files are not GPS tracks.",
        ) from exc


# --------------------------------------------------------------------------- GPX

_XML_ENCODING_RE = re.compile(rb"""^\s*<\?xml[^>]*encoding\s*=\s*["']([A-Za-z0-9._-]+)["']""")
_GPX_SPEED_TAGS = frozenset({"speed"})
_GPX_BEARING_TAGS = frozenset({"course", "bearing", "heading"})
_GPX_ACCURACY_TAGS = frozenset({"accuracy", "hacc", "horizontal_accuracy"})


def _parse_gpx(data: bytes) -> _Rows:
    text = _decode_xml(data)
    # GPX never needs entities; refusing them rules out entity-expansion attacks.
    if "<!ENTITY" in text:
        raise GpsError(
            "malformed",
            "the GPX declares XML entities",
            "Export a plain GPX file.",
        )
    try:
        gpx = gpxpy.parse(text)
    except (gpxpy.gpx.GPXException, ValueError) as exc:
        raise GpsError(
            "malformed",
            f"the GPX is not valid XML/GPX: {exc}",
            "Re-export the GPX; it may be truncated (the upload may have been cut off).",
        ) from exc
    rows = _Rows()
    for where, point in _gpx_points(gpx):
        _add_gpx_point(rows, where, point)
    return rows


def _decode_xml(data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        match = _XML_ENCODING_RE.match(data)
        if match is None:
            return _decode_utf8(data)  # raises with the position
        try:
            return data.decode(match.group(1).decode("ascii"))
        except (LookupError, UnicodeDecodeError) as exc:
            raise GpsError(
                "malformed",
                f"the GPX cannot be decoded as its declared encoding {match.group(1)!r}",
                "Export the GPX as UTF-8.",
            ) from exc


def _gpx_points(gpx: gpxpy.gpx.GPX) -> list[tuple[str, Any]]:
    """Track points; when there are none, timed route points, then timed waypoints."""
    trkpts: list[tuple[str, Any]] = []
    for ti, track in enumerate(gpx.tracks, 1):
        for si, segment in enumerate(track.segments, 1):
            for point in segment.points:
                label = f"trkpt {len(trkpts) + 1} (track {ti}, segment {si})"
                trkpts.append((label, point))
    if trkpts:
        _require_gpx_times(trkpts)
        return trkpts
    rtepts = [
        (f"rtept {i} (route {ri})", p)
        for ri, route in enumerate(gpx.routes, 1)
        for i, p in enumerate(route.points, 1)
        if p.time is not None
    ]
    if rtepts:
        return rtepts
    wpts = [(f"wpt {i}", p) for i, p in enumerate(gpx.waypoints, 1) if p.time is not None]
    if wpts:
        return wpts
    raise GpsError(
        "no_timestamps",
        "the GPX has no <trkpt>, and no <rtept>/<wpt> with a <time>",
        "Export the recorded track (not a planned route) with timestamps.",
    )


def _require_gpx_times(points: Sequence[tuple[str, Any]]) -> None:
    missing = [where for where, p in points if p.time is None]
    if not missing:
        return
    detail = (
        "no <trkpt> has a <time>"
        if len(missing) == len(points)
        else f"{missing[0]} has no <time> ({len(missing)} of {len(points)} points lack one)"
    )
    raise GpsError(
        "no_timestamps",
        detail,
        "Export the recorded track with timestamps; planned routes have no times.",
    )


def _add_gpx_point(rows: _Rows, where: str, point: Any) -> None:
    extras = _gpx_extension_values(point)
    hdop = _float_or_nan(point.horizontal_dilution)
    accuracy_m = extras.get("accuracy", hdop * HDOP_TO_ACCURACY_M)
    rows.add(
        where,
        _datetime_to_s(point.time, naive_is_utc=True),
        float(point.latitude),
        float(point.longitude),
        alt_m=_float_or_nan(point.elevation),
        # rtept/wpt have no <speed> in gpxpy's model, only trkpt does (GPX 1.0).
        speed_mps=_first_finite(
            _float_or_nan(getattr(point, "speed", None)), extras.get("speed", _NAN)
        ),
        bearing_deg=_first_finite(
            _float_or_nan(getattr(point, "course", None)), extras.get("bearing", _NAN)
        ),
        accuracy_m=accuracy_m,
    )


def _gpx_extension_values(point: Any) -> dict[str, float]:
    """speed/bearing/accuracy from any extension element with a matching local name."""
    found: dict[str, float] = {}
    for root in getattr(point, "extensions", None) or []:
        for element in root.iter():
            tag = str(element.tag).rsplit("}", 1)[-1].rsplit(":", 1)[-1].lower()
            key = _gpx_extension_key(tag)
            value = _float_or_nan((element.text or "").strip() or None)
            if key is not None and key not in found and math.isfinite(value):
                found[key] = value
    return found


def _gpx_extension_key(tag: str) -> str | None:
    if tag in _GPX_SPEED_TAGS:
        return "speed"
    if tag in _GPX_BEARING_TAGS:
        return "bearing"
    if tag in _GPX_ACCURACY_TAGS:
        return "accuracy"
    return None


# --------------------------------------------------------------------------- NMEA


_NMEA_FIX_TYPES = ("RMC", "GGA")
_NMEA_SHAPE_RE = re.compile(r"\$[A-Z]{5},[^*]*\*[0-9A-Fa-f]{2}$")


@dataclass
class _NmeaFix:
    where: str
    tod: dtime  # naive UTC time of day
    day: date | None
    lat_deg: float
    lon_deg: float
    alt_m: float = _NAN
    speed_mps: float = _NAN
    bearing_deg: float = _NAN
    accuracy_m: float = _NAN


@dataclass
class _NmeaStats:
    sentences: int = 0
    skipped: int = 0
    first_skipped: str = ""
    gga_fixes: int = 0
    rmc_dates: int = 0


def _parse_nmea(data: bytes) -> _Rows:
    stats = _NmeaStats()
    fixes: list[_NmeaFix] = []
    for lineno, line in enumerate(_decode_utf8(data).splitlines(), 1):
        start = line.find("$")
        if start < 0:
            continue
        fix = _nmea_line_fix(line[start:].strip(), f"line {lineno}", stats)
        if fix is not None:
            _merge_nmea_fix(fixes, fix)
    if stats.sentences == 0:
        raise GpsError(
            "malformed",
            f"no line is a valid NMEA 0183 sentence ({stats.skipped} skipped, first: "
            f"{stats.first_skipped or 'none'})",
            "Upload the raw NMEA log ($GPRMC/$GPGGA lines with checksums).",
        )
    if not fixes:
        raise GpsError(
            "too_few_points",
            f"none of the {stats.sentences} NMEA sentences is a valid RMC/GGA fix "
            "(void RMC or GGA without fix only)",
            "Start recording after the receiver has a GPS fix.",
        )
    if stats.rmc_dates == 0:
        raise GpsError(
            "no_timestamps",
            f"the NMEA log has {stats.gga_fixes} GGA fixes but no RMC sentence with a date, "
            "so the day of the drive is unknown",
            "Enable RMC sentences in the logger (GGA carries only the time of day), "
            "or export GPX instead.",
        )
    return _nmea_rows(fixes)


def _nmea_line_fix(sentence: str, where: str, stats: _NmeaStats) -> _NmeaFix | None:
    # Phones log 5-10 GSV/GSA/VTG sentences per epoch; decoding them would only be discarded.
    if sentence[3:6] not in _NMEA_FIX_TYPES and _NMEA_SHAPE_RE.match(sentence):
        stats.sentences += 1
        return None
    try:
        msg = pynmea2.parse(sentence)
        stats.sentences += 1
        if isinstance(msg, pynmea2.types.talker.RMC):
            return _rmc_fix(msg, where, stats)
        if isinstance(msg, pynmea2.types.talker.GGA):
            return _gga_fix(msg, where, stats)
        return None
    except (pynmea2.ParseError, ValueError, TypeError) as exc:
        # pynmea2 decodes fields lazily, so a bad field surfaces as ValueError here.
        stats.skipped += 1
        if not stats.first_skipped:
            stats.first_skipped = f"{where}: {_exception_reason(exc)}"
        return None


def _exception_reason(exc: Exception) -> str:
    # pynmea2 packs (message, fields) into one tuple argument; the fields are noise here.
    reason: Any = exc.args[0] if exc.args else type(exc).__name__
    while isinstance(reason, tuple) and reason:
        reason = reason[0]
    return str(reason)


def _nmea_lat_lon(msg: Any) -> tuple[float, float] | None:
    # pynmea2 maps an empty lat/lon field to 0.0; that is "no fix", not the Gulf of Guinea.
    if not msg.lat or not msg.lon:
        return None
    return float(msg.latitude), float(msg.longitude)


def _rmc_fix(msg: Any, where: str, stats: _NmeaStats) -> _NmeaFix | None:
    position = _nmea_lat_lon(msg)
    if msg.status != "A" or msg.timestamp is None or position is None:
        return None
    day = msg.datestamp
    if day is not None:
        stats.rmc_dates += 1
    speed_knots = _float_or_nan(msg.spd_over_grnd)
    return _NmeaFix(
        where,
        msg.timestamp.replace(tzinfo=None),
        day,
        *position,
        speed_mps=speed_knots * KNOTS_TO_MPS,
        bearing_deg=_float_or_nan(msg.true_course),
    )


def _gga_fix(msg: Any, where: str, stats: _NmeaStats) -> _NmeaFix | None:
    position = _nmea_lat_lon(msg)
    if not msg.gps_qual or msg.timestamp is None or position is None:
        return None
    stats.gga_fixes += 1
    return _NmeaFix(
        where,
        msg.timestamp.replace(tzinfo=None),
        None,
        *position,
        alt_m=_float_or_nan(msg.altitude),
        accuracy_m=_float_or_nan(msg.horizontal_dil) * HDOP_TO_ACCURACY_M,
    )


def _merge_nmea_fix(fixes: list[_NmeaFix], fix: _NmeaFix) -> None:
    """Receivers emit RMC and GGA for the same epoch back to back: fold them into one fix."""
    if not fixes or fixes[-1].tod != fix.tod:
        fixes.append(fix)
        return
    last = fixes[-1]
    last.day = last.day or fix.day
    for name in ("alt_m", "speed_mps", "bearing_deg", "accuracy_m"):
        if math.isnan(getattr(last, name)):
            setattr(last, name, getattr(fix, name))


def _nmea_rows(fixes: list[_NmeaFix]) -> _Rows:
    stamps = _nmea_datetimes(fixes)
    rows = _Rows()
    for fix, stamp in zip(fixes, stamps, strict=True):
        rows.add(
            fix.where,
            stamp.replace(tzinfo=UTC).timestamp(),
            fix.lat_deg,
            fix.lon_deg,
            alt_m=fix.alt_m,
            speed_mps=fix.speed_mps,
            bearing_deg=fix.bearing_deg,
            accuracy_m=fix.accuracy_m,
        )
    return rows


def _nmea_datetimes(fixes: list[_NmeaFix]) -> list[datetime]:
    """Give every fix a full UTC datetime; undated GGA fixes borrow the nearest RMC date."""
    stamps: list[datetime | None] = [
        datetime.combine(f.day, f.tod) if f.day is not None else None for f in fixes
    ]
    dated = [i for i, s in enumerate(stamps) if s is not None]
    if not dated:
        return []
    # Forward from each dated fix, then backward before the first: a time of day that
    # jumps by more than 12 h crossed midnight.
    for i in range(dated[0] + 1, len(fixes)):
        stamps[i] = stamps[i] or _near_day(fixes[i].tod, _known(stamps[i - 1]))
    for i in range(dated[0] - 1, -1, -1):
        stamps[i] = _near_day(fixes[i].tod, _known(stamps[i + 1]))
    return [_known(s) for s in stamps]


def _near_day(tod: dtime, neighbour: datetime) -> datetime:
    candidate = datetime.combine(neighbour.date(), tod)
    if candidate - neighbour > _HALF_DAY:
        return candidate - timedelta(days=1)
    if neighbour - candidate > _HALF_DAY:
        return candidate + timedelta(days=1)
    return candidate


def _known(stamp: datetime | None) -> datetime:
    if stamp is None:  # the passes in _nmea_datetimes fill every slot before reading it
        raise AssertionError("NMEA fix left without a date")
    return stamp


# --------------------------------------------------------------------------- CSV


@dataclass(frozen=True)
class _CsvColumns:
    """Resolved column names (lower-case header names) for one CSV dialect."""

    time: str
    time_is_unix: bool
    lat: str
    lon: str
    alt: str | None = None
    speed: str | None = None
    bearing: str | None = None
    accuracy: str | None = None
    hdop: str | None = None
    time_ms_fallback: str | None = None


_UNIX_TIME_NAMES = ("t_s", "unix_s", "epoch_s")
_ISO_TIME_NAMES = ("time", "timestamp", "datetime", "time_utc")
_LAT_NAMES = ("lat_deg", "lat", "latitude")
_LON_NAMES = ("lon_deg", "lon", "lng", "long", "longitude")
_ALT_NAMES = ("alt_m", "alt", "altitude", "altitude_m", "elevation", "ele")
_SPEED_NAMES = ("speed_mps", "speed", "speed_m_s")
_BEARING_NAMES = ("bearing_deg", "bearing", "course", "course_deg", "heading", "heading_deg")
_ACCURACY_NAMES = ("accuracy_m", "accuracy", "hacc", "horizontal_accuracy_m")

_GPSLOGGER = _CsvColumns(
    time="time",
    time_is_unix=False,
    lat="lat",
    lon="lon",
    alt="elevation",
    speed="speed",
    bearing="bearing",
    accuracy="accuracy",
    hdop="hdop",
    time_ms_fallback="timestamp_ms",
)


def _pick(names: Iterable[str], present: set[str]) -> str | None:
    return next((name for name in names if name in present), None)


def _resolve_columns(present: set[str]) -> _CsvColumns | None:
    unix = _pick(_UNIX_TIME_NAMES, present)
    time_col = unix or _pick(_ISO_TIME_NAMES, present)
    lat = _pick(_LAT_NAMES, present)
    lon = _pick(_LON_NAMES, present)
    if time_col is None or lat is None or lon is None:
        return None
    return _CsvColumns(
        time=time_col,
        time_is_unix=unix is not None,
        lat=lat,
        lon=lon,
        alt=_pick(_ALT_NAMES, present),
        speed=_pick(_SPEED_NAMES, present),
        bearing=_pick(_BEARING_NAMES, present),
        accuracy=_pick(_ACCURACY_NAMES, present),
        hdop="hdop" if "hdop" in present else None,
    )


def _gpslogger_columns(present: set[str]) -> _CsvColumns | None:
    return _GPSLOGGER if present >= _GPSLOGGER_COLUMNS else None


def _parse_gpslogger_csv(data: bytes) -> _Rows:
    return _parse_csv_with(data, _gpslogger_columns)


def _parse_generic_csv(data: bytes) -> _Rows:
    return _parse_csv_with(data, _resolve_columns)


def _parse_csv_with(data: bytes, resolve: Callable[[set[str]], _CsvColumns | None]) -> _Rows:
    reader = csv.reader(io.StringIO(_decode_utf8(data)))
    header: list[str] = []
    for record in reader:
        header = [name.strip().lower() for name in record]
        if any(header):
            break
    columns = resolve(set(header))
    if columns is None:
        raise GpsError(
            "malformed",
            f"line {reader.line_num}: the CSV header {','.join(header)!r} lacks a time, lat "
            "or lon column",
            "Name the columns t_s (or time, ISO 8601 with zone), lat and lon.",
        )
    index = {name: i for i, name in reversed(list(enumerate(header)))}
    rows = _Rows()
    for record in reader:
        if not any(cell.strip() for cell in record):
            continue
        _add_csv_record(rows, f"line {reader.line_num}", record, index, columns)
    return rows


def _add_csv_record(
    rows: _Rows, where: str, record: list[str], index: dict[str, int], columns: _CsvColumns
) -> None:
    def cell(name: str | None) -> str:
        i = index.get(name) if name is not None else None
        return record[i].strip() if i is not None and i < len(record) else ""

    raw_time = cell(columns.time)
    if raw_time:
        t_s = _parse_time_text(raw_time, where, numeric_ok=True)
    elif columns.time_ms_fallback and cell(columns.time_ms_fallback):
        t_s = _required_float(cell(columns.time_ms_fallback), where, "timestamp_ms") / 1000.0
    else:
        raise GpsError(
            "no_timestamps",
            f"{where}: the {columns.time!r} column is empty",
            "Every row needs a time; export the log with timestamps.",
        )
    accuracy_m = _csv_float(cell(columns.accuracy), where, columns.accuracy)
    if math.isnan(accuracy_m):
        accuracy_m = _csv_float(cell(columns.hdop), where, "hdop") * HDOP_TO_ACCURACY_M
    rows.add(
        where,
        t_s,
        _required_float(cell(columns.lat), where, columns.lat),
        _required_float(cell(columns.lon), where, columns.lon),
        alt_m=_csv_float(cell(columns.alt), where, columns.alt),
        speed_mps=_csv_float(cell(columns.speed), where, columns.speed),
        bearing_deg=_csv_float(cell(columns.bearing), where, columns.bearing),
        accuracy_m=accuracy_m,
    )


def _csv_float(raw: str, where: str, name: str | None) -> float:
    if not raw:
        return _NAN
    return _required_float(raw, where, name or "?")


# --------------------------------------------------------------------------- GeoJSON

_GEOJSON_TIME_KEYS = ("time", "timestamp", "datetime")
_GEOJSON_LINE_TIME_KEYS = ("coordTimes", "times")
_GEOJSON_SPEED_KEYS = ("speed_mps", "speed")
_GEOJSON_BEARING_KEYS = ("bearing_deg", "bearing", "course", "heading")
_GEOJSON_ACCURACY_KEYS = ("accuracy_m", "accuracy")
_GEOJSON_GEOMETRIES = ("Point", "LineString", "MultiLineString", "MultiPoint")
_GEOJSON_FIX = (
    "Export standard GeoJSON: Point features with properties.time, or LineString features "
    "with properties.coordTimes; coordinates are [lon, lat(, alt)] numbers."
)


def _parse_geojson(data: bytes) -> _Rows:
    try:
        doc = json.loads(_decode_utf8(data))
    except RecursionError as exc:
        raise GpsError(
            "malformed", "the JSON is nested too deeply", "Upload a flat GeoJSON."
        ) from exc
    except json.JSONDecodeError as exc:
        raise GpsError(
            "malformed",
            f"line {exc.lineno}, column {exc.colno}: invalid JSON ({exc.msg})",
            "Re-export the GeoJSON; it may be truncated.",
        ) from exc
    rows = _Rows()
    for where, feature in _geojson_features(doc):
        _add_geojson_feature(rows, where, feature)
    return rows


def _geojson_features(doc: Any) -> list[tuple[str, dict[str, Any]]]:
    kind = doc.get("type") if isinstance(doc, dict) else None
    if kind == "FeatureCollection" and isinstance(doc.get("features"), list):
        return [(f"feature {i}", f) for i, f in enumerate(doc["features"])]
    if kind == "Feature":
        return [("feature 0", doc)]
    if kind in _GEOJSON_GEOMETRIES:
        raise GpsError(
            "no_timestamps",
            f"a bare {kind} geometry carries no times",
            "Wrap it in a Feature whose properties.coordTimes lists one time per coordinate.",
        )
    raise GpsError(
        "malformed",
        "the JSON is not a GeoJSON FeatureCollection or Feature",
        "Upload a FeatureCollection of Point features with a time property, or a "
        "LineString Feature with properties.coordTimes.",
    )


def _add_geojson_feature(rows: _Rows, where: str, feature: Any) -> None:
    if not isinstance(feature, dict):
        raise GpsError("malformed", f"{where} is not a JSON object", _GEOJSON_FIX)
    geometry = feature.get("geometry")
    props = feature.get("properties")
    props = props if isinstance(props, dict) else {}
    if not isinstance(geometry, dict) or geometry.get("type") not in _GEOJSON_GEOMETRIES:
        return  # Polygons, null geometries, ... are annotations, not fixes.
    if geometry["type"] == "Point":
        _add_geojson_point(rows, where, geometry.get("coordinates"), props)
    else:
        _add_geojson_line(rows, where, geometry, props)


def _add_geojson_point(rows: _Rows, where: str, coords: Any, props: dict[str, Any]) -> None:
    stamp = next((props[k] for k in _GEOJSON_TIME_KEYS if props.get(k) is not None), None)
    if stamp is None:
        raise GpsError(
            "no_timestamps",
            f"{where}: the Point has no 'time' property",
            "Give every Point feature properties.time (ISO 8601 with zone, or Unix seconds).",
        )
    lon_deg, lat_deg, alt_m = _geojson_position(coords, where)
    rows.add(
        where,
        _json_time(stamp, where),
        lat_deg,
        lon_deg,
        alt_m=alt_m,
        speed_mps=_json_number(props, _GEOJSON_SPEED_KEYS, where),
        bearing_deg=_json_number(props, _GEOJSON_BEARING_KEYS, where),
        accuracy_m=_json_number(props, _GEOJSON_ACCURACY_KEYS, where),
    )


def _add_geojson_line(
    rows: _Rows, where: str, geometry: dict[str, Any], props: dict[str, Any]
) -> None:
    times = next((props[k] for k in _GEOJSON_LINE_TIME_KEYS if k in props), None)
    if times is None:
        raise GpsError(
            "no_timestamps",
            f"{where}: the {geometry['type']} has no properties.coordTimes",
            "Add properties.coordTimes with one ISO 8601 time per coordinate.",
        )
    coords = geometry.get("coordinates")
    parts = coords if geometry["type"] == "MultiLineString" else [coords]
    time_parts = times if geometry["type"] == "MultiLineString" else [times]
    if not isinstance(parts, list) or not isinstance(time_parts, list):
        raise GpsError("malformed", f"{where}: coordinates must be arrays", _GEOJSON_FIX)
    if len(parts) != len(time_parts):
        raise _length_mismatch(where, f"{len(parts)} lines but {len(time_parts)} time lists")
    for pi, (part, part_times) in enumerate(zip(parts, time_parts, strict=True)):
        part_where = where if len(parts) == 1 else f"{where} line {pi}"
        _add_geojson_part(rows, part_where, part, part_times)


def _add_geojson_part(rows: _Rows, where: str, coords: Any, times: Any) -> None:
    if not isinstance(coords, list) or not isinstance(times, list):
        raise GpsError("malformed", f"{where}: coordinates and times must be arrays", _GEOJSON_FIX)
    if len(coords) != len(times):
        raise _length_mismatch(where, f"{len(coords)} coordinates but {len(times)} times")
    for ci, (position, stamp) in enumerate(zip(coords, times, strict=True)):
        point_where = f"{where} coordinate {ci}"
        lon_deg, lat_deg, alt_m = _geojson_position(position, point_where)
        rows.add(point_where, _json_time(stamp, point_where), lat_deg, lon_deg, alt_m=alt_m)


def _length_mismatch(where: str, counts: str) -> GpsError:
    return GpsError(
        "malformed",
        f"{where}: {counts}",
        "coordTimes must have exactly one time per coordinate.",
    )


def _geojson_position(coords: Any, where: str) -> tuple[float, float, float]:
    if (
        not isinstance(coords, list)
        or len(coords) < 2
        or not all(_is_number(c) for c in coords[:3])
    ):
        raise GpsError(
            "malformed",
            f"{where}: coordinates {str(coords)[:60]} are not [lon, lat(, alt)] numbers",
            "Write coordinates as [longitude, latitude] or [longitude, latitude, altitude].",
        )
    alt_m = float(coords[2]) if len(coords) > 2 else _NAN
    return float(coords[0]), float(coords[1]), alt_m


def _json_number(props: dict[str, Any], keys: Sequence[str], where: str) -> float:
    value = next((props[k] for k in keys if props.get(k) is not None), None)
    if value is None:
        return _NAN
    if not _is_number(value):
        raise GpsError("malformed", f"{where}: {value!r} is not a number", _GEOJSON_FIX)
    return float(value)


def _json_time(value: Any, where: str) -> float:
    if _is_number(value):
        return float(value)
    if isinstance(value, str):
        return _parse_time_text(value, where, numeric_ok=False)
    raise GpsError(
        "no_timestamps",
        f"{where}: time {value!r} is neither ISO 8601 text nor Unix seconds",
        "Write times as ISO 8601 with zone, e.g. 2024-05-01T12:00:00Z.",
    )


def _is_number(value: Any) -> bool:
    # bool is an int in Python, but `true` is not a coordinate.
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


# --------------------------------------------------------------------------- values


def _parse_time_text(raw: str, where: str, *, numeric_ok: bool) -> float:
    """ISO 8601 with zone -> Unix seconds; a bare number is Unix seconds when numeric_ok."""
    text = raw.strip()
    if numeric_ok:
        try:
            value = float(text)
        except ValueError:
            pass
        else:
            if not math.isfinite(value):
                raise GpsError(
                    "malformed",
                    f"{where}: time {raw!r} is not finite",
                    "Write times as Unix seconds or ISO 8601 with zone.",
                )
            return value
    try:
        stamp = datetime.fromisoformat(text)
    except ValueError as exc:
        raise GpsError(
            "malformed",
            f"{where}: time {raw!r} is not ISO 8601",
            "Write times like 2024-05-01T12:00:00Z or 2024-05-01T14:00:00+02:00.",
        ) from exc
    if stamp.tzinfo is None:
        raise GpsError(
            "no_timezone",
            f"{where}: time {raw!r} has no time zone, so the UTC instant is unknown",
            "Add 'Z' for UTC or the offset (e.g. +02:00) to every time.",
        )
    return stamp.timestamp()


def _datetime_to_s(stamp: datetime, *, naive_is_utc: bool) -> float:
    if stamp.tzinfo is None and naive_is_utc:
        stamp = stamp.replace(tzinfo=UTC)
    return stamp.timestamp()


def _required_float(raw: str, where: str, name: str) -> float:
    try:
        value = float(raw)
    except ValueError:
        value = _NAN
    if not math.isfinite(value):
        raise GpsError(
            "malformed",
            f"{where}: {name} {raw!r} is not a number",
            f"Every row needs a numeric {name}.",
        )
    return value


def _float_or_nan(value: Any) -> float:
    """Optional numeric field (None, '', text) -> float, NaN when absent or unreadable."""
    if value is None or value == "":
        return _NAN
    try:
        return float(value)
    except (TypeError, ValueError):
        return _NAN


def _first_finite(*values: float) -> float:
    return next((v for v in values if math.isfinite(v)), _NAN)


# --------------------------------------------------------------------------- mapconstruction x y t

# The trip files carry no CRS; mapconstruction.org's Chicago is UTM 16N (first fix -> 41.874 N,
# -87.652 E, checked in shared/data/mapconstruction/README.md).
MAPCONSTRUCTION_CHICAGO_CRS = "EPSG:32616"
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_XYT_LINE_RE = re.compile(rf"^\s*({_NUMBER})\s+({_NUMBER})\s+({_NUMBER})\s*$")
# UTM eastings stay within ~166...834 km (false easting 500 km), northings within 0...10,000 km:
# three plain numbers outside these are something else.
_UTM_EASTING_M = (100_000.0, 900_000.0)
_UTM_NORTHING_M = (0.0, 10_000_000.0)
_XYT_SNIFF_LINES = 5
_XYT_FIX = "Write one fix per line as 'x y t' (UTM metres, Unix seconds) separated by blanks."


def _sniff_xyt(text: str) -> str | None:
    lines = [line for line in text.splitlines() if line.strip()][:_XYT_SNIFF_LINES]
    if not lines:
        return None
    for line in lines:
        match = _XYT_LINE_RE.match(line)
        if match is None:
            return None
        x_m, y_m, t_s = (float(v) for v in match.groups())
        if not (
            _UTM_EASTING_M[0] <= x_m <= _UTM_EASTING_M[1]
            and _UTM_NORTHING_M[0] <= y_m <= _UTM_NORTHING_M[1]
            and _MIN_T_S <= t_s < _MAX_T_S
        ):
            return None
    return "mapconstruction_xyt"


def parse_mapconstruction_trip(data: bytes, crs: str = MAPCONSTRUCTION_CHICAGO_CRS) -> Track:
    """A mapconstruction.org trip file ('x y t' lines, x/y metres in crs) as a Track.

    parse_gps sniffs these files but cannot know their zone and assumes Chicago's; a trip of
    another city (Berlin: EPSG:32633) is read here with its CRS. Raises GpsError.
    """
    return _finalize(_xyt_rows(data, crs), "mapconstruction_xyt")


def _parse_chicago_xyt(data: bytes) -> _Rows:
    return _xyt_rows(data, MAPCONSTRUCTION_CHICAGO_CRS)


def _xyt_rows(data: bytes, crs: str) -> _Rows:
    where: list[str] = []
    xyt: list[list[float]] = []
    for lineno, line in enumerate(_decode_utf8(data).splitlines(), 1):
        if not line.strip():
            continue
        match = _XYT_LINE_RE.match(line)
        if match is None:
            raise GpsError(
                "malformed", f"line {lineno}: {line[:60]!r} is not three numbers 'x y t'", _XYT_FIX
            )
        where.append(f"line {lineno}")
        xyt.append([float(v) for v in match.groups()])
    rows = _Rows()
    if not xyt:
        return rows
    arr = np.asarray(xyt, dtype=np.float64)
    lon_deg, lat_deg = _projected_to_wgs84(crs).transform(arr[:, 0], arr[:, 1])
    for w, t_s, lat, lon in zip(where, arr[:, 2], lat_deg, lon_deg, strict=True):
        rows.add(w, float(t_s), float(lat), float(lon))
    return rows


@functools.lru_cache(maxsize=8)
def _projected_to_wgs84(crs: str) -> Transformer:
    # always_xy: (easting, northing) -> (lon, lat) whatever axis order the CRS declares.
    return Transformer.from_crs(crs, "EPSG:4326", always_xy=True)


# --------------------------------------------------------------------------- EXIF photos

# EXIF 2.3 (CIPA DC-008) tag numbers: IFD pointers, then GPS IFD entries.
_GPS_IFD, _EXIF_IFD = 0x8825, 0x8769
_DATETIME_ORIGINAL, _OFFSET_TIME_ORIGINAL, _SUBSEC_TIME_ORIGINAL = 0x9003, 0x9011, 0x9291
_GPS_LAT_REF, _GPS_LAT, _GPS_LON_REF, _GPS_LON = 1, 2, 3, 4
_GPS_ALT_REF, _GPS_ALT, _GPS_TIME, _GPS_STATUS, _GPS_DOP = 5, 6, 7, 9, 11
_GPS_SPEED_REF, _GPS_SPEED, _GPS_TRACK_REF, _GPS_TRACK = 12, 13, 14, 15
_GPS_DATE, _GPS_H_ERROR = 29, 31
_EXIF_HEADER = b"Exif\0\0"
# GPSSpeedRef: K km/h (the EXIF default), M mph, N knots.
_EXIF_SPEED_TO_MPS = {"K": 1000.0 / 3600.0, "M": 1609.344 / 3600.0, "N": KNOTS_TO_MPS}
_PHOTO_FIX = "Upload the photo as the camera wrote it, with location tagging on (EXIF GPS kept)."


def _jpeg_exif_segment(data: bytes) -> bytes | None:
    """The APP1 Exif payload, walking the JPEG marker segments that precede the image data."""
    i = 2  # after SOI
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker in (0xDA, 0xD9):  # start of scan / end of image: no metadata after
            return None
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        payload = data[i + 4 : i + 2 + length]
        if marker == 0xE1 and payload.startswith(_EXIF_HEADER):
            return payload
        i += 2 + length
    return None


def _load_exif(segment: bytes) -> Any:
    # Lazy: Pillow comes with matplotlib; only photos need it. Exif.load reads the TIFF
    # structure without decoding pixels, so a hostile image costs no decompression.
    from PIL import Image

    exif = Image.Exif()
    exif.load(segment)
    return exif


def _jpeg_has_gps(head: bytes) -> bool:
    segment = _jpeg_exif_segment(head)
    if segment is None:
        return False
    try:
        return _GPS_IFD in _load_exif(segment)
    except Exception:  # corrupt EXIF: not recognisably a geotagged photo
        return False


def _photo_fix_rows(rows: _Rows, where: str, data: bytes) -> None:
    """Add the photo's one GPS fix; raises GpsError naming what the EXIF lacks."""
    segment = _jpeg_exif_segment(data) if data.startswith(_JPEG_MAGIC) else None
    if segment is None:
        raise GpsError("no_position", f"{where}: not a JPEG with EXIF metadata", _PHOTO_FIX)
    try:
        exif = _load_exif(segment)
        gps = dict(exif.get_ifd(_GPS_IFD))
        sub = dict(exif.get_ifd(_EXIF_IFD))
    except Exception as exc:  # Pillow raises many types on a corrupt TIFF structure
        raise GpsError("malformed", f"{where}: the EXIF is corrupt ({exc})", _PHOTO_FIX) from exc
    if _GPS_LAT not in gps or _GPS_LON not in gps:
        raise GpsError("no_position", f"{where}: the EXIF has no GPS position", _PHOTO_FIX)
    if str(gps.get(_GPS_STATUS, "A")).strip() == "V":
        raise GpsError(
            "no_position",
            f"{where}: GPSStatus is V (the receiver had no fix when the photo was taken)",
            "Wait for a GPS fix before taking photos.",
        )
    dop = _exif_float(gps.get(_GPS_DOP))
    rows.add(
        where,
        _photo_time_s(gps, sub, where),
        _exif_degrees(gps.get(_GPS_LAT), gps.get(_GPS_LAT_REF), "S", where),
        _exif_degrees(gps.get(_GPS_LON), gps.get(_GPS_LON_REF), "W", where),
        alt_m=_exif_altitude_m(gps),
        speed_mps=_exif_float(gps.get(_GPS_SPEED))
        * _EXIF_SPEED_TO_MPS.get(str(gps.get(_GPS_SPEED_REF, "K")).strip(), _NAN),
        # GPSTrackRef M is magnetic: converting needs the declination, so it is left out.
        bearing_deg=_exif_float(gps.get(_GPS_TRACK))
        if str(gps.get(_GPS_TRACK_REF, "T")).strip() == "T"
        else _NAN,
        # GPSDOP is HDOP or PDOP (2-D / 3-D measure mode); PDOP >= HDOP errs on the safe side.
        accuracy_m=_first_finite(_exif_float(gps.get(_GPS_H_ERROR)), dop * HDOP_TO_ACCURACY_M),
    )


def _photo_time_s(gps: dict[int, Any], sub: dict[int, Any], where: str) -> float:
    """GPS date + time (UTC by the EXIF definition), else the camera clock with its offset."""
    day, hms = gps.get(_GPS_DATE), gps.get(_GPS_TIME)
    if day and hms is not None:
        return _exif_parsed(where, lambda: _gps_time_s(str(day), hms))
    original = sub.get(_DATETIME_ORIGINAL)
    if not original:
        raise GpsError("no_timestamps", f"{where}: the EXIF has no time", _PHOTO_FIX)
    offset = sub.get(_OFFSET_TIME_ORIGINAL)
    if not offset:
        raise GpsError(
            "no_timezone",
            f"{where}: no GPS time, and DateTimeOriginal {original!r} has no "
            "OffsetTimeOriginal, so the UTC instant is unknown",
            "Set the camera to record GPS time, or its time zone.",
        )
    subsec = str(sub.get(_SUBSEC_TIME_ORIGINAL, "")).strip()
    fraction_s = float("0." + subsec) if subsec.isdigit() else 0.0
    text = f"{original} {offset}".strip()
    stamp = _exif_parsed(where, lambda: datetime.strptime(text, "%Y:%m:%d %H:%M:%S %z"))
    return stamp.timestamp() + fraction_s


def _gps_time_s(day: str, hms: Any) -> float:
    midnight = datetime.strptime(day.strip(), "%Y:%m:%d").replace(tzinfo=UTC)
    hour, minute, second = (float(v) for v in hms)
    return midnight.timestamp() + 3600.0 * hour + 60.0 * minute + second


def _exif_parsed(where: str, parse: Callable[[], _T]) -> _T:
    try:
        return parse()
    except (TypeError, ValueError) as exc:
        raise GpsError(
            "malformed", f"{where}: the EXIF time is invalid ({exc})", _PHOTO_FIX
        ) from exc


def _exif_degrees(value: Any, ref: Any, negative_ref: str, where: str) -> float:
    """(degrees, minutes, seconds) rationals + N/S or E/W reference -> signed degrees."""
    try:
        deg, minutes, seconds = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise GpsError(
            "malformed", f"{where}: GPS coordinate {value!r} is not (deg, min, sec)", _PHOTO_FIX
        ) from exc
    magnitude = deg + minutes / 60.0 + seconds / 3600.0
    return -magnitude if str(ref).strip().upper() == negative_ref else magnitude


def _exif_altitude_m(gps: dict[int, Any]) -> float:
    alt_m = _exif_float(gps.get(_GPS_ALT))
    below_sea_level = gps.get(_GPS_ALT_REF) in (1, b"\x01")
    return -alt_m if below_sea_level else alt_m


def _exif_float(value: Any) -> float:
    """An EXIF rational (or number) -> float; NaN when absent or 0/0."""
    try:
        out = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return _NAN
    return out if math.isfinite(out) else _NAN


def _parse_exif_jpeg(data: bytes) -> _Rows:
    """parse_gps on one photo: check its fix, then refuse it (a Track needs two points)."""
    rows = _Rows()
    _photo_fix_rows(rows, "the photo", data)
    lat_deg, lon_deg = np.asarray(rows.cols["lat_deg"]), np.asarray(rows.cols["lon_deg"])
    t_s = np.asarray(rows.cols["t_s"])
    _check_coordinates(lat_deg, lon_deg, rows.where)
    _check_time_range(t_s, rows.where)
    raise GpsError(
        "too_few_points",
        f"a photo is a single GPS fix ({lat_deg[0]:.6f}, {lon_deg[0]:.6f} at {_iso(t_s[0])}); "
        "a track needs at least 2 points",
        "Upload the GPS log recorded during the drive (GPX, NMEA 0183, CSV or GeoJSON).",
    )


def track_from_photos(photos: Iterable[bytes | str | os.PathLike[str]]) -> Track:
    """One 'exif_jpeg' point per geotagged photo (JPEG bytes or a path), in capture order.

    A set of photos (a folder, a multi-file upload) need not list them in capture order, so
    points are sorted by time; two photos of one instant at different places are a
    duplicate_time error, as in any track. Raises GpsError.
    """
    rows = _Rows()
    for i, photo in enumerate(photos):
        if isinstance(photo, bytes):
            _photo_fix_rows(rows, f"photo {i}", photo)
        else:
            path = os.fspath(photo)
            with open(path, "rb") as fh:
                _photo_fix_rows(rows, f"photo {i} ({os.path.basename(path)})", fh.read())
    return _finalize(_sorted_by_time(rows), "exif_jpeg")


def _sorted_by_time(rows: _Rows) -> _Rows:
    order = np.argsort(np.asarray(rows.cols["t_s"], dtype=np.float64), kind="stable")
    out = _Rows()
    out.where = [rows.where[i] for i in order]
    out.cols = {name: [values[i] for i in order] for name, values in rows.cols.items()}
    return out


_PARSERS: dict[str, Callable[[bytes], _Rows]] = {
    "gpx": _parse_gpx,
    "nmea": _parse_nmea,
    "gpslogger_csv": _parse_gpslogger_csv,
    "csv": _parse_generic_csv,
    "geojson": _parse_geojson,
    "mapconstruction_xyt": _parse_chicago_xyt,
    "exif_jpeg": _parse_exif_jpeg,
}


# --------------------------------------------------------------------------- GoPro MP4


def track_from_mp4(path: str | os.PathLike[str]) -> Track | None:
    """GPS of a GoPro MP4 (GPMF GPS5/GPS9) as a 'gpmf' Track; None when it carries no GPS."""
    try:
        fixes = read_gpmf_gps(path)
    except av.error.FFmpegError as exc:
        if isinstance(exc, FileNotFoundError):
            raise  # our caller passed a wrong path; not the user's fault
        raise GpsError(
            "malformed",
            f"the video cannot be read as MP4/MOV: {exc}",
            "Upload the original file from the camera.",
        ) from exc
    except GpmfFormatError as exc:
        raise GpsError(
            "malformed",
            f"the GoPro telemetry track is corrupt: {exc}",
            "Upload the original file from the camera (not a re-encoded copy).",
        ) from exc
    if fixes is None:
        return None
    return _finalize(_gpmf_rows(fixes), "gpmf")


def _gpmf_rows(fixes: GpmfFixes) -> _Rows:
    rows = _Rows()
    for i in range(fixes.t_s.shape[0]):
        rows.add(
            f"GPS sample {i}",
            float(fixes.t_s[i]),
            float(fixes.lat_deg[i]),
            float(fixes.lon_deg[i]),
            alt_m=float(fixes.alt_m[i]),
            speed_mps=float(fixes.speed_mps[i]),
            accuracy_m=float(fixes.dop[i]) * HDOP_TO_ACCURACY_M,
        )
    return rows
