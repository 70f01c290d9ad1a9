"""GeoJSON: timed Point features, or lines with one time per coordinate.

A FeatureCollection (or a single Feature) of Point features whose properties carry
``time``/``timestamp`` (ISO 8601 with zone, or Unix seconds), and/or LineString /
MultiLineString / MultiPoint features whose properties carry ``coordTimes`` (the togeojson
convention) or ``times``, one per coordinate. Coordinates are ``[lon, lat(, alt)]``.
Optional Point properties: ``speed``/``speed_mps``, ``bearing``/``course``/``heading``,
``accuracy``/``accuracy_m``.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from typing import Any

from ml.gps.base import NAN, GpsError, Rows, SniffHead, decode_utf8, parse_time_text

_GEOJSON_TYPE_RE = re.compile(
    r'"type"\s*:\s*"(?:FeatureCollection|Feature|LineString|MultiLineString|Point|MultiPoint)"'
)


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


def _parse_geojson(data: bytes) -> Rows:
    try:
        doc = json.loads(decode_utf8(data))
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
    rows = Rows()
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


def _add_geojson_feature(rows: Rows, where: str, feature: Any) -> None:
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


def _add_geojson_point(rows: Rows, where: str, coords: Any, props: dict[str, Any]) -> None:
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
    rows: Rows, where: str, geometry: dict[str, Any], props: dict[str, Any]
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


def _add_geojson_part(rows: Rows, where: str, coords: Any, times: Any) -> None:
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
    alt_m = float(coords[2]) if len(coords) > 2 else NAN
    return float(coords[0]), float(coords[1]), alt_m


def _json_number(props: dict[str, Any], keys: Sequence[str], where: str) -> float:
    value = next((props[k] for k in keys if props.get(k) is not None), None)
    if value is None:
        return NAN
    if not _is_number(value):
        raise GpsError("malformed", f"{where}: {value!r} is not a number", _GEOJSON_FIX)
    return float(value)


def _json_time(value: Any, where: str) -> float:
    if _is_number(value):
        return float(value)
    if isinstance(value, str):
        return parse_time_text(value, where, numeric_ok=False)
    raise GpsError(
        "no_timestamps",
        f"{where}: time {value!r} is neither ISO 8601 text nor Unix seconds",
        "Write times as ISO 8601 with zone, e.g. 2024-05-01T12:00:00Z.",
    )


def _is_number(value: Any) -> bool:
    # bool is an int in Python, but `true` is not a coordinate.
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


class GeoJsonReader:
    """JSON objects whose head names a GeoJSON type."""

    formats: tuple[str, ...] = ("geojson",)

    def sniff(self, head: SniffHead) -> str | None:
        text = head.text
        if text is None or not text.startswith("{"):
            return None
        return "geojson" if _GEOJSON_TYPE_RE.search(text) else None

    def read_rows(self, data: bytes, fmt: str) -> Rows:
        return _parse_geojson(data)


READER = GeoJsonReader()
