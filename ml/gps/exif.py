"""EXIF-geotagged JPEG photos (``exif_jpeg``).

GPSLatitude/GPSLongitude; time from GPSDateStamp + GPSTimeStamp, which EXIF defines as UTC,
else DateTimeOriginal + OffsetTimeOriginal. One photo is one fix, and a Track needs two, so
``parse_gps`` on a single JPEG always raises ``too_few_points`` (after checking the photo's
GPS): the upload API takes one file per GPS track. A set of photos of one drive becomes a
track with :func:`track_from_photos` (one point per photo, ordered by capture time). Sniffed
only when the APP1 Exif segment in the first bytes points to a GPS IFD: other JPEGs are not
GPS files.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from typing import Any, TypeVar

import numpy as np

from ml.gps.base import (
    HDOP_TO_ACCURACY_M,
    JPEG_MAGIC,
    KNOTS_TO_MPS,
    NAN,
    GpsError,
    Rows,
    SniffHead,
    check_coordinates,
    check_time_range,
    finalize,
    first_finite,
    iso_utc,
)
from ml.track import Track

_T = TypeVar("_T")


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


def _photo_fix_rows(rows: Rows, where: str, data: bytes) -> None:
    """Add the photo's one GPS fix; raises GpsError naming what the EXIF lacks."""
    segment = _jpeg_exif_segment(data) if data.startswith(JPEG_MAGIC) else None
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
        * _EXIF_SPEED_TO_MPS.get(str(gps.get(_GPS_SPEED_REF, "K")).strip(), NAN),
        # GPSTrackRef M is magnetic: converting needs the declination, so it is left out.
        bearing_deg=_exif_float(gps.get(_GPS_TRACK))
        if str(gps.get(_GPS_TRACK_REF, "T")).strip() == "T"
        else NAN,
        # GPSDOP is HDOP or PDOP (2-D / 3-D measure mode); PDOP >= HDOP errs on the safe side.
        accuracy_m=first_finite(_exif_float(gps.get(_GPS_H_ERROR)), dop * HDOP_TO_ACCURACY_M),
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
        return NAN
    return out if math.isfinite(out) else NAN


def _parse_exif_jpeg(data: bytes) -> Rows:
    """parse_gps on one photo: check its fix, then refuse it (a Track needs two points)."""
    rows = Rows()
    _photo_fix_rows(rows, "the photo", data)
    lat_deg, lon_deg = np.asarray(rows.cols["lat_deg"]), np.asarray(rows.cols["lon_deg"])
    t_s = np.asarray(rows.cols["t_s"])
    check_coordinates(lat_deg, lon_deg, rows.where)
    check_time_range(t_s, rows.where)
    raise GpsError(
        "too_few_points",
        f"a photo is a single GPS fix ({lat_deg[0]:.6f}, {lon_deg[0]:.6f} at {iso_utc(t_s[0])}); "
        "a track needs at least 2 points",
        "Upload the GPS log recorded during the drive (GPX, NMEA 0183, CSV or GeoJSON).",
    )


def track_from_photos(photos: Iterable[bytes | str | os.PathLike[str]]) -> Track:
    """One 'exif_jpeg' point per geotagged photo (JPEG bytes or a path), in capture order.

    A set of photos (a folder, a multi-file upload) need not list them in capture order, so
    points are sorted by time; two photos of one instant at different places are a
    duplicate_time error, as in any track. Raises GpsError.
    """
    rows = Rows()
    for i, photo in enumerate(photos):
        if isinstance(photo, bytes):
            _photo_fix_rows(rows, f"photo {i}", photo)
        else:
            path = os.fspath(photo)
            with open(path, "rb") as fh:
                _photo_fix_rows(rows, f"photo {i} ({os.path.basename(path)})", fh.read())
    return finalize(_sorted_by_time(rows), "exif_jpeg")


def _sorted_by_time(rows: Rows) -> Rows:
    order = np.argsort(np.asarray(rows.cols["t_s"], dtype=np.float64), kind="stable")
    out = Rows()
    out.where = [rows.where[i] for i in order]
    out.cols = {name: [values[i] for i in order] for name, values in rows.cols.items()}
    return out


class ExifReader:
    """JPEGs whose Exif segment has a GPS IFD."""

    formats: tuple[str, ...] = ("exif_jpeg",)

    def sniff(self, head: SniffHead) -> str | None:
        if not head.data.startswith(JPEG_MAGIC):
            return None
        return "exif_jpeg" if _jpeg_has_gps(head.data) else None

    def read_rows(self, data: bytes, fmt: str) -> Rows:
        return _parse_exif_jpeg(data)


READER = ExifReader()
