"""GPX 1.0 / 1.1 (gpxpy).

``<trkpt>``; when a file has no track points, ``<rtept>`` and then ``<wpt>`` that carry a
``<time>``. ``<ele>`` -> alt_m; speed from GPX 1.0 ``<speed>`` or an extension element named
``speed`` (m/s); bearing from ``<course>`` or an extension named ``course``/``bearing``/
``heading``; accuracy_m from an extension named ``accuracy``/``hacc``, else ``<hdop>`` *
``HDOP_TO_ACCURACY_M``. Times without a zone are UTC, as the GPX schema defines.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

import gpxpy
import gpxpy.gpx

from ml.gps.base import (
    HDOP_TO_ACCURACY_M,
    NAN,
    GpsError,
    Rows,
    SniffHead,
    datetime_to_s,
    decode_utf8,
    first_finite,
    float_or_nan,
)

_GPX_ROOT_RE = re.compile(r"<(?:[A-Za-z_][\w.-]*:)?gpx[\s/>]")


_XML_ENCODING_RE = re.compile(rb"""^\s*<\?xml[^>]*encoding\s*=\s*["']([A-Za-z0-9._-]+)["']""")
_GPX_SPEED_TAGS = frozenset({"speed"})
_GPX_BEARING_TAGS = frozenset({"course", "bearing", "heading"})
_GPX_ACCURACY_TAGS = frozenset({"accuracy", "hacc", "horizontal_accuracy"})


def _parse_gpx(data: bytes) -> Rows:
    text = _decode_xml(data)
    # GPX never needs a document type: refusing any DOCTYPE rules out entity expansion
    # (billion laughs), external entities (XXE) and external DTDs in one check, whatever a
    # future XML parser under gpxpy would do with them (issue 19).
    if "<!DOCTYPE" in text or "<!ENTITY" in text:
        raise GpsError(
            "malformed",
            "the GPX declares a document type or XML entities (<!DOCTYPE>), which GPX never needs",
            "Export a plain GPX file.",
        )
    try:
        gpx = gpxpy.parse(text)
    except (gpxpy.gpx.GPXException, ValueError) as exc:
        raise GpsError(
            "malformed",
            f"the GPX is not valid XML/GPX: {exc}",
            "Re-export the GPX; it may be truncated (the upload may have been cut off).",
        ) from exc
    rows = Rows()
    for where, point in _gpx_points(gpx):
        _add_gpx_point(rows, where, point)
    return rows


def _decode_xml(data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        match = _XML_ENCODING_RE.match(data)
        if match is None:
            return decode_utf8(data)  # raises with the position
        try:
            return data.decode(match.group(1).decode("ascii"))
        except (LookupError, UnicodeDecodeError) as exc:
            raise GpsError(
                "malformed",
                f"the GPX cannot be decoded as its declared encoding {match.group(1)!r}",
                "Export the GPX as UTF-8.",
            ) from exc


def _gpx_points(gpx: gpxpy.gpx.GPX) -> list[tuple[str, Any]]:
    """Track points; when there are none, timed route points, then timed waypoints."""
    trkpts: list[tuple[str, Any]] = []
    for ti, track in enumerate(gpx.tracks, 1):
        for si, segment in enumerate(track.segments, 1):
            for point in segment.points:
                label = f"trkpt {len(trkpts) + 1} (track {ti}, segment {si})"
                trkpts.append((label, point))
    if trkpts:
        _require_gpx_times(trkpts)
        return trkpts
    rtepts = [
        (f"rtept {i} (route {ri})", p)
        for ri, route in enumerate(gpx.routes, 1)
        for i, p in enumerate(route.points, 1)
        if p.time is not None
    ]
    if rtepts:
        return rtepts
    wpts = [(f"wpt {i}", p) for i, p in enumerate(gpx.waypoints, 1) if p.time is not None]
    if wpts:
        return wpts
    raise GpsError(
        "no_timestamps",
        "the GPX has no <trkpt>, and no <rtept>/<wpt> with a <time>",
        "Export the recorded track (not a planned route) with timestamps.",
    )


def _require_gpx_times(points: Sequence[tuple[str, Any]]) -> None:
    missing = [where for where, p in points if p.time is None]
    if not missing:
        return
    detail = (
        "no <trkpt> has a <time>"
        if len(missing) == len(points)
        else f"{missing[0]} has no <time> ({len(missing)} of {len(points)} points lack one)"
    )
    raise GpsError(
        "no_timestamps",
        detail,
        "Export the recorded track with timestamps; planned routes have no times.",
    )


def _add_gpx_point(rows: Rows, where: str, point: Any) -> None:
    extras = _gpx_extension_values(point)
    hdop = float_or_nan(point.horizontal_dilution)
    accuracy_m = extras.get("accuracy", hdop * HDOP_TO_ACCURACY_M)
    rows.add(
        where,
        datetime_to_s(point.time, naive_is_utc=True),
        float(point.latitude),
        float(point.longitude),
        alt_m=float_or_nan(point.elevation),
        # rtept/wpt have no <speed> in gpxpy's model, only trkpt does (GPX 1.0).
        speed_mps=first_finite(
            float_or_nan(getattr(point, "speed", None)), extras.get("speed", NAN)
        ),
        bearing_deg=first_finite(
            float_or_nan(getattr(point, "course", None)), extras.get("bearing", NAN)
        ),
        accuracy_m=accuracy_m,
    )


def _gpx_extension_values(point: Any) -> dict[str, float]:
    """speed/bearing/accuracy from any extension element with a matching local name."""
    found: dict[str, float] = {}
    for root in getattr(point, "extensions", None) or []:
        for element in root.iter():
            tag = str(element.tag).rsplit("}", 1)[-1].rsplit(":", 1)[-1].lower()
            key = _gpx_extension_key(tag)
            value = float_or_nan((element.text or "").strip() or None)
            if key is not None and key not in found and math.isfinite(value):
                found[key] = value
    return found


def _gpx_extension_key(tag: str) -> str | None:
    if tag in _GPX_SPEED_TAGS:
        return "speed"
    if tag in _GPX_BEARING_TAGS:
        return "bearing"
    if tag in _GPX_ACCURACY_TAGS:
        return "accuracy"
    return None


class GpxReader:
    """GPX files: the root element decides (any namespace prefix)."""

    formats: tuple[str, ...] = ("gpx",)

    def sniff(self, head: SniffHead) -> str | None:
        text = head.text
        if text is None or not text.startswith("<"):
            return None
        return "gpx" if _GPX_ROOT_RE.search(text) else None

    def read_rows(self, data: bytes, fmt: str) -> Rows:
        return _parse_gpx(data)


READER = GpxReader()
