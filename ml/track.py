"""Track: timed GPS positions, the one type every GPS reader returns, and its storage CSV.

A Track is UTC Unix seconds, WGS84 degrees and SI units, NaN where the source has no value.
Readers (``ml.gps``) turn files into Tracks; the rest of ``ml/`` only ever sees a Track.
The storage CSV (:func:`write_track_csv` / :func:`read_track_csv`) is how a parsed track is
kept next to its drive, so a job reads it back without parsing the upload again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Provenance labels a Track may carry. "mapconstruction_xyt" is benchmark input (read by
# ml.roadmap.chicago, never by the upload path) but a Track of it is still a Track.
SOURCE_FORMATS = (
    "gpx",
    "nmea",
    "gpslogger_csv",
    "csv",
    "geojson",
    "gpmf",
    "mapconstruction_xyt",
    "exif_jpeg",
)
TRACK_ARRAYS = ("t_s", "lat_deg", "lon_deg", "alt_m", "speed_mps", "bearing_deg", "accuracy_m")
TRACK_CSV_HEADER = ",".join(TRACK_ARRAYS)
# t_s, lat_deg and lon_deg must be present in every stored row; the rest may be empty (NaN).
_REQUIRED_COLUMNS = 3


@dataclass(frozen=True, eq=False)
class Track:
    """Normalized GPS track; all arrays shape (N,), float64, sorted by t_s strictly increasing."""

    t_s: np.ndarray  # seconds since Unix epoch, UTC
    lat_deg: np.ndarray  # WGS84
    lon_deg: np.ndarray
    alt_m: np.ndarray  # NaN where absent
    speed_mps: np.ndarray  # NaN where absent
    bearing_deg: np.ndarray  # clockwise from north, NaN where absent
    accuracy_m: np.ndarray  # horizontal accuracy/HDOP-derived if given, NaN where absent
    source_format: str  # one of SOURCE_FORMATS

    def __post_init__(self) -> None:
        # Frozen means frozen: callers share tracks, so the arrays are made read-only too.
        n = None
        for name in TRACK_ARRAYS:
            arr = np.array(getattr(self, name), dtype=np.float64)
            if arr.ndim != 1 or (n is not None and arr.shape[0] != n):
                raise ValueError(f"Track.{name} must be 1-D with the same length as t_s")
            n = arr.shape[0]
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.source_format not in SOURCE_FORMATS:
            raise ValueError(f"unknown source_format {self.source_format!r}")
        if np.any(~(np.diff(self.t_s) > 0)):
            raise ValueError("Track.t_s must be strictly increasing")

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


class TrackCsvError(ValueError):
    """A stored track CSV that write_track_csv did not write (or that was damaged since).

    Not a client error: uploads are validated by ml.gps before a track is ever stored.
    """


# --------------------------------------------------------------------------- storage


def write_track_csv(track: Track) -> bytes:
    """The normalized storage format: TRACK_CSV_HEADER, NaN written empty.

    t_s is written with repr (exact float round trip), lat/lon to 1e-9 deg (~0.1 mm), the
    other columns to 1e-3 of their unit. The file is also a valid generic CSV upload.
    """
    lines = [TRACK_CSV_HEADER]
    for i in range(len(track)):
        lines.append(
            ",".join(
                (
                    repr(float(track.t_s[i])),
                    _fixed(track.lat_deg[i], 9),
                    _fixed(track.lon_deg[i], 9),
                    _fixed(track.alt_m[i], 3),
                    _fixed(track.speed_mps[i], 3),
                    _fixed(track.bearing_deg[i], 3),
                    _fixed(track.accuracy_m[i], 3),
                )
            )
        )
    return ("\n".join(lines) + "\n").encode("ascii")


def _fixed(value: float, digits: int) -> str:
    if math.isnan(value):
        return ""
    text = f"{value:.{digits}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def read_track_csv(data: bytes, source_format: str = "csv") -> Track:
    """Inverse of write_track_csv. source_format labels the result (the CSV does not keep it).

    Raises TrackCsvError naming the first bad line.
    """
    try:
        lines = data.decode("utf-8-sig").splitlines()
    except UnicodeDecodeError as exc:
        raise TrackCsvError(f"byte {exc.start} is not UTF-8 text") from exc
    if not lines or lines[0].strip() != TRACK_CSV_HEADER:
        raise TrackCsvError(
            f"line 1: expected the header {TRACK_CSV_HEADER!r}; only files written by "
            "write_track_csv can be read back with read_track_csv"
        )
    values = [
        _track_csv_row(line, f"line {lineno}")
        for lineno, line in enumerate(lines[1:], 2)
        if line.strip()
    ]
    columns = np.asarray(values, dtype=np.float64).reshape(-1, len(TRACK_ARRAYS)).T
    arrays = dict(zip(TRACK_ARRAYS, columns, strict=True))
    try:
        return Track(**arrays, source_format=source_format)
    except ValueError as exc:  # times out of order: the file was edited or truncated mid-row
        raise TrackCsvError(str(exc)) from exc


def _track_csv_row(line: str, where: str) -> list[float]:
    cells = line.split(",")
    if len(cells) != len(TRACK_ARRAYS):
        raise TrackCsvError(
            f"{where}: {len(cells)} fields, expected {len(TRACK_ARRAYS)} (do not edit the "
            "stored track CSV by hand)"
        )
    row = []
    for i, (cell, name) in enumerate(zip(cells, TRACK_ARRAYS, strict=True)):
        if not cell.strip() and i >= _REQUIRED_COLUMNS:
            row.append(math.nan)
            continue
        try:
            value = float(cell)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise TrackCsvError(f"{where}: {name} {cell!r} is not a number")
        row.append(value)
    return row
