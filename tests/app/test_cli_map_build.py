"""`navloc map build`: an area map from a folder of GPS files, as an admin runs it (issue 18).

The fixture is a small town of 4 x 4 junctions 180 m apart (UTM 35N, Helsinki's zone) with
trips simulated on it by ml.sim.graph_traces (the drive world's phone GPS error model); the
real CLI builds the map with the product's builder, and the test reads the GeoJSON it wrote.
"""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely
from pyproj import Transformer
from typer.testing import CliRunner

from app.cli import app
from ml.roadmap.score import RoadGraph, ScoreConfig, score_map
from ml.sim.graph_traces import SimTrace, TraceSimConfig, simulate_graph_traces, xyt_bytes
from ml.sim.phone_gps import GPS_WRITERS
from tests.conftest import SHARED_DATA

runner = CliRunner()
CRS = "EPSG:32635"
ORIGIN_M = (385_000.0, 6_672_000.0)
BLOCK_M = 180.0
N = 4  # junctions a side
TO_WGS84 = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
TO_UTM = Transformer.from_crs("EPSG:4326", CRS, always_xy=True)


def _said(output: str) -> str:
    """The CLI's output as plain words: rich's error box and its line wrapping taken out."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", output).split())


def _truth() -> RoadGraph:
    xy = np.array(
        [[ORIGIN_M[0] + i * BLOCK_M, ORIGIN_M[1] + j * BLOCK_M] for i in range(N) for j in range(N)]
    )
    edges = [(i * N + j, i * N + j + 1) for i in range(N) for j in range(N - 1)]
    edges += [(i * N + j, (i + 1) * N + j) for i in range(N - 1) for j in range(N)]
    return RoadGraph.from_edges(xy, np.array(edges), 0.5)


def _lonlat(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lon, lat = TO_WGS84.transform(x, y)
    return np.asarray(lon), np.asarray(lat)


@pytest.fixture(scope="module")
def trips() -> list[SimTrace]:
    return simulate_graph_traces(_truth(), TraceSimConfig(trips=48, seed=3, min_trip_m=300.0))


def _upload_folder(trips: list[SimTrace], folder: Path) -> Path:
    """Each trip in one of the phone formats, in turn (GPX, NMEA, GPSLogger CSV, GeoJSON)."""
    folder.mkdir()
    writers = list(GPS_WRITERS.values())
    for i, trip in enumerate(trips):
        write, name = writers[i % len(writers)]
        (folder / f"trip{i:03d}{Path(name).suffix}").write_bytes(write(trip.track(_lonlat)))
    return folder


def _nodes_geojson(path: Path) -> Path:
    """The junctions (degree >= 3) as the admin's GeoJSON Points."""
    truth = _truth()
    degree = np.bincount(truth.edges.ravel())
    features = []
    for k in np.flatnonzero(degree >= 3):
        lon, lat = TO_WGS84.transform(*truth.xy_m[k])
        geom = {"type": "Point", "coordinates": [lon, lat]}
        features.append(
            {
                "type": "Feature",
                "geometry": geom,
                "properties": {"node_id": f"j{k}", "radius_m": 20},
            }
        )
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return path


def _lines_m(doc: dict[str, Any]) -> list[np.ndarray]:
    out = []
    for f in doc["features"]:
        c = np.asarray(f["geometry"]["coordinates"], dtype=np.float64)
        x, y = TO_UTM.transform(c[:, 0], c[:, 1])
        out.append(np.stack((x, y), axis=1))
    return out


def _shared_share(a: np.ndarray, b: np.ndarray, within_m: float) -> float:
    """Share of line a (sampled every 2 m) lying within within_m of line b."""
    la, lb = shapely.linestrings(a), shapely.linestrings(b)
    n = max(2, int(shapely.length(la) // 2))
    pts = shapely.line_interpolate_point(la, np.linspace(0, 1, n), normalized=True)
    return float(np.mean(shapely.distance(pts, lb) < within_m))


def _assert_gis_lines(doc: dict[str, Any]) -> list[np.ndarray]:
    """The GIS view: a FeatureCollection of LineStrings in lon/lat, each naming the directed
    roads it draws; returns the lines in UTM metres."""
    assert doc["type"] == "FeatureCollection"
    assert doc["features"], "the map has no line"
    for f in doc["features"]:
        assert f["geometry"]["type"] == "LineString"
        coords = np.asarray(f["geometry"]["coordinates"])
        assert coords.shape[0] >= 2 and coords.shape[1] == 2
        assert np.all(np.abs(coords[:, 0] - 24.9) < 0.2)
        assert np.all(np.abs(coords[:, 1] - 60.2) < 0.1)
        assert isinstance(f["properties"]["roads"], list)
        assert f["properties"]["two_way"] == (len(f["properties"]["roads"]) == 2)
    return _lines_m(doc)


def _drawn_twice(lines: list[np.ndarray]) -> list[tuple[int, int, float]]:
    """Pairs of lines that draw one road twice: one runs within 6 m of the other for half its
    length or more (the links of a few metres between one node's junctions are left out)."""
    out = []
    for a, b in itertools.combinations(range(len(lines)), 2):
        if min(shapely.length(shapely.linestrings(lines[k])) for k in (a, b)) < 30:
            continue
        share = max(_shared_share(lines[a], lines[b], 6.0), _shared_share(lines[b], lines[a], 6.0))
        if share >= 0.5:
            out.append((a, b, round(share, 2)))
    return out


def _score(lines: list[np.ndarray], trips: list[SimTrace]) -> tuple[float, float]:
    config = ScoreConfig(topo_seeds=200)
    cand = RoadGraph.from_lines(lines, config.snap_m)
    s = score_map(_truth(), cand, config, [t.xy_m for t in trips]).score
    return s.geo.precision, s.geo.f1


def test_builds_one_line_per_road_from_every_upload_format(
    trips: list[SimTrace], tmp_path: Path
) -> None:
    folder = _upload_folder(trips, tmp_path / "traces")
    (folder / "README.txt").write_text("phone exports of 2026-06-01\n")
    out = tmp_path / "map.geojson"
    args = ["map", "build", "--traces", str(folder), "--out", str(out), "--skip-unreadable"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "skipped README.txt" in result.output
    assert f"{len(trips)} traces" in result.output
    assert "(proposed)" in result.output
    doc = json.loads(out.read_text())
    lines = _assert_gis_lines(doc)
    assert _drawn_twice(lines) == []
    precision, _ = _score(lines, trips)
    assert precision >= 0.9, precision  # what it draws lies on the streets


@pytest.fixture(scope="module")
def given_build(
    trips: list[SimTrace], tmp_path_factory: pytest.TempPathFactory
) -> tuple[str, dict[str, Any], Path]:
    """The CLI's build from x y t trips with the junctions given: (output, GeoJSON, kept dir)."""
    tmp = tmp_path_factory.mktemp("given")
    folder = tmp / "xyt"
    folder.mkdir()
    for i, trip in enumerate(trips):
        (folder / f"trip_{i}.txt").write_bytes(xyt_bytes(trip))
    nodes = _nodes_geojson(tmp / "nodes.geojson")
    out, keep = tmp / "map.geojson", tmp / "build"
    args = ["map", "build", "--traces", str(folder), "--out", str(out), "--format", "xyt"]
    args += ["--crs", CRS, "--nodes", str(nodes), "--keep", str(keep)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    return result.output, json.loads(out.read_text()), keep


def test_given_nodes_and_projected_xyt_trips(
    trips: list[SimTrace], given_build: tuple[str, dict[str, Any], Path]
) -> None:
    output, doc, keep = given_build
    assert "(given)" in output
    lines = _assert_gis_lines(doc)
    precision, f1 = _score(lines, trips)
    # 0.85 / 0.92 measured on this fixture (builder in the tree at 05:30 UTC)
    assert precision >= 0.8 and f1 >= 0.8, (precision, f1)
    # Most driven streets are one line carrying both directed segments.
    roads = [f for f in doc["features"] if f["properties"]["roads"]]
    assert sum(f["properties"]["two_way"] for f in roads) >= 0.5 * len(roads)
    # The whole build is kept: the nets' map document beside the GIS view.
    assert {"map.json", "map.geojson", "map.png", "result.json"} <= {p.name for p in keep.iterdir()}
    assert json.loads((keep / "result.json").read_text())["node_source"] == "accepted"


def test_no_road_is_drawn_twice(given_build: tuple[str, dict[str, Any], Path]) -> None:
    """One road driven both ways is one line (issue 18 item 2): at 84ddcc0 the fixture's corner
    streets had their two directions fitted ~8 m apart and exported as two lines."""
    _, doc, _ = given_build
    assert _drawn_twice(_lines_m(doc)) == []


def test_xyt_without_a_crs_is_refused(trips: list[SimTrace], tmp_path: Path) -> None:
    folder = tmp_path / "xyt"
    folder.mkdir()
    (folder / "trip_0.txt").write_bytes(xyt_bytes(trips[0]))
    out = tmp_path / "map.geojson"
    result = runner.invoke(
        app, ["map", "build", "--traces", str(folder), "--out", str(out), "--format", "xyt"]
    )
    assert result.exit_code == 2
    assert "--crs" in _said(result.output) and "EPSG" in _said(result.output)
    result = runner.invoke(
        app,
        [
            "map",
            "build",
            "--traces",
            str(folder),
            "--out",
            str(out),
            "--format",
            "xyt",
            "--crs",
            "EPSG:4326",
        ],
    )
    assert result.exit_code == 2
    assert "not a projected CRS" in _said(result.output)
    assert not out.exists()


def test_a_file_that_is_not_gps_is_named(trips: list[SimTrace], tmp_path: Path) -> None:
    folder = _upload_folder(trips[:2], tmp_path / "traces")
    (folder / "broken.gpx").write_text("<gpx><trk><trkseg><trkpt lat='x'")
    out = tmp_path / "map.geojson"
    result = runner.invoke(app, ["map", "build", "--traces", str(folder), "--out", str(out)])
    assert result.exit_code == 2
    assert "broken.gpx" in _said(result.output)
    assert "--skip-unreadable" in _said(result.output)
    assert not out.exists()


def test_bad_inputs_are_refused(trips: list[SimTrace], tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "map.geojson"
    result = runner.invoke(app, ["map", "build", "--traces", str(empty), "--out", str(out)])
    assert result.exit_code == 2
    assert "holds no files" in _said(result.output)
    folder = _upload_folder(trips[:2], tmp_path / "traces")
    nodes = tmp_path / "nodes.geojson"
    line = {"type": "LineString", "coordinates": [[24.9, 60.2], [24.91, 60.2]]}
    nodes.write_text(
        json.dumps(
            {"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": line}]}
        )
    )
    args = ["map", "build", "--traces", str(folder), "--out", str(out), "--nodes", str(nodes)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "--nodes" in _said(result.output) and "not a Point" in _said(result.output)
    result = runner.invoke(
        app, ["map", "build", "--traces", str(folder), "--out", str(out), "--format", "kml"]
    )
    assert result.exit_code == 2
    assert "not a trace format" in _said(result.output)


def test_a_gopro_video_is_read_from_its_telemetry(tmp_path: Path) -> None:
    """MP4 is an upload format too (GPMF GPS). One walk makes no map: the build says why
    (exit 1, not a refused input) after reading the video."""
    walk = SHARED_DATA / "gopro_gpmf_walk" / "gopro_hero7_walk.mp4"
    if not walk.is_file():
        pytest.skip("../shared/data/gopro_gpmf_walk is not here")
    folder = tmp_path / "videos"
    folder.mkdir()
    (folder / "GX010001.MP4").write_bytes(walk.read_bytes())
    out = tmp_path / "map.geojson"
    result = runner.invoke(app, ["map", "build", "--traces", str(folder), "--out", str(out)])
    assert result.exit_code == 1, result.output
    said = _said(result.output)
    assert "read 1 traces" in said
    assert "no map" in said and "no nodes given and none found" in said
    assert not out.exists()


def test_keep_never_replaces_a_folder_that_is_not_a_build(
    trips: list[SimTrace], tmp_path: Path
) -> None:
    folder = _upload_folder(trips[:2], tmp_path / "traces")
    mine = tmp_path / "documents"
    mine.mkdir()
    (mine / "thesis.txt").write_text("years of work\n")
    out = tmp_path / "map.geojson"
    args = ["map", "build", "--traces", str(folder), "--out", str(out), "--keep", str(mine)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "--keep" in _said(result.output) and "not a map build" in _said(result.output)
    assert (mine / "thesis.txt").read_text() == "years of work\n"
