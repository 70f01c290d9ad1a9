"""GoPro GPMF telemetry: the GPS fixes embedded in a GoPro MP4's 'gpmd' data track.

:func:`track_from_mp4` is the entry point: a video's GPS as a ``gpmf`` Track, or None.

Why PyAV + our own KLV decoder rather than the telemetry-parser package:
- PyAV demuxes only the packets of the data tracks, one at a time, so a multi-GB video is
  never read into memory; the GPS part of a packet is a few hundred bytes.
- telemetry-parser 0.3.0 decodes every sensor of every packet (gyro, accel, ... at 200 Hz)
  into Python objects and hands GPSU back only under an undocumented hex key
  ('0x47505355'); absolute time is the one thing we need, so we would depend on an
  accident of its output. GPS9 (HERO11+) carries per-sample UTC, which we read directly.
- GPMF's KLV layout is small and stable (gopro/gpmf-parser docs/README.md), so the decoder
  here is ~100 lines and fully typed.

KLV layout: 4-byte FourCC key, 1-byte type char ('\\0' = nested container), 1-byte sample
size, 2-byte big-endian repeat count, then size*repeat bytes padded to a multiple of 4.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime

import av
import numpy as np

from ml.gps.base import HDOP_TO_ACCURACY_M, GpsError, Rows, finalize
from ml.track import Track

# GPS9's day count starts here (GoPro docs: "days since 2000").
_GPS9_EPOCH_S = datetime(2000, 1, 1, tzinfo=UTC).timestamp()

# GPMF type char -> numpy big-endian dtype. 'q'/'Q' are fixed point and never used by GPS.
_DTYPES: dict[str, str] = {
    "b": ">i1",
    "B": ">u1",
    "s": ">i2",
    "S": ">u2",
    "l": ">i4",
    "L": ">u4",
    "j": ">i8",
    "J": ">u8",
    "f": ">f4",
    "d": ">f8",
}

# GPS5 columns: lat, lon, alt, 2D speed, 3D speed. GPS9 adds days, secs, DOP, fix.
_GPS5_COLS = 5
_GPS9_COLS = 9
_NO_FIX = 0
# A later packet's GPSU is used to space the samples only when it looks like "the next
# second"; the first GPSU of a recording is often stale (seen: +2.47 s to the next one).
_MAX_GPSU_STEP_FACTOR = 1.5


@dataclass(frozen=True)
class GpmfFixes:
    """GPS fixes in recording order; t_s is UTC Unix seconds, dop is unitless (NaN if absent)."""

    t_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    speed_mps: np.ndarray
    dop: np.ndarray


@dataclass(frozen=True)
class _Klv:
    key: bytes
    type_char: str
    size: int
    repeat: int
    payload: bytes


@dataclass(frozen=True)
class _Gps5Packet:
    """One GPS5 stream of one MP4 packet, before absolute times are spread over it."""

    gpsu_s: float
    duration_s: float
    samples: np.ndarray  # (n, 5) scaled to physical units
    dop: float


class GpmfFormatError(ValueError):
    """The gpmd payload does not follow the KLV layout."""


def iter_klv(buf: bytes) -> Iterator[_Klv]:
    """Yield the top-level KLV entries of buf; raises GpmfFormatError on a truncated entry."""
    pos = 0
    while pos + 8 <= len(buf):
        key = buf[pos : pos + 4]
        type_byte, size, repeat = struct.unpack(">BBH", buf[pos + 4 : pos + 8])
        length = size * repeat
        end = pos + 8 + length
        if end > len(buf):
            raise GpmfFormatError(f"KLV {key!r} at byte {pos} runs past the packet end")
        # Some firmware pads packets with zero keys; nothing meaningful follows.
        if key == b"\0\0\0\0":
            return
        yield _Klv(key, chr(type_byte) if type_byte else "", size, repeat, buf[pos + 8 : end])
        pos += 8 + (length + 3) // 4 * 4


def _numbers(klv: _Klv) -> np.ndarray:
    """Numeric payload as float64, shape (repeat, values per sample)."""
    code = _DTYPES.get(klv.type_char)
    if code is None:
        raise GpmfFormatError(f"{klv.key!r} has non-numeric type {klv.type_char!r}")
    dtype = np.dtype(code)
    if klv.repeat == 0 or klv.size % dtype.itemsize:
        raise GpmfFormatError(f"{klv.key!r}: {klv.repeat} samples of {klv.size} bytes")
    flat = np.frombuffer(klv.payload, dtype=dtype).astype(np.float64)
    return flat.reshape(klv.repeat, -1)


def _complex_numbers(klv: _Klv, type_def: str) -> np.ndarray:
    """Decode a '?' (complex) payload whose TYPE is plain type chars, e.g. GPS9's 'lllllllSS'."""
    if any(c not in _DTYPES for c in type_def):
        raise GpmfFormatError(f"unsupported TYPE {type_def!r} for {klv.key!r}")
    fields = [(f"f{i}", _DTYPES[c]) for i, c in enumerate(type_def)]
    record = np.dtype(fields)
    if record.itemsize != klv.size:
        raise GpmfFormatError(f"TYPE {type_def!r} does not match sample size {klv.size}")
    rows = np.frombuffer(klv.payload, dtype=record)
    return np.stack([rows[name].astype(np.float64) for name, _ in fields], axis=1)


def _scaled(raw: np.ndarray, scal: np.ndarray | None) -> np.ndarray:
    """Apply SCAL: one divisor for every column, or one per column (GPMF convention)."""
    if scal is None:
        return raw
    divisors = scal.reshape(-1)
    if divisors.size not in (1, raw.shape[1]) or np.any(divisors == 0):
        raise GpmfFormatError(f"SCAL has {divisors.size} values for {raw.shape[1]} columns")
    scaled: np.ndarray = raw / divisors
    return scaled


def _parse_gpsu(payload: bytes) -> float:
    """GPSU 'yymmddhhmmss.sss' (UTC) -> Unix seconds."""
    text = payload.decode("ascii", errors="replace").strip("\0 ")
    try:
        stamp = datetime.strptime(text, "%y%m%d%H%M%S.%f").replace(tzinfo=UTC)
    except ValueError as exc:
        raise GpmfFormatError(f"GPSU {text!r} is not yymmddhhmmss.sss") from exc
    return stamp.timestamp()


def _stream_entries(strm: bytes) -> dict[bytes, _Klv]:
    # The last value of a key wins: GPMF sticky properties (SCAL, TYPE) precede their data.
    return {klv.key: klv for klv in iter_klv(strm)}


def _gps9_rows(entries: dict[bytes, _Klv]) -> np.ndarray | None:
    """GPS9 rows [t_s, lat, lon, alt, speed2d, dop], fixed samples only."""
    gps9 = entries[b"GPS9"]
    type_klv = entries.get(b"TYPE")
    if type_klv is None:
        raise GpmfFormatError("GPS9 without TYPE")
    type_def = type_klv.payload.decode("ascii", errors="replace").rstrip("\0")
    raw = _complex_numbers(gps9, type_def)
    scal = entries.get(b"SCAL")
    values = _scaled(raw, _numbers(scal) if scal else None)
    if values.shape[1] < _GPS9_COLS:
        return None
    # Columns: lat, lon, alt, speed2d, speed3d, days since 2000, seconds of day, DOP, fix.
    values = values[values[:, 8] != _NO_FIX]
    t_s = _GPS9_EPOCH_S + values[:, 5] * 86400.0 + values[:, 6]
    return np.column_stack([t_s, values[:, 0:4], values[:, 7]])


def _gps5_packet(entries: dict[bytes, _Klv], duration_s: float) -> _Gps5Packet | None:
    gpsf = entries.get(b"GPSF")
    if gpsf is not None and int(_numbers(gpsf)[0, 0]) == _NO_FIX:
        return None
    gpsu = entries.get(b"GPSU")
    # Without GPSU there is no absolute time, and a track without one is useless for sync.
    if gpsu is None:
        return None
    scal = entries.get(b"SCAL")
    samples = _scaled(_numbers(entries[b"GPS5"]), _numbers(scal) if scal else None)
    if samples.shape[1] < _GPS5_COLS or samples.shape[0] == 0:
        return None
    gpsp = entries.get(b"GPSP")
    dop = float(_numbers(gpsp)[0, 0]) / 100.0 if gpsp is not None else float("nan")
    return _Gps5Packet(_parse_gpsu(gpsu.payload), duration_s, samples, dop)


def _streams_of(packet: bytes) -> Iterator[dict[bytes, _Klv]]:
    for devc in iter_klv(packet):
        if devc.key != b"DEVC" or devc.type_char:
            continue
        for strm in iter_klv(devc.payload):
            if strm.key == b"STRM" and not strm.type_char:
                yield _stream_entries(strm.payload)


def _spread_gps5(packets: list[_Gps5Packet]) -> np.ndarray:
    """Rows [t_s, lat, lon, alt, speed2d, dop] with GPSU spread over each packet's samples.

    GPSU is taken as the time of the packet's first sample. The samples are spaced by the
    gap to the next GPSU when that gap is plausible (so consecutive packets never overlap:
    the MP4 packet duration is 1.001 s while GPSU steps by 0.88-1.1 s), else by the packet
    duration.
    """
    rows: list[np.ndarray] = []
    for i, pkt in enumerate(packets):
        span_s = pkt.duration_s
        if i + 1 < len(packets):
            gap_s = packets[i + 1].gpsu_s - pkt.gpsu_s
            if 0.0 < gap_s < _MAX_GPSU_STEP_FACTOR * pkt.duration_s:
                span_s = gap_s
        n = pkt.samples.shape[0]
        t_s = pkt.gpsu_s + np.arange(n, dtype=np.float64) * (span_s / n)
        dop = np.full(n, pkt.dop)
        rows.append(np.column_stack([t_s, pkt.samples[:, 0:4], dop]))
    return np.concatenate(rows) if rows else np.empty((0, 6))


def _strictly_increasing(rows: np.ndarray) -> np.ndarray:
    """Drop samples whose time does not advance (camera clock glitches, repeated GPSU)."""
    if rows.shape[0] == 0:
        return rows
    t_s = rows[:, 0]
    keep = np.ones(t_s.shape[0], dtype=bool)
    keep[1:] = t_s[1:] > np.maximum.accumulate(t_s)[:-1]
    kept: np.ndarray = rows[keep]
    return kept


@dataclass
class _Collected:
    gps5: list[_Gps5Packet] = field(default_factory=list)
    gps9: list[np.ndarray] = field(default_factory=list)
    corrupt_packets: int = 0
    first_error: str = ""


def _collect_packet(payload: bytes, duration_s: float, out: _Collected) -> None:
    """Add one gpmd packet's GPS; a corrupt packet is counted and skipped, not fatal."""
    try:
        gps5: list[_Gps5Packet] = []
        gps9: list[np.ndarray] = []
        for entries in _streams_of(payload):
            if b"GPS9" in entries:
                rows = _gps9_rows(entries)
                if rows is not None:
                    gps9.append(rows)
            elif b"GPS5" in entries:
                pkt = _gps5_packet(entries, duration_s)
                if pkt is not None:
                    gps5.append(pkt)
    except (GpmfFormatError, ValueError) as exc:
        out.corrupt_packets += 1
        out.first_error = out.first_error or str(exc)
        return
    out.gps5.extend(gps5)
    out.gps9.extend(gps9)


def iter_gpmd_packets(path: str | os.PathLike[str]) -> Iterator[tuple[bytes, float]]:
    """(GPMF payload, packet duration s) for each telemetry packet of an MP4, in order."""
    with av.open(os.fspath(path)) as container:
        data_streams = [s for s in container.streams if s.type == "data"]
        if not data_streams:
            return
        # The MP4 demuxer then seeks from one telemetry sample to the next instead of
        # reading every video/audio sample (4.2 MB -> 0.56 MB read on the HERO7 sample).
        for stream in container.streams:
            if stream.type != "data":
                stream.discard = av.stream.Discard.all
        for packet in container.demux(data_streams):
            payload = bytes(packet)
            # Content, not handler name, identifies gpmd: every GPMF packet starts with DEVC.
            if not payload.startswith(b"DEVC"):
                continue
            tb = float(packet.time_base) if packet.time_base is not None else 0.0
            # GoPro writes one payload per ~1.001 s; assume that when the container is silent.
            yield payload, (packet.duration or 0) * tb or 1.001


def fixes_from_packets(packets: Iterable[tuple[bytes, float]]) -> GpmfFixes | None:
    """Decode (GPMF payload, duration s) pairs in recording order; None when no GPS fix.

    Raises GpmfFormatError when packets are corrupt and none yields GPS.
    """
    found = _Collected()
    for payload, duration_s in packets:
        _collect_packet(payload, duration_s, found)
    if found.corrupt_packets and not (found.gps5 or found.gps9):
        raise GpmfFormatError(
            f"{found.corrupt_packets} telemetry packet(s) corrupt, first: {found.first_error}"
        )
    # HERO11+ write both; GPS9 has per-sample UTC, so it wins.
    rows = np.concatenate(found.gps9) if found.gps9 else _spread_gps5(found.gps5)
    rows = _strictly_increasing(rows)
    if rows.shape[0] == 0:
        return None
    return GpmfFixes(
        t_s=rows[:, 0].copy(),
        lat_deg=rows[:, 1].copy(),
        lon_deg=rows[:, 2].copy(),
        alt_m=rows[:, 3].copy(),
        speed_mps=rows[:, 4].copy(),
        dop=rows[:, 5].copy(),
    )


def read_gpmf_gps(path: str | os.PathLike[str]) -> GpmfFixes | None:
    """GPS fixes from a GoPro MP4, or None when it has no GPMF GPS with a fix and a UTC time.

    Raises av.error.FFmpegError when the file is not a readable container and
    GpmfFormatError when telemetry packets are corrupt and none yields GPS.
    """
    return fixes_from_packets(iter_gpmd_packets(path))


# --------------------------------------------------------------------------- Track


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
    return finalize(_gpmf_rows(fixes), "gpmf")


def _gpmf_rows(fixes: GpmfFixes) -> Rows:
    rows = Rows()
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
