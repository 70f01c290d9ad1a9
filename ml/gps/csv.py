"""CSV: GPSLogger for Android's logs (``gpslogger_csv``) and generic CSV with a header (``csv``).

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
    silently shift the whole drive. The storage format written by
    ``ml.track.write_track_csv`` is itself a valid generic CSV.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from ml.gps.base import (
    HDOP_TO_ACCURACY_M,
    NAN,
    GpsError,
    Rows,
    SniffHead,
    decode_utf8,
    parse_time_text,
    required_float,
)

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


def _parse_gpslogger_csv(data: bytes) -> Rows:
    return _parse_csv_with(data, _gpslogger_columns)


def _parse_generic_csv(data: bytes) -> Rows:
    return _parse_csv_with(data, _resolve_columns)


def _parse_csv_with(data: bytes, resolve: Callable[[set[str]], _CsvColumns | None]) -> Rows:
    reader = csv.reader(io.StringIO(decode_utf8(data)))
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
    rows = Rows()
    for record in reader:
        if not any(cell.strip() for cell in record):
            continue
        _add_csv_record(rows, f"line {reader.line_num}", record, index, columns)
    return rows


def _add_csv_record(
    rows: Rows, where: str, record: list[str], index: dict[str, int], columns: _CsvColumns
) -> None:
    def cell(name: str | None) -> str:
        i = index.get(name) if name is not None else None
        return record[i].strip() if i is not None and i < len(record) else ""

    raw_time = cell(columns.time)
    if raw_time:
        t_s = parse_time_text(raw_time, where, numeric_ok=True)
    elif columns.time_ms_fallback and cell(columns.time_ms_fallback):
        t_s = required_float(cell(columns.time_ms_fallback), where, "timestamp_ms") / 1000.0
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
        required_float(cell(columns.lat), where, columns.lat),
        required_float(cell(columns.lon), where, columns.lon),
        alt_m=_csv_float(cell(columns.alt), where, columns.alt),
        speed_mps=_csv_float(cell(columns.speed), where, columns.speed),
        bearing_deg=_csv_float(cell(columns.bearing), where, columns.bearing),
        accuracy_m=accuracy_m,
    )


def _csv_float(raw: str, where: str, name: str | None) -> float:
    if not raw:
        return NAN
    return required_float(raw, where, name or "?")


def _header_names(line: str) -> list[str]:
    row = next(csv.reader([line]), [])
    return [name.strip().lstrip("\ufeff").lower() for name in row]


class CsvReader:
    """Both CSV dialects: the first line's header names decide which one (if any) it is."""

    formats: tuple[str, ...] = ("gpslogger_csv", "csv")

    def sniff(self, head: SniffHead) -> str | None:
        text = head.plain_text
        if text is None:
            return None
        names = set(_header_names(text.split("\n", 1)[0]))
        if names >= _GPSLOGGER_COLUMNS:
            return "gpslogger_csv"
        if _resolve_columns(names) is not None:
            return "csv"
        return None

    def read_rows(self, data: bytes, fmt: str) -> Rows:
        if fmt == "gpslogger_csv":
            return _parse_gpslogger_csv(data)
        return _parse_generic_csv(data)


READER = CsvReader()
