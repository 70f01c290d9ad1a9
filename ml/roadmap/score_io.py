"""Inputs of the map scorer (ml.roadmap.score): graphs and traces from files, in one metric CRS.

A graph is one of:

- mapconstruction.org CSV: a vertices file (``id,x,y``) and an edges file (``id,from,to[,..]``),
  commas or blanks, metres in a projected CRS the files do not name;
- GeoJSON LineString / MultiLineString features (the map export, ml.roadmap.export, or OSM
  ways), WGS84 unless the document names another CRS (``crs`` member, GeoJSON 2008);
- the map version document (ml.roadmap.mapjson), scored as its centreline export.

Everything is scored in ``crs`` (a projected CRS in metres, e.g. EPSG:32616). Without one, a
CSV cannot be placed (its CRS is unnamed) and an all-WGS84 set of inputs is scored in a local
transverse Mercator frame centred on the map (ml.geo.LocalFrame): a few mm per km off true
distance within a city.

Traces (to cut the truth to the driven roads): a folder of files, or one file; ``*.txt`` are
mapconstruction ``x y t`` trips in ``crs``, anything else a phone GPS file (ml.gps.parse_gps).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from ml.geo import LocalFrame
from ml.gps import GpsError, parse_gps
from ml.roadmap.export import centreline_lines_m
from ml.roadmap.mapjson import FORMAT as MAP_FORMAT
from ml.roadmap.mapjson import road_map_from_json
from ml.roadmap.score import RoadGraph, ScoreInputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

WGS84 = "EPSG:4326"
_FIX_CRS = "Pass --crs EPSG:N, the projected CRS (metres) of the CSV files and x y t traces."


@dataclass(frozen=True)
class GraphFile:
    """A graph as read, before projection: polylines, or vertices and edges (CSV), and the
    CRS they are in.

    crs None: metres in the (unnamed) scoring CRS, as mapconstruction CSV files are.
    """

    name: str
    lines: list[FloatArray]
    crs: str | None
    vertices: FloatArray | None = None  # (N, 2), with edges (E, 2) indices, instead of lines
    edges: IntArray | None = None

    def points(self) -> list[FloatArray]:
        return self.lines if self.vertices is None else [self.vertices]


def _numbers(path: Path, field: str, min_cols: int) -> list[tuple[int, list[str]]]:
    """(line number, fields) of a CSV / blank separated file; a non-numeric first line is a
    header and skipped."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScoreInputError(field, f"cannot read {path}: {exc}", "Pass a text file.") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        cols = line.replace(",", " ").split()
        if not cols:
            continue
        if len(cols) < min_cols:
            raise ScoreInputError(
                field,
                f"{path.name} line {lineno} has {len(cols)} fields, needs {min_cols}",
                "Write mapconstruction CSV: vertices 'id,x,y', edges 'id,from,to'.",
            )
        rows.append((lineno, cols))
    return rows


def read_mapconstruction(vertices: Path, edges: Path, field: str) -> GraphFile:
    """mapconstruction.org vertices / edges files, vertices in the file's order."""
    xy: dict[str, tuple[float, float]] = {}
    for k, (lineno, cols) in enumerate(_numbers(vertices, field, 3)):
        try:
            xy[cols[0]] = (float(cols[1]), float(cols[2]))
        except ValueError:
            if k == 0:  # a header
                continue
            raise ScoreInputError(
                field,
                f"{vertices.name} line {lineno}: x, y {cols[1:3]} are not numbers",
                "Write vertices as 'id,x,y' in metres.",
            ) from None
    index = {v: i for i, v in enumerate(xy)}
    pairs: list[tuple[int, int]] = []
    for k, (lineno, cols) in enumerate(_numbers(edges, field, 3)):
        u, v = cols[1], cols[2]
        if u not in xy or v not in xy:
            if k == 0 and not (u.isdigit() and v.isdigit()):  # a header
                continue
            raise ScoreInputError(
                field,
                f"{edges.name} line {lineno}: vertex {u if u not in xy else v} is not in "
                f"{vertices.name}",
                "Pass the vertices file that goes with the edges file.",
            )
        pairs.append((index[u], index[v]))
    xy_m = np.array(list(xy.values()), dtype=np.float64).reshape(-1, 2)
    e = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return GraphFile(edges.name, [], None, xy_m, e)


def _geojson_crs(doc: dict[str, Any]) -> str:
    """The document's CRS: the 2008 ``crs`` member's name, else WGS84 (RFC 7946)."""
    crs = doc.get("crs")
    if not isinstance(crs, dict):
        return WGS84
    name = str(crs.get("properties", {}).get("name", WGS84))
    if "CRS84" in name:
        return WGS84
    match = re.search(r"EPSG:+(\d+)$", name)
    return f"EPSG:{match.group(1)}" if match else name


def _geometry_lines(geom: Any, where: str, field: str) -> list[FloatArray]:
    if not isinstance(geom, dict):
        return []
    kind = geom.get("type")
    if kind == "GeometryCollection":
        return [x for g in geom.get("geometries", []) for x in _geometry_lines(g, where, field)]
    parts = {"LineString": [geom.get("coordinates")], "MultiLineString": geom.get("coordinates")}
    if kind not in parts:
        return []  # points, polygons: not roads
    out = []
    for part in parts[kind] or []:
        try:
            xy = np.asarray(part, dtype=np.float64)[:, :2]
        except (ValueError, IndexError, TypeError):
            raise ScoreInputError(
                field, f"{where}: coordinates are not [x, y] pairs", "Write valid GeoJSON."
            ) from None
        if len(xy) >= 2:
            out.append(xy)
    return out


def read_geojson(doc: dict[str, Any], name: str, field: str) -> GraphFile:
    """LineString / MultiLineString features (others are not roads and are left out)."""
    collection = doc.get("type") == "FeatureCollection"
    features = (doc.get("features") or []) if collection else [doc]
    lines: list[FloatArray] = []
    for i, feat in enumerate(features):
        geom = feat.get("geometry") if feat.get("type") == "Feature" else feat
        lines.extend(_geometry_lines(geom, f"{name} feature {i}", field))
    if not lines:
        raise ScoreInputError(
            field, f"{name} has no LineString", "Pass a GeoJSON of roads drawn as LineStrings."
        )
    return GraphFile(name, lines, _geojson_crs(doc))


def read_map_json(doc: dict[str, Any], name: str, field: str) -> GraphFile:
    """The map version document as its centreline lines (the same view as the GeoJSON export)."""
    try:
        road_map, frame = road_map_from_json(doc)
    except ValueError as exc:
        raise ScoreInputError(field, f"{name}: {exc}", "Pass a map.json navloc wrote.") from None
    lines = []
    for _, xy in centreline_lines_m(road_map):
        lat, lon = frame.to_wgs84(xy[:, 0], xy[:, 1])
        lines.append(np.stack((lon, lat), axis=1))
    return GraphFile(name, lines, WGS84)


def read_graph_file(paths: list[Path], field: str) -> GraphFile:
    """One GeoJSON / map.json file, or VERTICES EDGES CSV files."""
    if len(paths) == 2:
        return read_mapconstruction(paths[0], paths[1], field)
    if len(paths) != 1:
        raise ScoreInputError(
            field,
            f"{len(paths)} files given",
            "Pass one GeoJSON or map.json file, or the two mapconstruction files VERTICES EDGES.",
        )
    path = paths[0]
    try:
        doc = json.loads(path.read_bytes())
    except OSError as exc:
        raise ScoreInputError(field, f"cannot read {path}: {exc}", "Pass a file.") from None
    except ValueError:
        raise ScoreInputError(
            field,
            f"{path.name} is not JSON",
            "Pass a GeoJSON or map.json file, or mapconstruction CSV as VERTICES EDGES.",
        ) from None
    if not isinstance(doc, dict):
        raise ScoreInputError(field, f"{path.name} is not a JSON object", "Pass GeoJSON.")
    if doc.get("format") == MAP_FORMAT:
        return read_map_json(doc, path.name, field)
    return read_geojson(doc, path.name, field)


# --------------------------------------------------------------------------- projection


class MetricFrame:
    """The scoring CRS: a named projected CRS, or a local frame around the map (module doc).

    crs None and local None: every input is in the same unnamed metres (all CSV).
    """

    def __init__(self, crs: str | None, around: list[GraphFile]) -> None:
        self.crs = crs
        self.local: LocalFrame | None = None
        if crs is not None:
            _check_projected(crs)
            return
        named = {g.crs for g in around if g.crs is not None}
        unnamed = [g.name for g in around if g.crs is None]
        if unnamed and named:
            raise ScoreInputError(
                "crs", f"{', '.join(unnamed)}: metres in a CRS the files do not name", _FIX_CRS
            )
        only = next(iter(named)) if len(named) == 1 else None
        if only is not None and only != WGS84 and _is_projected(only):
            self.crs = only
        elif named:
            lon_lat = np.concatenate(
                [_to_wgs84(x, g.crs) for g in around if g.crs is not None for x in g.points()]
            )
            self.local = LocalFrame.for_points(lon_lat[:, 1], lon_lat[:, 0])

    def project(self, xy: FloatArray, src: str | None) -> FloatArray:
        """(K, 2) xy in src (None: the scoring CRS's unnamed metres) -> scoring metres."""
        if src is None:
            if self.local is not None:
                raise ScoreInputError("crs", "x y t input in unnamed metres", _FIX_CRS)
            return xy
        if self.local is not None:
            lon_lat = _to_wgs84(xy, src)
            x, y = self.local.to_local(lon_lat[:, 1], lon_lat[:, 0])
            return np.stack((x, y), axis=1)
        if self.crs is None:
            raise ScoreInputError("crs", "lon/lat input beside CSV files", _FIX_CRS)
        if src == self.crs:
            return xy
        x, y = Transformer.from_crs(src, self.crs, always_xy=True).transform(xy[:, 0], xy[:, 1])
        return np.stack((np.asarray(x), np.asarray(y)), axis=1)

    def graph(self, g: GraphFile, snap_m: float) -> RoadGraph:
        if g.vertices is not None and g.edges is not None:
            return RoadGraph.from_edges(self.project(g.vertices, g.crs), g.edges, snap_m)
        return RoadGraph.from_lines([self.project(x, g.crs) for x in g.lines], snap_m)

    def describe(self) -> str:
        if self.local is not None:
            lat, lon = self.local.origin_lat_deg, self.local.origin_lon_deg
            return f"local transverse Mercator at {lat:.5f}, {lon:.5f}"
        return self.crs or "the CSV files' metres"


def _is_projected(crs: str) -> bool:
    try:
        return bool(CRS.from_user_input(crs).is_projected)
    except CRSError:
        raise ScoreInputError("crs", f"{crs!r} is not a CRS pyproj knows", _FIX_CRS) from None


def _check_projected(crs: str) -> None:
    if not _is_projected(crs):
        raise ScoreInputError("crs", f"{crs} is not a projected CRS in metres", _FIX_CRS)


def _to_wgs84(xy: FloatArray, src: str) -> FloatArray:
    if src == WGS84:
        return xy
    lon, lat = Transformer.from_crs(src, WGS84, always_xy=True).transform(xy[:, 0], xy[:, 1])
    return np.stack((np.asarray(lon), np.asarray(lat)), axis=1)


def read_traces(path: Path, frame: MetricFrame) -> list[FloatArray]:
    """Every trace under path (module docstring), in the scoring metres."""
    files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
    if not files:
        raise ScoreInputError("traces", f"{path} has no files", "Pass a folder of GPS traces.")
    out = []
    for f in files:
        if f.suffix == ".txt":
            out.append(frame.project(_read_xyt(f), None))
            continue
        try:
            track = parse_gps(f.read_bytes())
        except GpsError as exc:
            raise ScoreInputError("traces", f"{f.name}: {exc}", "Pass GPS files.") from None
        out.append(frame.project(np.stack((track.lon_deg, track.lat_deg), axis=1), WGS84))
    return out


def _read_xyt(path: Path) -> FloatArray:
    rows = _numbers(path, "traces", 2)
    try:
        xy = np.array([[float(c[0]), float(c[1])] for _, c in rows], dtype=np.float64)
    except ValueError:
        raise ScoreInputError(
            "traces", f"{path.name} has a line that is not numbers 'x y t'", _FIX_CRS
        ) from None
    return xy.reshape(-1, 2)
