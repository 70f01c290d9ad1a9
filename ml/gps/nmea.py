"""NMEA 0183 (pynmea2), talkers GP/GN/GL/GA/BD/GB/GQ.

RMC gives date, time, position, speed (knots -> m/s) and course; GGA gives time, position,
altitude (MSL) and HDOP. RMC and GGA of the same UTC time are merged into one fix; GGA takes
its date from the nearest RMC. Void fixes (RMC status V, GGA quality 0) and lines that do not
parse (bad checksum, ...) are skipped; a file where nothing parses is ``malformed``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from datetime import UTC, date, datetime, timedelta
from datetime import time as dtime
from typing import Any

import pynmea2

from ml.gps.base import (
    HDOP_TO_ACCURACY_M,
    KNOTS_TO_MPS,
    NAN,
    GpsError,
    Rows,
    SniffHead,
    decode_utf8,
    float_or_nan,
)

_NMEA_TALKERS = ("GP", "GN", "GL", "GA", "BD", "GB", "GQ")
_NMEA_FIX_RE = re.compile(r"^\s*\$(?:" + "|".join(_NMEA_TALKERS) + r")(?:RMC|GGA),", re.MULTILINE)
_HALF_DAY = timedelta(hours=12)


_NMEA_FIX_TYPES = ("RMC", "GGA")
_NMEA_SHAPE_RE = re.compile(r"\$[A-Z]{5},[^*]*\*[0-9A-Fa-f]{2}$")


@dataclass
class _NmeaFix:
    where: str
    tod: dtime  # naive UTC time of day
    day: date | None
    lat_deg: float
    lon_deg: float
    alt_m: float = NAN
    speed_mps: float = NAN
    bearing_deg: float = NAN
    accuracy_m: float = NAN


@dataclass
class _NmeaStats:
    sentences: int = 0
    skipped: int = 0
    first_skipped: str = ""
    gga_fixes: int = 0
    rmc_dates: int = 0


def _parse_nmea(data: bytes) -> Rows:
    stats = _NmeaStats()
    fixes: list[_NmeaFix] = []
    for lineno, line in enumerate(decode_utf8(data).splitlines(), 1):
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
    speed_knots = float_or_nan(msg.spd_over_grnd)
    return _NmeaFix(
        where,
        msg.timestamp.replace(tzinfo=None),
        day,
        *position,
        speed_mps=speed_knots * KNOTS_TO_MPS,
        bearing_deg=float_or_nan(msg.true_course),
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
        alt_m=float_or_nan(msg.altitude),
        accuracy_m=float_or_nan(msg.horizontal_dil) * HDOP_TO_ACCURACY_M,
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


def _nmea_rows(fixes: list[_NmeaFix]) -> Rows:
    stamps = _nmea_datetimes(fixes)
    rows = Rows()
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


class NmeaReader:
    """NMEA logs: any RMC or GGA sentence of a known talker in the head."""

    formats: tuple[str, ...] = ("nmea",)

    def sniff(self, head: SniffHead) -> str | None:
        text = head.plain_text
        return "nmea" if text is not None and _NMEA_FIX_RE.search(text) else None

    def read_rows(self, data: bytes, fmt: str) -> Rows:
        return _parse_nmea(data)


READER = NmeaReader()
