"""The map scorer (ml.roadmap.score): hand-made cases and agreement with ../shared/tools/mapeval."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ml.geo import LocalFrame
from ml.roadmap.export import centreline_geojson
from ml.roadmap.map import RoadMap
from ml.roadmap.mapjson import road_map_to_json
from ml.roadmap.score import (
    RoadGraph,
    ScoreConfig,
    ScoreInputError,
    driven_truth,
    match_one_to_one,
    sample_graph,
    score_map,
)
from ml.roadmap.score_io import MetricFrame, read_graph_file, read_mapconstruction, read_traces
from ml.roadmap.score_plot import plot_score
from tests.ml.roadmap import score_town as town

MAPEVAL = Path(__file__).resolve().parents[3].parent / "shared" / "tools" / "mapeval"
CONFIG = ScoreConfig()

# mapeval's figures on score_town (GEO one-to-one and TOPO pooled P / R / F1), made with
#   cd ../shared/tools/mapeval && python evaluate.py --gt tv.txt te.txt --cand mv.txt me.txt \
#       --topo-seeds 300 [--traces trips] --json r.json
# on the files score_town.write_csv / write_traces write (truth_lines, flawed_map_lines(0),
# traces(0)); used where ../shared is not there. 300 seeds: a third of the test's time.
AGREE_CONFIG = ScoreConfig(topo_seeds=300)
REFERENCE = {
    "all": {"geo": (0.9052, 0.9632, 0.9333), "topo": (0.9997, 0.8434, 0.9149)},
    "driven": {"geo": (0.3564, 1.0, 0.5255), "topo": (0.6281, 0.9997, 0.7715)},
}


def graph(lines: list[np.ndarray]) -> RoadGraph:
    return RoadGraph.from_lines(lines, CONFIG.snap_m)


TRUTH = graph(town.truth_lines())
TRUTH_M = TRUTH.length_m  # 4800 m


def test_identical_graphs_score_one() -> None:
    s = score_map(TRUTH, graph(town.truth_lines()), CONFIG).score
    assert (s.geo.precision, s.geo.recall, s.geo.f1) == (1.0, 1.0, 1.0)
    assert (s.topo.pooled.precision, s.topo.pooled.recall) == (1.0, 1.0)
    assert s.truth_samples == s.map_samples == s.geo_matched


def test_two_way_road_drawn_as_two_reverse_lines_counts_once() -> None:
    lines = town.truth_lines()
    s = score_map(TRUTH, graph(lines + [line[::-1].copy() for line in lines[:5]]), CONFIG).score
    assert s.geo.f1 == 1.0
    assert s.map_km == pytest.approx(TRUTH_M / 1000)


def test_missing_road_lowers_recall_only() -> None:
    lines = town.truth_lines()
    s = score_map(TRUTH, graph(lines[:3] + lines[4:]), CONFIG).score  # one 200 m block gone
    assert s.geo.precision > 0.99
    assert s.geo.recall == pytest.approx(1 - 200 / TRUTH_M, abs=0.01)
    assert s.topo.pooled.precision > 0.99
    assert s.topo.pooled.recall < 0.97


def test_spurious_road_lowers_precision_only() -> None:
    far = town.junction(0, 0) + np.array([-400.0, 0.0])
    stray = np.stack([far + np.array([0.0, y]) for y in np.arange(0.0, 401.0, 20.0)])
    s = score_map(TRUTH, graph([*town.truth_lines(), stray]), CONFIG).score
    assert s.geo.recall == 1.0
    assert s.geo.precision == pytest.approx(TRUTH_M / (TRUTH_M + 400.0), abs=0.01)
    assert s.topo.pooled.recall == 1.0
    # TOPO seeds start on the truth: a road no path from the town reaches is never seen.
    assert s.topo.pooled.precision == 1.0


def test_parallel_copy_halves_one_to_one_precision_not_nearest() -> None:
    lines = town.truth_lines()
    copies = [line + np.array([0.0, 6.0]) for line in lines]  # every road drawn twice, 6 m off
    s = score_map(TRUTH, graph(lines + copies), CONFIG).score
    assert s.geo.precision == pytest.approx(0.5, abs=0.02)
    assert s.geo_nearest.precision == 1.0
    assert s.geo.recall == 1.0


def test_map_farther_than_the_match_distance_scores_zero() -> None:
    rows = town.truth_lines()[:12]
    shifted = [line + np.array([0.0, 20.0]) for line in rows]
    s = score_map(graph(rows), graph(shifted), CONFIG).score
    assert s.geo.f1 == 0.0
    assert s.map_to_truth.median_m == pytest.approx(20.0, abs=0.01)


def test_samples_are_step_apart_with_one_per_junction() -> None:
    samples = sample_graph(TRUTH, CONFIG.step_m)
    # the 4 corners have degree 2: their two blocks are one 400 m chain
    assert samples.n_junctions == 12
    assert len(samples.xy_m) == 12 + 16 * (200 // 5 - 1) + 4 * (400 // 5 - 1)
    assert samples.length_m == pytest.approx(TRUTH_M)
    # along the graph, the corner junction is 400 m from the opposite corner of its block
    corner = int(np.argmin(np.hypot(*(samples.xy_m - town.junction(0, 0)).T)))
    opposite = np.hypot(*(samples.xy_m - town.junction(1, 1)).T) < 1e-6
    (reach,) = samples.within_m(np.array([corner]), 399.0)
    assert not opposite[reach].any()
    (reach,) = samples.within_m(np.array([corner]), 400.5)
    assert opposite[reach].any()


def test_matching_is_one_to_one_and_maximum() -> None:
    a = np.array([[0.0, 0.0], [10.0, 0.0]])
    b = np.array([[5.0, 0.0], [16.0, 0.0]])
    # greedy nearest would give a1 -> b0 (5 m) and leave a0 unmatched; the maximum is 2
    match = match_one_to_one(a, b, 6.5)
    assert sorted(match.tolist()) == [0, 1]
    assert match_one_to_one(a, np.array([[5.0, 0.0]]), 6.0).tolist().count(0) == 1


def test_truth_is_cut_to_the_driven_roads(tmp_path: Path) -> None:
    cut = driven_truth(TRUTH, [t[:, :2] for t in town.traces()], CONFIG)
    # rows 0 and 2 and column 1 are driven: 3 + 3 + 3 blocks; the cross streets are not
    assert cut.length_m == pytest.approx(9 * 200.0, abs=1.0)
    folder = town.write_traces(town.traces(), tmp_path / "trips")
    frame = MetricFrame(town.CRS, [])
    traces = read_traces(folder, frame)
    assert len(traces) == 3
    assert driven_truth(TRUTH, traces, CONFIG).length_m == pytest.approx(cut.length_m)


def _write_town(tmp_path: Path) -> dict[str, Path]:
    paths = {k: tmp_path / f"{k}.txt" for k in ("tv", "te", "mv", "me")}
    town.write_csv(town.truth_lines(), paths["tv"], paths["te"])
    town.write_csv(town.flawed_map_lines(0), paths["mv"], paths["me"])
    paths["trips"] = town.write_traces(town.traces(0), tmp_path / "trips")
    return paths


def _ours(paths: dict[str, Path], driven: bool) -> dict[str, tuple[float, float, float]]:
    frame = MetricFrame(town.CRS, [])
    truth = frame.graph(read_mapconstruction(paths["tv"], paths["te"], "truth"), CONFIG.snap_m)
    cand = frame.graph(read_mapconstruction(paths["mv"], paths["me"], "map"), CONFIG.snap_m)
    traces = read_traces(paths["trips"], frame) if driven else None
    s = score_map(truth, cand, AGREE_CONFIG, traces).score
    g, t = s.geo, s.topo.pooled
    return {"geo": (g.precision, g.recall, g.f1), "topo": (t.precision, t.recall, t.f1)}


def _mapeval(paths: dict[str, Path], driven: bool, tmp_path: Path) -> dict[str, tuple[float, ...]]:
    out = tmp_path / "r.json"
    cmd = [sys.executable, "evaluate.py", "--gt", str(paths["tv"]), str(paths["te"])]
    cmd += ["--cand", str(paths["mv"]), str(paths["me"]), "--json", str(out)]
    cmd += ["--topo-seeds", str(AGREE_CONFIG.topo_seeds)]
    cmd += ["--traces", str(paths["trips"])] if driven else []
    subprocess.run(cmd, cwd=MAPEVAL, check=True, capture_output=True, timeout=300)
    r = json.loads(out.read_text())
    g, t = r["geo"]["one_to_one"], r["topo"]["pooled"]
    return {k: (v["precision"], v["recall"], v["f1"]) for k, v in (("geo", g), ("topo", t))}


@pytest.mark.parametrize("driven", [False, True], ids=["all", "driven"])
def test_agrees_with_mapeval_on_the_flawed_town(tmp_path: Path, driven: bool) -> None:
    paths = _write_town(tmp_path)
    ours = _ours(paths, driven)
    if (MAPEVAL / "evaluate.py").is_file():
        reference = _mapeval(paths, driven, tmp_path)
    else:
        reference = REFERENCE["driven" if driven else "all"]
    for metric in ("geo", "topo"):
        np.testing.assert_allclose(ours[metric], reference[metric], atol=0.01, err_msg=metric)
    # and the flaws show: the missed road and the short end cost recall, the copy precision
    assert ours["geo"][1] < 0.97 or driven
    assert ours["geo"][0] < 0.95


def test_map_json_scores_as_its_geojson_export(road_map: RoadMap, tmp_path: Path) -> None:
    frame = LocalFrame(41.87, -87.65)
    geojson = tmp_path / "map.geojson"
    geojson.write_text(json.dumps(centreline_geojson(road_map, frame)))
    doc = tmp_path / "map.json"
    doc.write_text(json.dumps(road_map_to_json(road_map, frame)))
    a, b = read_graph_file([geojson], "map"), read_graph_file([doc], "map")
    metric = MetricFrame(None, [a, b])
    ga, gb = metric.graph(a, CONFIG.snap_m), metric.graph(b, CONFIG.snap_m)
    assert ga.length_m == pytest.approx(gb.length_m, rel=1e-6)
    s = score_map(ga, gb, CONFIG).score
    assert s.geo.f1 == 1.0


def test_plot_is_a_png(tmp_path: Path) -> None:
    result = score_map(TRUTH, graph(town.flawed_map_lines(0)), CONFIG)
    out = plot_score(result, tmp_path / "score.png", title="town")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_inputs_name_the_field(tmp_path: Path) -> None:
    v, e = tmp_path / "v.txt", tmp_path / "e.txt"
    v.write_text("1,0,0\n2,10,0\n")
    e.write_text("1,1,2\n2,2,3\n")
    with pytest.raises(ScoreInputError, match="vertex 3") as err:
        read_mapconstruction(v, e, "truth")
    assert err.value.field == "truth"
    g = tmp_path / "g.geojson"
    g.write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    with pytest.raises(ScoreInputError, match="no LineString"):
        read_graph_file([g], "map")
    # CSV metres name no CRS: beside a lon/lat map they cannot be placed without --crs
    e.write_text("1,1,2\n")
    g.write_text(json.dumps({"type": "LineString", "coordinates": [[-87.6, 41.8], [-87.6, 41.9]]}))
    with pytest.raises(ScoreInputError) as err:
        MetricFrame(None, [read_mapconstruction(v, e, "truth"), read_graph_file([g], "map")])
    assert err.value.field == "crs"
    with pytest.raises(ScoreInputError) as err:
        MetricFrame("EPSG:4326", [])
    assert err.value.field == "crs"


def test_config_validates_itself() -> None:
    with pytest.raises(ValueError, match="step_m"):
        ScoreConfig(step_m=0.0)
    with pytest.raises(ValueError, match="cover_frac"):
        ScoreConfig(cover_frac=1.5)
    with pytest.raises(ValueError, match="snap_m"):
        ScoreConfig(snap_m=10.0)


def test_geojson_in_a_named_crs_and_multilines_read_as_lines(tmp_path: Path) -> None:
    lines = town.truth_lines()
    doc = {
        "type": "FeatureCollection",
        "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::32616"}},
        "features": [
            {
                "type": "Feature",
                "properties": {},
                "geometry": {
                    "type": "MultiLineString",
                    "coordinates": [line.tolist() for line in lines[:12]],
                },
            },
            *(
                {"type": "Feature", "properties": {}, "geometry": {"type": "LineString",
                 "coordinates": line.tolist()}}
                for line in lines[12:]
            ),
            {"type": "Feature", "properties": {}, "geometry": {"type": "Point",
             "coordinates": [446000.0, 4634000.0]}},
        ],
    }  # fmt: skip
    path = tmp_path / "utm.geojson"
    path.write_text(json.dumps(doc))
    g = read_graph_file([path], "truth")
    assert g.crs == "EPSG:32616"
    assert len(g.lines) == 24  # the point is not a road
    frame = MetricFrame(None, [g])  # its own projected CRS: scored in it, as given
    assert frame.crs == "EPSG:32616"
    assert frame.graph(g, CONFIG.snap_m).length_m == pytest.approx(TRUTH_M)


def test_matching_is_maximum_on_two_copies_of_one_road() -> None:
    # Two samplings of the same 4 km road 0.3 m apart, each point within reach of a dozen of
    # the other's: two maps of the same roads, as bench/map_incremental.py scores them.
    x = np.arange(0.0, 4000.0, 2.5)
    a = np.stack((x, np.zeros_like(x)), axis=1)
    b = np.stack((x[::-1] + 1.1, np.full_like(x, 0.3)), axis=1)[:-7]
    got = match_one_to_one(a, b, 15.0)
    assert (got >= 0).sum() == len(b)  # every b point matched: the most any matching can
    used = got[got >= 0]
    assert len(np.unique(used)) == len(used)  # one to one
    assert np.all(np.linalg.norm(a[got >= 0] - b[used], axis=1) <= 15.0)
    none = match_one_to_one(a, b + 100.0, 15.0)
    assert (none == -1).all()
