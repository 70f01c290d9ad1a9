"""Ours4, the road-graph particle filter, on synthetic net outputs along a route through the
junction of tests/ml/junction.py: tracking, coasting through occlusion, and recovery after the
observations led it down the wrong branch."""

from __future__ import annotations

import numpy as np

from ml.evaluate.localization import position_errors_m
from ml.postprocess_filter import FilterConfig, run_filter
from tests.ml import junction

FPS = 5.0
SPEED_MPS = 10.0


def _route(n_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    rm = junction.road_map()
    t = np.arange(0.0, n_s, 1.0 / FPS)
    xy, heading, seg = junction.along(rm, junction.TO_C, SPEED_MPS * t)
    return t, xy, heading, seg


def test_filter_tracks_a_clean_sequence_and_takes_the_right_branch() -> None:
    rm, grid = junction.road_map(), junction.grid()
    t, xy, heading, _ = _route(16.0)
    dots, halves = junction.dot_maps(grid, xy, heading)
    track = run_filter(rm, grid, t, dots, halves, junction.RADIUS_PX, FilterConfig(), seed=1)
    err = position_errors_m(track.xy_m, xy)
    assert np.median(err[5:]) < 2.0
    assert track.seg_ids[int(track.segment[-1])] == junction.BC
    assert track.informative.all()


def test_filter_coasts_through_seconds_of_occlusion() -> None:
    rm, grid = junction.road_map(), junction.grid()
    t, xy, heading, _ = _route(9.0)  # along A>B, before the junction
    dots, halves = junction.dot_maps(grid, xy, heading)
    blind = (t >= 3.0) & (t < 6.0)  # three seconds with no dot: a truck right ahead
    dots[blind] = 0.0
    halves[blind] = 0.0
    track = run_filter(rm, grid, t, dots, halves, junction.RADIUS_PX, seed=2)
    assert not track.informative[blind].any()
    err = position_errors_m(track.xy_m, xy)
    # Moving on at the speed it had learnt: metres off after 3 s blind, not tens.
    assert err[blind].max() < 10.0
    assert np.median(err[t >= 7.0]) < 2.0


def test_filter_recovers_after_a_wrong_turn() -> None:
    """The dots show the right turn for 2 s after the junction, then the true left branch."""
    rm, grid = junction.road_map(), junction.grid()
    t, xy, heading, _ = _route(20.0)
    wrong_xy, wrong_h, _ = junction.along(rm, junction.TO_D, SPEED_MPS * t)
    at_junction = 9.0  # s: 90 m along A>B
    misled = (t >= at_junction) & (t < at_junction + 2.0)
    obs_xy = np.where(misled[:, None], wrong_xy, xy)
    obs_h = np.where(misled, wrong_h, heading)
    dots, halves = junction.dot_maps(grid, obs_xy, obs_h)
    track = run_filter(rm, grid, t, dots, halves, junction.RADIUS_PX, seed=3)
    names = [track.seg_ids[int(k)] for k in track.segment]
    # It followed the observations down the wrong branch ...
    assert junction.BD in [names[i] for i in np.flatnonzero(misled)]
    # ... and is back on the true one within 3 s of the true dots returning.
    back = t >= at_junction + 2.0 + 3.0
    assert all(n == junction.BC for n in np.array(names, dtype=object)[back])
    assert np.median(position_errors_m(track.xy_m[back], xy[back])) < 3.0
