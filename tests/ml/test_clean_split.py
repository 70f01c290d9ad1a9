"""ml.clean.split_at_long_steps: a gap of a block between fixes is left unjoined (issue 18)."""

from __future__ import annotations

import numpy as np
import pytest

from ml.clean import split_at_long_steps
from ml.geo import LocalFrame
from ml.track import Track

FRAME = LocalFrame(41.87, -87.66)


def _track(x_m: np.ndarray, y_m: np.ndarray) -> Track:
    lat, lon = FRAME.to_wgs84(x_m, y_m)
    nan = np.full(x_m.size, np.nan)
    speed = np.arange(x_m.size, dtype=float)  # a field to check that pieces keep theirs
    return Track(1.7e9 + 3.0 * np.arange(x_m.size), lat, lon, nan, speed, nan, nan, "csv")


def test_cut_only_where_consecutive_fixes_are_far_apart() -> None:
    # Fixes 25 m apart east, then a 180 m jump north (a gap round a block), then 25 m again.
    x = np.concatenate((np.arange(0.0, 250.0, 25.0), np.full(6, 250.0)))
    y = np.concatenate((np.zeros(10), 180.0 + 25.0 * np.arange(6)))
    pieces = split_at_long_steps(_track(x, y), FRAME, 50.0)
    assert [len(p) for p in pieces] == [10, 6]
    assert pieces[1].speed_mps[0] == 10.0 and pieces[1].t_s[0] == pytest.approx(1.7e9 + 30.0)
    # A limit past the jump keeps the track whole; a limit under the ordinary step cuts it all.
    assert [len(p) for p in split_at_long_steps(_track(x, y), FRAME, 200.0)] == [16]
    assert len(split_at_long_steps(_track(x, y), FRAME, 10.0)) == 16
    with pytest.raises(ValueError):
        split_at_long_steps(_track(x, y), FRAME, 0.0)
