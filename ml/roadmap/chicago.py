"""The mapconstruction.org Chicago benchmark: its GPS trips and its OSM ground-truth graph.

Data: shared/data/mapconstruction (Ahmed, Karagiorgou, Pfoser, Wenk, "A comparison and
evaluation of map construction algorithms", GeoInformatica 19(3), 2015; ODbL data). The zips
are read as shipped, without unpacking:

- ``tracks_chicago.zip``: ``chicago/trips/trip_N.txt``, one ``x y t`` fix a line (UTM 16N
  metres, Unix seconds): 889 trips of the UIC campus shuttles, 118,360 fixes, ~3 s apart.
- ``maps_chicago.zip``: ``chicago_vertices_osm.txt`` (``id,x,y``) and
  ``chicago_edges_osm.txt`` (``id,from,to,flag``), the OSM graph of the traced area, same CRS.

Trips become :class:`ml.track.Track` through :func:`read_xyt` (``source_format``
``mapconstruction_xyt``), with the same validation as an upload (``ml.gps.base.finalize``).
They are benchmark input, not a phone upload format: ``ml.gps.parse_gps`` refuses them (issue
14), as a file with no CRS cannot be placed without knowing which benchmark it came from.
"""

from __future__ import annotations

import functools
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from pyproj import Transformer

from ml.gps.base import GpsError, Rows, decode_utf8, finalize
from ml.track import Track

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# The trip files carry no CRS; mapconstruction.org's Chicago is UTM 16N (first fix -> 41.874 N,
# -87.652 E, checked in shared/data/mapconstruction/README.md).
CHICAGO_CRS = "EPSG:32616"
TRIP_NAME_RE = re.compile(r"^chicago/trips/trip_(\d+)\.txt$")  # not __MACOSX/ forks
VERTICES_NAME = "chicago_vertices_osm.txt"
EDGES_NAME = "chicago_edges_osm.txt"


def trip_names(tracks_zip: Path) -> list[str]:
    """Member names of the trip files, in trip-number order."""
    with zipfile.ZipFile(tracks_zip) as zf:
        names = [n for n in zf.namelist() if TRIP_NAME_RE.match(n)]
    return sorted(names, key=_trip_number)


def _trip_number(name: str) -> int:
    match = TRIP_NAME_RE.match(name)
    assert match is not None
    return int(match.group(1))


def read_trips(tracks_zip: Path) -> list[tuple[str, Track]]:
    """(member name, Track) of every trip, in trip-number order."""
    out = []
    with zipfile.ZipFile(tracks_zip) as zf:
        for name in trip_names(tracks_zip):
            out.append((name, read_xyt(zf.read(name))))
    return out


# --------------------------------------------------------------------------- x y t trips

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_XYT_LINE_RE = re.compile(rf"^\s*({_NUMBER})\s+({_NUMBER})\s+({_NUMBER})\s*$")
_XYT_FIX = "Write one fix per line as 'x y t' (UTM metres, Unix seconds) separated by blanks."


def read_xyt(data: bytes, crs: str = CHICAGO_CRS) -> Track:
    """A mapconstruction.org trip file ('x y t' lines, x/y metres in crs, t Unix s) as a Track.

    The file does not name its zone, so the caller does: Chicago's is the default, another
    city's trips (Berlin: EPSG:32633) pass theirs. Raises GpsError naming the bad line, with
    the same checks as an upload (time order, repeats, coordinate and time range).
    """
    where: list[str] = []
    xyt: list[list[float]] = []
    for lineno, line in enumerate(decode_utf8(data).splitlines(), 1):
        if not line.strip():
            continue
        match = _XYT_LINE_RE.match(line)
        if match is None:
            raise GpsError(
                "malformed", f"line {lineno}: {line[:60]!r} is not three numbers 'x y t'", _XYT_FIX
            )
        where.append(f"line {lineno}")
        xyt.append([float(v) for v in match.groups()])
    rows = Rows()
    if xyt:
        arr = np.asarray(xyt, dtype=np.float64)
        lon_deg, lat_deg = _projected_to_wgs84(crs).transform(arr[:, 0], arr[:, 1])
        for w, t_s, lat, lon in zip(where, arr[:, 2], lat_deg, lon_deg, strict=True):
            rows.add(w, float(t_s), float(lat), float(lon))
    return finalize(rows, "mapconstruction_xyt")


@functools.lru_cache(maxsize=8)
def _projected_to_wgs84(crs: str) -> Transformer:
    # always_xy: (easting, northing) -> (lon, lat) whatever axis order the CRS declares.
    return Transformer.from_crs(crs, "EPSG:4326", always_xy=True)


def extract_trips(tracks_zip: Path, out_dir: Path) -> Path:
    """Unpacked trip files (``out_dir/trip_N.txt``, as the mapeval scorer reads them)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(tracks_zip) as zf:
        for name in trip_names(tracks_zip):
            (out_dir / Path(name).name).write_bytes(zf.read(name))
    return out_dir


@dataclass(frozen=True, eq=False)
class TruthGraph:
    """The OSM ground truth: vertices (N,) ids and (N, 2) UTM 16N metres; edges (M, 2) indices."""

    vertex_ids: IntArray
    xy_utm_m: FloatArray
    edges: IntArray  # rows (from, to) as indices into vertex_ids
    flags: IntArray  # the file's 4th column, 0/1; undocumented upstream, so unused here

    def degree(self) -> IntArray:
        """Undirected degree per vertex; an edge listed in both directions counts once."""
        pairs = np.unique(np.sort(self.edges, axis=1), axis=0)
        pairs = pairs[pairs[:, 0] != pairs[:, 1]]
        return np.bincount(pairs.ravel(), minlength=self.vertex_ids.size).astype(np.int64)


def read_truth_graph(maps_zip: Path) -> TruthGraph:
    """The OSM vertices and edges of maps_chicago.zip."""
    with zipfile.ZipFile(maps_zip) as zf:
        vertices = _csv_numbers(zf.read(VERTICES_NAME), 3)
        edges = _csv_numbers(zf.read(EDGES_NAME), 4)
    ids = vertices[:, 0].astype(np.int64)
    index = {int(v): i for i, v in enumerate(ids)}
    try:
        pairs = np.array([[index[int(a)], index[int(b)]] for a, b in edges[:, 1:3]], np.int64)
    except KeyError as exc:
        raise ValueError(f"{EDGES_NAME}: edge to unknown vertex {exc}") from exc
    return TruthGraph(ids, vertices[:, 1:3].copy(), pairs, edges[:, 3].astype(np.int64))


def _csv_numbers(data: bytes, columns: int) -> FloatArray:
    rows = [line.split(",") for line in data.decode("ascii").splitlines() if line.strip()]
    arr = np.array(rows, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != columns:
        raise ValueError(f"expected {columns} comma-separated numbers a line")
    return arr


def write_truth_csv(maps_zip: Path, out_dir: Path) -> tuple[Path, Path]:
    """The truth's vertices and edges files unpacked, for the scorer's ``--gt V E``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = (out_dir / VERTICES_NAME, out_dir / EDGES_NAME)
    with zipfile.ZipFile(maps_zip) as zf:
        for p in paths:
            p.write_bytes(zf.read(p.name))
    return paths
