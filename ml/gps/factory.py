"""parse_gps and sniff_gps_format: the one door from a GPS upload's bytes to a Track.

Formats are recognised from content only, never the file name. Each format's reader lives in
its own module and is listed here once, in sniffing order; the Chicago benchmark's ``x y t``
trips are not an upload format and are read by ``ml.roadmap.chicago.read_xyt`` instead.
"""

from __future__ import annotations

from ml.gps import csv, exif, geojson, gpx, nmea
from ml.gps.base import FIX_FORMATS, SNIFF_BYTES, GpsError, GpsReader, SniffHead, finalize
from ml.track import Track

# Sniffing order matters only where heads could overlap: EXIF needs a JPEG, GPX '<' and
# GeoJSON '{' heads, and the line formats (NMEA before CSV) plain text.
READERS: tuple[GpsReader, ...] = (exif.READER, gpx.READER, geojson.READER, nmea.READER, csv.READER)
# Every source_format parse_gps accepts ("gpmf" comes from the video: track_from_mp4).
UPLOAD_FORMATS = tuple(fmt for reader in READERS for fmt in reader.formats)
_BY_FORMAT: dict[str, GpsReader] = {fmt: reader for reader in READERS for fmt in reader.formats}


def sniff_gps_format(head: bytes) -> str | None:
    """Guess the format from the first bytes (up to SNIFF_BYTES); None when not a GPS file."""
    sniffed = SniffHead.of(head)
    for reader in READERS:
        fmt = reader.sniff(sniffed)
        if fmt is not None:
            return fmt
    return None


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
                FIX_FORMATS,
            )
    reader = _BY_FORMAT.get(fmt)
    if reader is None:
        raise GpsError(
            "unknown_format",
            f"format {fmt!r} cannot be parsed from bytes; use one of {', '.join(UPLOAD_FORMATS)}",
            "GoPro MP4 GPS is read from the video itself; otherwise " + FIX_FORMATS,
        )
    return finalize(reader.read_rows(data, fmt), fmt)
