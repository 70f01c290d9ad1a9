"""What every GPS reader shares: the error type, the reader protocol, sniffing and validation.

A reader (one module per format) turns a file's bytes into :class:`Rows` (points in file
order, each with a human label of where it came from); :func:`finalize` validates them once
for every format and builds the :class:`ml.track.Track`, so every check names the point.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Protocol

import numpy as np

from ml.track import TRACK_ARRAYS, Track

SNIFF_BYTES = 64 * 1024
# accuracy ~= HDOP x UERE; 5 m is a typical consumer-receiver user range error.
HDOP_TO_ACCURACY_M = 5.0
KNOTS_TO_MPS = 1852.0 / 3600.0

# Before GPS existed or after 2100 means a unit mix-up (ms vs s) or a broken clock.
MIN_T_S = datetime(1980, 1, 1, tzinfo=UTC).timestamp()
MAX_T_S = datetime(2100, 1, 1, tzinfo=UTC).timestamp()
NAN = float("nan")
# ml.geo.LocalFrame's limit for its origin; a track's fixes must all be within it.
MAX_ABS_LAT_DEG = 85.0

FIX_FORMATS = "Upload GPX, NMEA 0183 (RMC/GGA), GPSLogger CSV, CSV with time,lat,lon or GeoJSON."

JPEG_MAGIC = b"\xff\xd8\xff"
_BINARY_MAGIC = (b"\x89PNG", JPEG_MAGIC, b"PK\x03\x04", b"\x1f\x8b", b"GIF8", b"%PDF")


class GpsError(ValueError):
    """A client-caused problem with a GPS file.

    code: short machine string; detail: what is wrong and where; fix: how the user fixes it.
    """

    def __init__(self, code: str, detail: str, fix: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail
        self.fix = fix


# --------------------------------------------------------------------------- readers


@dataclass(frozen=True)
class SniffHead:
    """A file's first bytes, decoded once for every reader's sniff.

    text is None for binary content (NUL bytes, a known binary magic, an MP4 'ftyp'): no
    text format may claim it. markup is True when the text opens with '<' or '{', which
    only the XML (GPX) and JSON (GeoJSON) readers may claim.
    """

    data: bytes
    text: str | None

    @classmethod
    def of(cls, head: bytes) -> SniffHead:
        head = head[:SNIFF_BYTES]
        if b"\0" in head or head.startswith(_BINARY_MAGIC) or head[4:8] == b"ftyp":
            return cls(head, None)
        return cls(head, head.decode("utf-8", errors="replace").lstrip("\ufeff \t\r\n"))

    @property
    def markup(self) -> bool:
        return self.text is not None and self.text[:1] in ("<", "{")

    @property
    def plain_text(self) -> str | None:
        """The text when it is neither binary nor markup: line formats (NMEA, CSV) read it."""
        return None if self.markup else self.text


class GpsReader(Protocol):
    """One upload format family (the mapillary_tools shape: a base, one module per format).

    formats: the source_format values this reader returns; sniff names the one the head
    is (None when it is none of them); read_rows parses the whole file as that format.
    """

    @property
    def formats(self) -> tuple[str, ...]: ...

    def sniff(self, head: SniffHead) -> str | None: ...

    def read_rows(self, data: bytes, fmt: str) -> Rows: ...


# --------------------------------------------------------------------------- collection


@dataclass
class Rows:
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
        alt_m: float = NAN,
        speed_mps: float = NAN,
        bearing_deg: float = NAN,
        accuracy_m: float = NAN,
    ) -> None:
        self.where.append(where)
        values = (t_s, lat_deg, lon_deg, alt_m, speed_mps, bearing_deg, accuracy_m)
        for name, value in zip(TRACK_ARRAYS, values, strict=True):
            self.cols[name].append(value)

    def __len__(self) -> int:
        return len(self.where)


def finalize(rows: Rows, source_format: str) -> Track:
    """Validate parsed points and build the Track; every check names the first bad point."""
    if len(rows) == 0:
        raise GpsError("too_few_points", "the file contains no GPS points", FIX_FORMATS)
    arrays = {name: np.asarray(values, dtype=np.float64) for name, values in rows.cols.items()}
    check_coordinates(arrays["lat_deg"], arrays["lon_deg"], rows.where)
    check_drivable_latitude(arrays["lat_deg"], rows.where)
    check_time_range(arrays["t_s"], rows.where)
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


def check_coordinates(lat_deg: np.ndarray, lon_deg: np.ndarray, where: Sequence[str]) -> None:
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


def check_drivable_latitude(lat_deg: np.ndarray, where: Sequence[str]) -> None:
    """Refuse fixes past MAX_ABS_LAT_DEG: valid WGS84, but ml.geo.LocalFrame (transverse
    Mercator) refuses such an origin, so the drive's annotate job would fail on every attempt
    (issue 19: a track at 89.9999 deg passed the upload and crashed the job)."""
    bad = np.abs(lat_deg) > MAX_ABS_LAT_DEG
    if not bad.any():
        return
    i = int(np.argmax(bad))
    raise GpsError(
        "coordinates_out_of_range",
        f"{where[i]}: lat={float(lat_deg[i])!r} is beyond +-{MAX_ABS_LAT_DEG:g} deg, where "
        "navloc's local metric frame does not reach (no road drive is there)",
        "Check that latitude and longitude are decimal degrees (WGS84) and not swapped.",
    )


def check_time_range(t_s: np.ndarray, where: Sequence[str]) -> None:
    bad = ~((t_s >= MIN_T_S) & (t_s < MAX_T_S))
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
            f"{where[i]}: time {iso_utc(t_s[i])} is {-step[i - 1]:g} s earlier than the "
            f"previous point ({where[i - 1]}, {iso_utc(t_s[i - 1])})",
            "Upload one drive per file with points in recording order; merged or edited "
            "tracks must be sorted by time.",
        )
    here = f"{float(lat_deg[i])!r}, {float(lon_deg[i])!r}"
    before = f"{float(lat_deg[i - 1])!r}, {float(lon_deg[i - 1])!r}"
    raise GpsError(
        "duplicate_time",
        f"{where[i]}: same time {iso_utc(t_s[i])} as {where[i - 1]} but a different "
        f"position ({here} vs {before})",
        "Remove one of the two points, or log with sub-second timestamps.",
    )


def iso_utc(t_s: float) -> str:
    return datetime.fromtimestamp(float(t_s), tz=UTC).isoformat().replace("+00:00", "Z")


def decode_utf8(data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise GpsError(
            "malformed",
            f"line {line} (byte {exc.start}) is not valid UTF-8 text",
            "Export the file as UTF-8 text; binary files are not GPS tracks.",
        ) from exc


# --------------------------------------------------------------------------- values


def parse_time_text(raw: str, where: str, *, numeric_ok: bool) -> float:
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


def datetime_to_s(stamp: datetime, *, naive_is_utc: bool) -> float:
    if stamp.tzinfo is None and naive_is_utc:
        stamp = stamp.replace(tzinfo=UTC)
    return stamp.timestamp()


def required_float(raw: str, where: str, name: str) -> float:
    try:
        value = float(raw)
    except ValueError:
        value = NAN
    if not math.isfinite(value):
        raise GpsError(
            "malformed",
            f"{where}: {name} {raw!r} is not a number",
            f"Every row needs a numeric {name}.",
        )
    return value


def float_or_nan(value: Any) -> float:
    """Optional numeric field (None, '', text) -> float, NaN when absent or unreadable."""
    if value is None or value == "":
        return NAN
    try:
        return float(value)
    except (TypeError, ValueError):
        return NAN


def first_finite(*values: float) -> float:
    return next((v for v in values if math.isfinite(v)), NAN)
