"""A phone's GPS: 1 Hz fixes with correlated error, multipath jumps, dropouts and clock offset.

Error model (per axis, east and north independently): first-order Gauss-Markov,
e[k] = phi e[k-1] + sqrt(1 - phi^2) sigma w[k], phi = exp(-dt / tau), so the stationary
standard deviation is `sigma_m` on each axis and the autocorrelation decays with `tau_s`.
Multipath adds a jump of 8-30 m for a few seconds; dropouts remove fixes for a while.
The GPS clock runs `offset_s` ahead of the video clock (negative: behind): a fix stamped
t_gps shows where the car was at video time t_gps - offset_s.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
import numpy.typing as npt

from ml.track import Track, write_track_csv

FloatArray = npt.NDArray[np.float64]
GPS_FORMATS = ("gpx", "nmea", "csv", "geojson")
_MPS_TO_KNOTS = 3600.0 / 1852.0


@dataclass(frozen=True)
class GpsConfig:
    rate_hz: float = 1.0
    sigma_m: float = 4.0  # per-axis stationary standard deviation
    tau_s: float = 30.0
    multipath_per_s: float = 1.0 / 180.0  # rate of jump onsets
    dropout_per_s: float = 1.0 / 240.0  # rate of dropout onsets
    max_clock_offset_s: float = 3.0
    speed_sigma_mps: float = 0.3
    bearing_sigma_deg: float = 3.0

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.sigma_m < 0 or self.tau_s <= 0 or self.max_clock_offset_s < 0:
            raise ValueError(f"invalid GpsConfig {self}")


def gauss_markov_2d(
    n: int, dt_s: float, sigma_m: float, tau_s: float, rng: np.random.Generator
) -> FloatArray:
    """(n, 2) east/north errors of a stationary first-order Gauss-Markov process."""
    phi = math.exp(-dt_s / tau_s)
    noise = rng.normal(0.0, sigma_m * math.sqrt(1 - phi * phi), size=(n, 2))
    out = np.empty((n, 2))
    out[0] = rng.normal(0.0, sigma_m, size=2)  # start in the stationary distribution
    for k in range(1, n):
        out[k] = phi * out[k - 1] + noise[k]
    return out


@dataclass(frozen=True)
class GpsSample:
    """What the phone reports, in the net frame, plus the truth it came from."""

    t_gps_s: FloatArray  # Unix seconds on the GPS clock
    x_m: FloatArray
    y_m: FloatArray
    true_x_m: FloatArray
    true_y_m: FloatArray
    speed_mps: FloatArray
    bearing_deg: FloatArray  # clockwise from north, NaN when standing still
    accuracy_m: FloatArray
    alt_m: FloatArray


def _episodes(
    n: int, rate_per_s: float, dt_s: float, lo: int, hi: int, rng: np.random.Generator
) -> npt.NDArray[np.bool_]:
    mask = np.zeros(n, dtype=bool)
    onsets = np.flatnonzero(rng.random(n) < rate_per_s * dt_s)
    for k in onsets:
        mask[k : k + int(rng.integers(lo, hi + 1))] = True
    return mask


def sample_gps(
    truth_t_s: FloatArray,
    truth_x_m: FloatArray,
    truth_y_m: FloatArray,
    truth_heading_rad: FloatArray,
    truth_speed_mps: FloatArray,
    video_start_unix_s: float,
    offset_s: float,
    config: GpsConfig,
    rng: np.random.Generator,
) -> GpsSample:
    """Fixes at whole GPS-clock seconds (as phones stamp them) inside the truth's time span."""
    dt = 1.0 / config.rate_hz
    first = (
        math.ceil((video_start_unix_s + offset_s + truth_t_s[0]) * config.rate_hz) / config.rate_hz
    )
    last = video_start_unix_s + offset_s + truth_t_s[-1]
    t_gps = np.arange(first, last + 1e-9, dt)
    t_video = t_gps - offset_s - video_start_unix_s
    tx = np.interp(t_video, truth_t_s, truth_x_m)
    ty = np.interp(t_video, truth_t_s, truth_y_m)
    heading = np.interp(t_video, truth_t_s, truth_heading_rad)
    speed = np.interp(t_video, truth_t_s, truth_speed_mps)
    n = len(t_gps)
    err = gauss_markov_2d(n, dt, config.sigma_m, config.tau_s, rng)
    jump = _episodes(n, config.multipath_per_s, dt, 3, 10, rng)
    jump_dir = rng.uniform(0, 2 * math.pi)
    jump_m = rng.uniform(8, 30)
    err[jump] += jump_m * np.array([math.cos(jump_dir), math.sin(jump_dir)])
    # Phones under-report multipath: the accuracy grows, but less than the error.
    accuracy = config.sigma_m * 1.25 * np.exp(rng.normal(0, 0.15, n)) + jump * jump_m * 0.4
    keep = ~_episodes(n, config.dropout_per_s, dt, 2, 15, rng)
    keep[0] = keep[-1] = True  # a track always has its ends
    rep_speed = np.maximum(speed + rng.normal(0, config.speed_sigma_mps, n), 0.0)
    bearing = (90.0 - np.degrees(heading) + rng.normal(0, config.bearing_sigma_deg, n)) % 360.0
    bearing = np.where(speed > 0.5, bearing, np.nan)
    alt = 15.0 + gauss_markov_2d(n, dt, 3.0, 60.0, rng)[:, 0]
    return GpsSample(
        t_gps_s=t_gps[keep],
        x_m=(tx + err[:, 0])[keep],
        y_m=(ty + err[:, 1])[keep],
        true_x_m=tx[keep],
        true_y_m=ty[keep],
        speed_mps=rep_speed[keep],
        bearing_deg=bearing[keep],
        accuracy_m=accuracy[keep],
        alt_m=alt[keep],
    )


def to_track(sample: GpsSample, lon_deg: FloatArray, lat_deg: FloatArray) -> Track:
    return Track(
        t_s=sample.t_gps_s,
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        alt_m=sample.alt_m,
        speed_mps=sample.speed_mps,
        bearing_deg=sample.bearing_deg,
        accuracy_m=sample.accuracy_m,
        source_format="csv",
    )


def _iso(t_s: float, millis: bool = False) -> str:
    stamp = datetime.fromtimestamp(t_s, tz=UTC)
    if millis:
        return stamp.strftime("%Y-%m-%dT%H:%M:%S.") + f"{stamp.microsecond // 1000:03d}Z"
    return stamp.strftime("%Y-%m-%dT%H:%M:%SZ")


def _num(value: float, digits: int) -> str:
    return "" if math.isnan(value) else f"{value:.{digits}f}"


def write_gpx(track: Track) -> bytes:
    """GPX 1.1 with speed/course/accuracy as extension elements (ml.gps reads them)."""
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<gpx version="1.1" creator="navloc-sim" xmlns="http://www.topografix.com/GPX/1/1">',
        "<trk><name>navloc simulated drive</name><trkseg>",
    ]
    for i in range(len(track)):
        ext = [
            f"<speed>{track.speed_mps[i]:.2f}</speed>",
            f"<accuracy>{track.accuracy_m[i]:.1f}</accuracy>",
        ]
        if not math.isnan(track.bearing_deg[i]):
            ext.append(f"<course>{track.bearing_deg[i]:.1f}</course>")
        lines.append(
            f'<trkpt lat="{track.lat_deg[i]:.7f}" lon="{track.lon_deg[i]:.7f}">'
            f"<ele>{track.alt_m[i]:.1f}</ele><time>{_iso(track.t_s[i])}</time>"
            f"<extensions>{''.join(ext)}</extensions></trkpt>"
        )
    lines.append("</trkseg></trk></gpx>")
    return ("\n".join(lines) + "\n").encode()


def _nmea_coord(value: float, lat: bool) -> tuple[str, str]:
    hemi = ("N" if value >= 0 else "S") if lat else ("E" if value >= 0 else "W")
    value = abs(value)
    deg = int(value)
    minutes = (value - deg) * 60.0
    return (f"{deg:02d}{minutes:07.4f}" if lat else f"{deg:03d}{minutes:07.4f}"), hemi


def _nmea_line(body: str) -> str:
    checksum = 0
    for ch in body:
        checksum ^= ord(ch)
    return f"${body}*{checksum:02X}"


def write_nmea(track: Track) -> bytes:
    """RMC + GGA per fix (NMEA 0183); HDOP = accuracy / 5 m (ml.gps.HDOP_TO_ACCURACY_M)."""
    lines = []
    for i in range(len(track)):
        stamp = datetime.fromtimestamp(track.t_s[i], tz=UTC)
        hhmmss = stamp.strftime("%H%M%S") + ".00"
        lat, ns = _nmea_coord(float(track.lat_deg[i]), True)
        lon, ew = _nmea_coord(float(track.lon_deg[i]), False)
        knots = track.speed_mps[i] * _MPS_TO_KNOTS
        course = _num(float(track.bearing_deg[i]), 1)
        lines.append(
            _nmea_line(
                f"GPRMC,{hhmmss},A,{lat},{ns},{lon},{ew},{knots:.2f},{course},{stamp:%d%m%y},,,A"
            )
        )
        hdop = track.accuracy_m[i] / 5.0
        lines.append(
            _nmea_line(
                f"GPGGA,{hhmmss},{lat},{ns},{lon},{ew},1,09,{hdop:.1f},{track.alt_m[i]:.1f},M,17.0,M,,"
            )
        )
    return ("\r\n".join(lines) + "\r\n").encode()


_GPSLOGGER_HEADER = (
    "time,lat,lon,elevation,accuracy,bearing,speed,satellites,provider,hdop,vdop,pdop,"
    "geoidheight,ageofdgpsdata,dgpsid,activity,battery,annotation"
)


def write_gpslogger_csv(track: Track) -> bytes:
    """GPSLogger for Android CSV (the 18-column header)."""
    lines = [_GPSLOGGER_HEADER]
    for i in range(len(track)):
        lines.append(
            f"{_iso(track.t_s[i], millis=True)},{track.lat_deg[i]:.7f},{track.lon_deg[i]:.7f},"
            f"{track.alt_m[i]:.1f},{track.accuracy_m[i]:.1f},"
            f"{_num(float(track.bearing_deg[i]), 1)},"
            f"{track.speed_mps[i]:.2f},9,gps,{track.accuracy_m[i] / 5.0:.1f},,,,,,,87,"
        )
    return ("\n".join(lines) + "\n").encode()


def write_geojson(track: Track) -> bytes:
    features = []
    for i in range(len(track)):
        props: dict[str, object] = {
            "time": _iso(track.t_s[i]),
            "speed_mps": round(float(track.speed_mps[i]), 2),
            "accuracy_m": round(float(track.accuracy_m[i]), 1),
        }
        if not math.isnan(track.bearing_deg[i]):
            props["bearing"] = round(float(track.bearing_deg[i]), 1)
        coords = [
            round(float(track.lon_deg[i]), 7),
            round(float(track.lat_deg[i]), 7),
            round(float(track.alt_m[i]), 1),
        ]
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": coords},
                "properties": props,
            }
        )
    return (json.dumps({"type": "FeatureCollection", "features": features}) + "\n").encode()


GPS_WRITERS = {
    "gpx": (write_gpx, "gps.gpx"),
    "nmea": (write_nmea, "gps.nmea"),
    "csv": (write_gpslogger_csv, "gps.csv"),
    "geojson": (write_geojson, "gps.geojson"),
}

__all__ = ["GPS_FORMATS", "GPS_WRITERS", "GpsConfig", "sample_gps", "to_track", "write_track_csv"]
