"""The map diagnosis (ml.roadmap.diagnose) on the flawed grid town: each planted flaw is found."""

from __future__ import annotations

import numpy as np
import pytest

from ml.roadmap.diagnose import DiagnoseConfig, Diagnosis, diagnose, failure_table
from ml.roadmap.score import RoadGraph, ScoreConfig, score_map
from tests.ml.roadmap import score_town as town

CONFIG = ScoreConfig()


def run(map_lines: list[np.ndarray], truth_lines: list[np.ndarray] | None = None) -> Diagnosis:
    truth = RoadGraph.from_lines(truth_lines or town.truth_lines(), CONFIG.snap_m)
    cand = RoadGraph.from_lines(map_lines, CONFIG.snap_m)
    return diagnose(score_map(truth, cand, CONFIG), CONFIG.step_m, CONFIG.geo_match_m)


def test_the_planted_flaws_are_found() -> None:
    d = run(town.flawed_map_lines(0))
    missed = d.get("truth", "missed")
    assert len(missed.length_m) == 1  # the one block left out, less its ends at junctions
    assert 150.0 <= missed.length_m[0] <= 200.0
    spurious = d.get("map", "spurious")
    assert len(spurious.length_m) == 1
    assert spurious.length_m[0] == pytest.approx(300.0, abs=10.0)
    twice = d.get("map", "twice")
    assert twice.length_m.max() == pytest.approx(180.0, abs=30.0)  # the copy 7 m off
    assert d.junctions["branch_missing"] == 2  # the missed block's two ends
    assert d.junctions["broken"] == 1  # the block that stops 25 m short
    assert sum(d.junctions.values()) == 12
    assert d.short_dead_ends == 1  # that block's end; the copy's ends are counted as twice
    table = failure_table(d)
    assert "| roads missed | truth | 1 |" in table


def test_a_perfect_map_has_no_failures() -> None:
    d = run(town.truth_lines())
    for p in d.pieces:
        if p.kind != "matched":
            assert len(p.length_m) == 0, p
    assert d.junctions["ok"] == 12
    assert d.short_dead_ends == 0


def test_a_road_drawn_off_to_the_side_is_misplaced_not_missed() -> None:
    rows = town.truth_lines()[:3]  # one straight 600 m road
    d = run([line + np.array([0.0, 25.0]) for line in rows], rows)
    assert d.get("truth", "misplaced").length_m.sum() > 500.0
    assert d.get("map", "misplaced").length_m.sum() > 500.0
    assert d.get("truth", "missed").length_m.sum() < 50.0


def test_config_validates_itself() -> None:
    with pytest.raises(ValueError, match="bins_m"):
        DiagnoseConfig(bins_m=(100.0, 25.0))
    with pytest.raises(ValueError, match="join_slack"):
        DiagnoseConfig(join_slack=0.5)


def test_one_line_for_a_divided_road_is_told_apart_from_a_miss() -> None:
    road = town.truth_lines()[:3]  # one straight 600 m road ...
    carriageways = [line + np.array([0.0, dy]) for line in road for dy in (-4.0, 4.0)]
    d = run(road, carriageways)  # ... drawn once, against a truth of two lines 8 m apart
    one_for_two = d.get("truth", "one_for_two").length_m.sum()
    assert one_for_two == pytest.approx(600.0, abs=40.0)
    assert d.get("truth", "missed").length_m.sum() < 30.0
