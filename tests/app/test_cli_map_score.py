"""`navloc map score`: a map's GeoJSON against a truth graph, as an admin runs it (issue 18)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from pyproj import Transformer
from typer.testing import CliRunner

from app.cli import app
from ml.roadmap.score import RoadGraph, ScoreConfig, score_map
from tests.ml.roadmap import score_town as town

runner = CliRunner()


def _geojson(lines: list[np.ndarray], path: Path) -> Path:
    """Lines in UTM 16N metres as an RFC 7946 (WGS84) FeatureCollection, like the map export."""
    to_wgs84 = Transformer.from_crs(town.CRS, "EPSG:4326", always_xy=True)
    features = []
    for line in lines:
        lon, lat = to_wgs84.transform(line[:, 0], line[:, 1])
        coords = [[round(float(a), 8), round(float(b), 8)] for a, b in zip(lon, lat, strict=True)]
        geom = {"type": "LineString", "coordinates": coords}
        features.append({"type": "Feature", "geometry": geom, "properties": {}})
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return path


def _figures(output: str) -> dict[str, tuple[float, float, float]]:
    out = {}
    for name in ("GEO", "TOPO"):
        m = re.search(rf"{name}\s+precision ([\d.]+)\s+recall ([\d.]+)\s+F1 ([\d.]+)", output)
        assert m is not None, output
        out[name] = (float(m[1]), float(m[2]), float(m[3]))
    return out


def test_scores_the_map_geojson_against_csv_truth(tmp_path: Path) -> None:
    v, e = tmp_path / "town_vertices.txt", tmp_path / "town_edges.txt"
    town.write_csv(town.truth_lines(), v, e)
    map_path = _geojson(town.flawed_map_lines(0), tmp_path / "map.geojson")
    trips = town.write_traces(town.traces(0), tmp_path / "trips")
    args = ["map", "score", "--truth", str(v), "--truth", str(e), "--map", str(map_path)]
    args += ["--crs", town.CRS, "--traces", str(trips)]
    args += ["--plot", str(tmp_path / "s.png"), "--json", str(tmp_path / "s.json")]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    shown = _figures(result.output)
    # the library's figures on the same graphs (the map went through WGS84 and back: mm)
    config = ScoreConfig()
    truth = RoadGraph.from_lines(town.truth_lines(), config.snap_m)
    cand = RoadGraph.from_lines(town.flawed_map_lines(0), config.snap_m)
    s = score_map(truth, cand, config, [t[:, :2] for t in town.traces(0)]).score
    t = s.topo.pooled
    np.testing.assert_allclose(shown["GEO"], (s.geo.precision, s.geo.recall, s.geo.f1), atol=2e-3)
    np.testing.assert_allclose(shown["TOPO"], (t.precision, t.recall, t.f1), atol=2e-3)
    doc = json.loads((tmp_path / "s.json").read_text())
    assert abs(doc["geo"]["f1"] - s.geo.f1) < 2e-3
    assert doc["truth"]["km"] == 1.8  # cut to the driven rows 0, 2 and column 1
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
    # the vertices file alone finds its edges file beside it
    alone = runner.invoke(app, ["map", "score", "--truth", str(v), *args[6:12]])
    assert alone.exit_code == 0, alone.output
    assert _figures(alone.output) == shown


def test_geojson_truth_needs_no_crs(tmp_path: Path) -> None:
    truth = _geojson(town.truth_lines(), tmp_path / "osm.geojson")
    result = runner.invoke(app, ["map", "score", "--truth", str(truth), "--map", str(truth)])
    assert result.exit_code == 0, result.output
    assert "local transverse Mercator" in result.output
    assert _figures(result.output) == {"GEO": (1.0, 1.0, 1.0), "TOPO": (1.0, 1.0, 1.0)}


def test_csv_truth_without_crs_is_refused_naming_the_option(tmp_path: Path) -> None:
    v, e = tmp_path / "v.txt", tmp_path / "e.txt"
    town.write_csv(town.truth_lines(), v, e)
    map_path = _geojson(town.flawed_map_lines(0), tmp_path / "map.geojson")
    args = ["map", "score", "--truth", str(v), "--truth", str(e), "--map", str(map_path)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "--crs" in result.output
    assert "EPSG" in result.output


def test_a_map_that_is_not_json_is_refused(tmp_path: Path) -> None:
    truth = _geojson(town.truth_lines(), tmp_path / "osm.geojson")
    bad = tmp_path / "map.geojson"
    bad.write_text("not json at all")
    result = runner.invoke(app, ["map", "score", "--truth", str(truth), "--map", str(bad)])
    assert result.exit_code == 2
    assert "--map" in result.output
    assert "not JSON" in result.output
