"""WGS84 <-> local metric frame, headings and ego-frame transforms.

Frames (DESIGN.md, domain notes):

- WGS84: lat/lon degrees.
- Local frame: a transverse Mercator projection centred on an origin (one per area or per
  track), x east, y north, metres. Within a few tens of km of the origin its scale error is
  below 1e-5, so distances and angles in it are those on the ground.
- Ego frame: x forward, y left, metres, at a pose (x_m, y_m, heading_rad) in the local frame.

Headings inside ``ml/`` are radians counter-clockwise from local x (east); bearings in
degrees clockwise from north exist only where data enters or leaves (GPS files, GeoJSON),
and are converted there, once, with :func:`bearing_deg_to_heading_rad` /
:func:`heading_rad_to_bearing_deg`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from pyproj import Transformer

if TYPE_CHECKING:
    from ml.track import Track

FloatArray = npt.NDArray[np.float64]
ArrayLike = npt.ArrayLike


@dataclass(frozen=True)
class LocalFrame:
    """Transverse Mercator frame centred on (origin_lat_deg, origin_lon_deg): x east, y north, m."""

    origin_lat_deg: float
    origin_lon_deg: float
    _forward: Transformer = field(init=False, repr=False, compare=False)
    _inverse: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lat, lon = float(self.origin_lat_deg), float(self.origin_lon_deg)
        # Transverse Mercator degenerates towards the poles; no road drive is there.
        if not (
            math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 85.0 and abs(lon) <= 180.0
        ):
            raise ValueError(
                f"LocalFrame origin ({lat!r}, {lon!r}) must be |lat| <= 85, |lon| <= 180"
            )
        proj = (
            f"+proj=tmerc +lat_0={lat!r} +lon_0={lon!r} +k=1 +x_0=0 +y_0=0 "
            "+ellps=WGS84 +units=m +no_defs"
        )
        # always_xy: pyproj takes (lon, lat) then, whatever the CRS axis order says.
        object.__setattr__(
            self, "_forward", Transformer.from_crs("EPSG:4326", proj, always_xy=True)
        )
        object.__setattr__(
            self, "_inverse", Transformer.from_crs(proj, "EPSG:4326", always_xy=True)
        )

    @classmethod
    def for_points(cls, lat_deg: ArrayLike, lon_deg: ArrayLike) -> LocalFrame:
        """Frame centred on the centroid of finite points (longitude averaged on the circle)."""
        lat = np.asarray(lat_deg, dtype=np.float64).ravel()
        lon = np.asarray(lon_deg, dtype=np.float64).ravel()
        ok = np.isfinite(lat) & np.isfinite(lon)
        if not ok.any():
            raise ValueError("LocalFrame.for_points needs at least one finite point")
        lon_rad = np.radians(lon[ok])
        # A circular mean keeps a track that crosses the antimeridian centred on itself.
        lon_c = math.degrees(
            math.atan2(float(np.sin(lon_rad).mean()), float(np.cos(lon_rad).mean()))
        )
        return cls(float(lat[ok].mean()), lon_c)

    @classmethod
    def for_track(cls, track: Track) -> LocalFrame:
        """Frame centred on the centroid of the track's fixes."""
        return cls.for_points(track.lat_deg, track.lon_deg)

    def to_local(self, lat_deg: ArrayLike, lon_deg: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """WGS84 degrees -> (x_m east, y_m north); any shape, vectorised."""
        lat = np.asarray(lat_deg, dtype=np.float64)
        lon = np.asarray(lon_deg, dtype=np.float64)
        x, y = self._forward.transform(lon, lat)
        return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)

    def to_wgs84(self, x_m: ArrayLike, y_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(x_m east, y_m north) -> (lat_deg, lon_deg); any shape, vectorised."""
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        lon, lat = self._inverse.transform(x, y)
        return np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)

    def to_dict(self) -> dict[str, object]:
        """JSON-safe description, enough to rebuild the frame (reports, artifacts)."""
        return {
            "proj": "tmerc",
            "origin_lat_deg": float(self.origin_lat_deg),
            "origin_lon_deg": float(self.origin_lon_deg),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LocalFrame:
        """The frame to_dict described."""
        if data.get("proj") != "tmerc":
            raise ValueError(f"not a local tmerc frame: {data!r}")
        return cls(float(data["origin_lat_deg"]), float(data["origin_lon_deg"]))


# --------------------------------------------------------------------------- headings


def wrap_angle_rad(angle_rad: ArrayLike) -> FloatArray:
    """Angle(s) wrapped into [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


def bearing_deg_to_heading_rad(bearing_deg: ArrayLike) -> FloatArray:
    """Bearing (deg clockwise from north) -> heading (rad counter-clockwise from east)."""
    return wrap_angle_rad(np.radians(90.0 - np.asarray(bearing_deg, dtype=np.float64)))


def heading_rad_to_bearing_deg(heading_rad: ArrayLike) -> FloatArray:
    """Heading (rad counter-clockwise from east) -> bearing (deg clockwise from north, [0, 360))."""
    bearing = (90.0 - np.degrees(np.asarray(heading_rad, dtype=np.float64))) % 360.0
    # -1e-15 % 360 rounds to 360.0; keep the documented half-open range.
    return np.asarray(np.where(bearing >= 360.0, 0.0, bearing), dtype=np.float64)


def angle_diff_rad(a_rad: ArrayLike, b_rad: ArrayLike) -> FloatArray:
    """Signed smallest difference a - b, in [-pi, pi)."""
    return wrap_angle_rad(np.asarray(a_rad, dtype=np.float64) - np.asarray(b_rad, dtype=np.float64))


# --------------------------------------------------------------------------- ego frame


def world_to_ego(
    x_m: ArrayLike,
    y_m: ArrayLike,
    pose_x_m: ArrayLike,
    pose_y_m: ArrayLike,
    pose_heading_rad: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Local-frame points -> ego frame (x forward, y left) of the pose; numpy broadcasting.

    E.g. points (N, 7) with poses (N, 1) give (N, 7) ego points, one pose per row.
    """
    dx = np.asarray(x_m, dtype=np.float64) - np.asarray(pose_x_m, dtype=np.float64)
    dy = np.asarray(y_m, dtype=np.float64) - np.asarray(pose_y_m, dtype=np.float64)
    h = np.asarray(pose_heading_rad, dtype=np.float64)
    c, s = np.cos(h), np.sin(h)
    return c * dx + s * dy, -s * dx + c * dy


def ego_to_world(
    fwd_m: ArrayLike,
    left_m: ArrayLike,
    pose_x_m: ArrayLike,
    pose_y_m: ArrayLike,
    pose_heading_rad: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Inverse of :func:`world_to_ego`: ego points (x forward, y left) -> local frame."""
    f = np.asarray(fwd_m, dtype=np.float64)
    left = np.asarray(left_m, dtype=np.float64)
    h = np.asarray(pose_heading_rad, dtype=np.float64)
    c, s = np.cos(h), np.sin(h)
    x = np.asarray(pose_x_m, dtype=np.float64) + c * f - s * left
    y = np.asarray(pose_y_m, dtype=np.float64) + s * f + c * left
    return x, y


def path_length_m(x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
    """Cumulative distance along a polyline, starting at 0 (the paper's d for map segments)."""
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    step = np.hypot(np.diff(x), np.diff(y))
    return np.concatenate(([0.0], np.cumsum(step)))
