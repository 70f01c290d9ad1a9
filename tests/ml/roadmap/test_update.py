"""Incremental map builds (ml.roadmap.update through build_area_map's `previous`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ml.roadmap.build import (
    MAP_GEOJSON,
    MAP_JSON,
    AreaDrive,
    AreaMapConfig,
    AreaMapResult,
    AreaNodes,
    build_area_map,
)
from ml.roadmap.mapjson import road_map_from_json
from ml.roadmap.score import RoadGraph, ScoreConfig, score_map
from ml.roadmap.skeleton import SkeletonConfig, add_density, trace_density
from ml.roadmap.update import load_state
from tests.ml.roadmap.crossroads import drive, nodes
from tests.ml.roadmap.test_build import AREA, FRAME, _drives, _track

CONF = AreaMapConfig()


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> list[AreaDrive]:
    return _drives(tmp_path_factory.mktemp("inputs"))


def _accepted() -> AreaNodes:
    return AreaNodes(accepted=tuple(nodes()), known=tuple(nodes()), next_node_number=1)


def _proposed() -> AreaNodes:
    return AreaNodes(accepted=(), known=(), next_node_number=1)


def _lines(out: Path) -> list[np.ndarray]:
    doc = json.loads((out / MAP_GEOJSON).read_text())
    lines = []
    for f in doc["features"]:
        lon, lat = np.asarray(f["geometry"]["coordinates"], dtype=np.float64).T[:2]
        lines.append(np.stack(FRAME.to_local(lat, lon), axis=1))
    return lines


def _agreement(a: Path, b: Path) -> tuple[float, float]:
    cfg = ScoreConfig()
    s = score_map(
        RoadGraph.from_lines(_lines(a), cfg.snap_m),
        RoadGraph.from_lines(_lines(b), cfg.snap_m),
        cfg,
    ).score
    return s.geo.f1, s.topo.pooled.f1


def test_densities_of_two_sets_of_traces_add_up_to_theirs_together() -> None:
    rng = np.random.default_rng(3)
    first = [drive(r, rng, noise_m=2.0) for r in ("WCE", "NCS")]
    second = [drive(r, rng, noise_m=2.0) + np.array([300.0, 40.0]) for r in ("ECW", "SCW", "WCN")]
    config = SkeletonConfig()
    both, raster = trace_density(first + second, config)
    added, added_raster = add_density(trace_density(first, config), trace_density(second, config))
    # The same cells: the grid is the one of multiples of the cell, whatever the traces.
    assert added_raster.origin_m == raster.origin_m and added_raster.cell_m == raster.cell_m
    h, w = both.shape
    np.testing.assert_array_equal(added[:h, :w], both)
    assert added[h:].sum() == 0 and added[:, w:].sum() == 0
    with pytest.raises(ValueError, match="cells differ"):
        add_density((both, raster), trace_density(first, SkeletonConfig(cell_m=3.0)))


@pytest.mark.parametrize("node_source", ["accepted", "proposed"])
def test_an_update_with_no_new_drive_is_the_map_it_started_from(
    drives: list[AreaDrive], tmp_path: Path, node_source: str
) -> None:
    given = _accepted() if node_source == "accepted" else _proposed()
    base = build_area_map(CONF, drives, given, AREA, tmp_path / "base")
    same = build_area_map(CONF, drives, given, AREA, tmp_path / "same", previous=base)
    stats = AreaMapResult.load(same).stats
    assert stats["incremental"]["new_drives"] == 0
    assert stats["incremental"]["segments_refitted"] == 0
    a, _ = road_map_from_json(json.loads((base / MAP_JSON).read_text()))
    b, _ = road_map_from_json(json.loads((same / MAP_JSON).read_text()))
    assert sorted(map(str, a.segments)) == sorted(map(str, b.segments))
    for seg_id, seg in a.segments.items():
        np.testing.assert_allclose(b.segments[seg_id].poly.coef, seg.poly.coef, atol=1e-6)


@pytest.mark.parametrize("node_source", ["accepted", "proposed"])
def test_an_update_with_new_drives_matches_a_build_from_scratch(
    drives: list[AreaDrive], tmp_path: Path, node_source: str
) -> None:
    given = _accepted() if node_source == "accepted" else _proposed()
    old, new = drives[:-4], drives[-4:]
    base = build_area_map(CONF, old, given, AREA, tmp_path / "base")
    scratch = build_area_map(CONF, drives, given, AREA, tmp_path / "scratch")
    updated = build_area_map(CONF, drives, given, AREA, tmp_path / "updated", previous=base)
    geo_f1, topo_f1 = _agreement(scratch, updated)
    assert geo_f1 >= 0.98 and topo_f1 >= 0.95
    result = AreaMapResult.load(updated)
    incremental = result.stats["incremental"]
    assert incremental["new_drives"] == len(new)
    assert incremental["from_input_key"] == AreaMapResult.load(base).input_key
    assert result.stats["drives"] == len(drives)
    # The state now holds every drive's passes: the next update starts from all of them.
    state = load_state(updated)
    assert state is not None and set(state.drives) == {d.drive_id for d in drives}
    assert set(state.owners) == {d.drive_id for d in drives}
    # The old drives' refined labels are kept as the base build wrote them.
    before = AreaMapResult.load(base).refined
    assert before and set(before) <= set(result.refined)
    for drive_id, refined in before.items():
        assert result.refined[drive_id].path.read_bytes() == refined.path.read_bytes()
    assert result.stats["refined_labels"]["kept_from_previous"] == len(before)


def test_a_changed_or_missing_drive_or_config_builds_from_scratch(
    drives: list[AreaDrive], tmp_path: Path
) -> None:
    base = build_area_map(CONF, drives[:-1], _accepted(), AREA, tmp_path / "base")
    changed = [AreaDrive("d0", _track("WCN", 99)), *drives[1:]]  # d0 re-uploaded, other fixes
    for name, given, conf, these in (
        ("changed", _accepted(), CONF, changed),
        ("missing", _accepted(), CONF, drives[2:]),  # d0 and d1 deleted since
        ("config", _accepted(), AreaMapConfig(waypoint_split_m=90.0), drives),
        ("nodes", _proposed(), CONF, drives),  # the admin's list withdrawn
    ):
        out = build_area_map(conf, these, given, AREA, tmp_path / name, previous=base)
        assert "incremental" not in AreaMapResult.load(out).stats, name
    # And a folder without a build (or with an older build's files only) is no previous.
    out = build_area_map(CONF, drives, _accepted(), AREA, tmp_path / "x", previous=tmp_path / "y")
    assert "incremental" not in AreaMapResult.load(out).stats
