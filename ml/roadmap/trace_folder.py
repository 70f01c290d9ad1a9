"""A map from a folder of GPS files, outside any area's rows (issue 18, `navloc map build`).

The admin's first map of a new city: a folder of traces, maybe no intersection list. Each file
is read as an upload is (ml.gps.parse_gps sniffs GPX, NMEA, GPSLogger CSV, CSV, GeoJSON, EXIF;
GoPro MP4/MOV through their GPMF track) or, named explicitly, as the mapconstruction
benchmark's projected ``x y t`` trips (ml.roadmap.chicago.read_xyt, in a CRS the caller names:
the files carry none). The map is the product's own build, ml.roadmap.build.build_area_map, on
an area that covers every trace, with the given nodes accepted or, without them, its proposals.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import CRS
from pyproj.exceptions import CRSError

from ml.geo import LocalFrame
from ml.gps import GpsError, parse_gps
from ml.gps.factory import UPLOAD_FORMATS
from ml.gps.gpmf import track_from_mp4
from ml.roadmap.build import (
    AreaDrive,
    AreaFrame,
    AreaMapConfig,
    AreaNodes,
    build_area_map,
)
from ml.roadmap.chicago import read_xyt
from ml.roadmap.graph import Intersection
from ml.track import Track

XYT_FORMAT = "xyt"
TRACE_FORMATS = ("auto", *UPLOAD_FORMATS, "gpmf", XYT_FORMAT)
VIDEO_SUFFIXES = (".mp4", ".mov")
AREA_MARGIN_M = 100.0  # the area box around the traces: room for node discs at the rim
DEFAULT_NODE_RADIUS_M = 25.0  # a given node without radius_m: a junction plus GPS scatter


class TraceFolderError(ValueError):
    """Input the build cannot use: which option, what is wrong and how to fix it."""

    def __init__(self, field: str, problem: str, fix: str) -> None:
        super().__init__(f"{field}: {problem}. {fix}")
        self.field = field
        self.problem = problem
        self.fix = fix


@dataclass(frozen=True)
class TraceFile:
    name: str  # path relative to the folder
    track: Track


def trace_files(folder: Path) -> list[Path]:
    """Every regular file under folder (subfolders too), sorted; dot files skipped."""
    if folder.is_file():
        return [folder]
    return sorted(
        p
        for p in folder.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts)
    )


def _check_crs(crs: str | None) -> str:
    fix = "Pass --crs EPSG:N, the projected CRS (metres) the x y t files are in."
    if crs is None:
        raise TraceFolderError("crs", "x y t files name no CRS", fix)
    try:
        projected = CRS.from_user_input(crs).is_projected
    except CRSError:
        raise TraceFolderError("crs", f"{crs!r} is not a CRS pyproj knows", fix) from None
    if not projected:
        raise TraceFolderError("crs", f"{crs} is not a projected CRS in metres", fix)
    return crs


def read_trace(path: Path, fmt: str, crs: str | None) -> Track:
    """One file as a Track; raises GpsError (the file's fault) or TraceFolderError."""
    if fmt == XYT_FORMAT:
        return read_xyt(path.read_bytes(), _check_crs(crs))
    if fmt == "gpmf" or (fmt == "auto" and path.suffix.lower() in VIDEO_SUFFIXES):
        track = track_from_mp4(path)
        if track is None:
            raise GpsError("no_fixes", "the video carries no GPS track", "Pass GPS files.")
        return track
    return parse_gps(path.read_bytes(), None if fmt == "auto" else fmt)


def read_trace_folder(
    folder: Path,
    fmt: str = "auto",
    crs: str | None = None,
    skip_unreadable: bool = False,
    on_file: Callable[[int, int, str, str | None], None] | None = None,
) -> list[TraceFile]:
    """Every trace under folder. on_file(done, total, name, problem or None) reports each file;
    an unreadable file stops the read (TraceFolderError naming it) unless skip_unreadable."""
    if fmt not in TRACE_FORMATS:
        raise TraceFolderError(
            "format", f"{fmt!r} is not a trace format", f"Use one of {', '.join(TRACE_FORMATS)}."
        )
    if fmt == XYT_FORMAT:
        _check_crs(crs)
    files = trace_files(folder)
    if not files:
        raise TraceFolderError("traces", f"{folder} holds no files", "Pass a folder of GPS files.")
    out: list[TraceFile] = []
    for i, path in enumerate(files):
        name = str(path.relative_to(folder)) if path != folder else path.name
        try:
            track = read_trace(path, fmt, crs)
        except GpsError as exc:
            if not skip_unreadable:
                raise TraceFolderError(
                    "traces",
                    f"{name}: {exc.detail}",
                    f"{exc.fix} Or remove the file, or pass --skip-unreadable to build without it.",
                ) from None
            if on_file is not None:
                on_file(i + 1, len(files), name, exc.detail)
            continue
        out.append(TraceFile(name, track))
        if on_file is not None:
            on_file(i + 1, len(files), name, None)
    if not out:
        raise TraceFolderError("traces", f"no file under {folder} is a trace", "Pass GPS files.")
    return out


def area_for_tracks(tracks: Sequence[Track], area_id: str = "traces") -> AreaFrame:
    """A local frame at the traces' centroid and a box around all of them."""
    lat = np.concatenate([t.lat_deg for t in tracks])
    lon = np.concatenate([t.lon_deg for t in tracks])
    frame = LocalFrame.for_points(lat, lon)
    x, y = frame.to_local(lat, lon)
    m = AREA_MARGIN_M
    box = (float(x.min()) - m, float(y.min()) - m, float(x.max()) + m, float(y.max()) + m)
    return AreaFrame(area_id, frame, box)


def _node_from_feature(feature: Any, k: int, frame: LocalFrame) -> Intersection:
    geom = feature.get("geometry") if isinstance(feature, dict) else None
    if not isinstance(geom, dict) or geom.get("type") != "Point":
        raise TraceFolderError(
            "nodes", f"feature {k} is not a Point", "Give each node as a GeoJSON Point."
        )
    coords: Any = geom.get("coordinates")
    props = feature.get("properties") or {}
    try:
        lon, lat = float(coords[0]), float(coords[1])
        radius = float(props.get("radius_m", DEFAULT_NODE_RADIUS_M))
    except (TypeError, ValueError, IndexError):
        raise TraceFolderError(
            "nodes",
            f"feature {k} has no [lon, lat] numbers (or a radius_m that is not a number)",
            "Write coordinates as [lon, lat] in degrees and radius_m in metres.",
        ) from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(radius) and radius > 0):
        raise TraceFolderError(
            "nodes",
            f"feature {k}: lon {lon}, lat {lat}, radius_m {radius} out of range",
            "Write WGS84 [lon, lat] degrees and a positive radius_m.",
        )
    node_id = str(props.get("node_id") or props.get("node") or props.get("id") or f"g{k}")
    x, y = frame.to_local(lat, lon)
    return Intersection(node_id, float(x), float(y), radius)


def read_nodes_file(path: Path, frame: LocalFrame) -> list[Intersection]:
    """Given intersections: a GeoJSON FeatureCollection of Points (WGS84), each with an
    optional radius_m (default DEFAULT_NODE_RADIUS_M) and node_id / node / id property."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TraceFolderError(
            "nodes", f"{path.name} is not readable JSON: {exc}", "Pass a GeoJSON of Points."
        ) from None
    features = doc.get("features") if isinstance(doc, dict) else None
    if not isinstance(features, list) or not features:
        raise TraceFolderError(
            "nodes", f"{path.name} has no features", "Pass a GeoJSON FeatureCollection of Points."
        )
    nodes = [_node_from_feature(f, k, frame) for k, f in enumerate(features)]
    ids = [n.node_id for n in nodes]
    if len(set(ids)) != len(ids):
        raise TraceFolderError("nodes", "two nodes share an id", "Give every node its own id.")
    return nodes


def build_folder_map(
    traces: Sequence[TraceFile],
    area: AreaFrame,
    nodes: Sequence[Intersection] | None,
    out_dir: Path,
    conf: AreaMapConfig | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> Path:
    """build_area_map on the traces (one drive each): given nodes accepted, else proposed."""
    given = tuple(nodes or ())
    drives = [AreaDrive(f"trace{i:05d}", t.track) for i, t in enumerate(traces)]
    return build_area_map(
        conf or AreaMapConfig(),
        drives,
        AreaNodes(accepted=given, known=given, next_node_number=1),
        area,
        out_dir,
        progress,
    )
