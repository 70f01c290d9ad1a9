"""NavigateDataset: map crops on a known map and pose, route-only masks, horizon drops.

The map is the hand-made one-junction map of tests/ml/junction.py (A > B east along y = 0,
at B a left turn north to C and a right turn south to D, the way back B > A 3 m north).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ml.data.navigate import (
    MAP_ALL,
    MAP_ROUTE,
    LocationEstimates,
    NavigateConfig,
    NavigateDataset,
    write_estimates,
)
from ml.data.record import DriveRecord
from ml.roadmap.raster import area_raster, ego_crop
from ml.trajectory import TRAJ_STEPS
from tests.ml.data.conftest import write_labels
from tests.ml.junction import BC, TO_C, along, road_map

CROP_PX = 128
CENTRE_PX = (CROP_PX - 1) / 2.0
SPEED_MPS = 6.0
ROWS = 30  # label rows, 1 s apart: 30 s along A > B > C at 6 m/s (the route is ~196 m)


def _px(crop: np.ndarray, forward_m: float, left_m: float) -> int:
    """The crop's value at an ego point (module docstring of ml.roadmap.raster)."""
    row, col = round(CENTRE_PX - forward_m), round(CENTRE_PX - left_m)
    return int(crop[row, col])


def test_all_roads_crop_is_centred_rotated_and_1px_per_m() -> None:
    rm = road_map()
    layer = area_raster(rm)
    # On A > B at x = -40, heading east: the road runs up the crop's centre column, the
    # junction is 30 m ahead, C is to the left (north) and D to the right (south).
    crop = ego_crop(layer, (-40.0, 0.0), 0.0, CROP_PX)
    assert _px(crop, 0.0, 0.0) > 200
    assert _px(crop, 20.0, 0.0) > 200
    assert _px(crop, -20.0, 0.0) > 200  # A > B behind the car too
    assert _px(crop, 40.0, 30.0) > 200  # B > C: x = 0, y = 30
    assert _px(crop, 40.0, -30.0) > 200  # B > D: x = 0, y = -30
    assert _px(crop, 20.0, 20.0) == 0  # a block's inside: no road
    assert _px(crop, 20.0, -20.0) == 0
    # The same place seen heading north (pi / 2): the east road now runs to the crop's right.
    rotated = ego_crop(layer, (-40.0, 0.0), np.pi / 2, CROP_PX)
    assert _px(rotated, 0.0, -20.0) > 200
    assert _px(rotated, 0.0, 20.0) > 200  # back towards A, now on the left
    assert _px(rotated, 20.0, 0.0) == 0  # ahead (north) of the car: a block
    # 1 px = 1 m: the road's pixels across it are about its 3 m width.
    across = crop[round(CENTRE_PX - 20.0), :]
    bright = np.flatnonzero(across > 127)
    # A > B and, 3 m to its left, B > A: two 3 m lines that touch, about 6 px together.
    assert 5 <= bright.size <= 8
    assert set(bright) <= set(range(round(CENTRE_PX) - 5, round(CENTRE_PX) + 3))


def _drive(tmp_path: Path, frames_dir: Path) -> DriveRecord:
    """Labels of a drive along A > B > C at 6 m/s, one row a second, with true futures."""
    rm = road_map()
    labels_path = write_labels(tmp_path / "labels.npz", ROWS)
    with np.load(labels_path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    t = np.arange(ROWS, dtype=np.float64)
    xy, heading, _ = along(rm, TO_C, SPEED_MPS * t)
    arrays["t_s"] = 1_700_000_000.0 + t
    arrays["x_m"], arrays["y_m"], arrays["heading_rad"] = xy[:, 0], xy[:, 1], heading
    future = np.zeros((ROWS, TRAJ_STEPS, 2))
    valid = t + TRAJ_STEPS <= t[-1]
    for i in np.flatnonzero(valid):
        ahead = xy[i + 1 : i + 1 + TRAJ_STEPS] - xy[i]
        c, s = np.cos(heading[i]), np.sin(heading[i])
        future[i, :, 0] = c * ahead[:, 0] + s * ahead[:, 1]
        future[i, :, 1] = -s * ahead[:, 0] + c * ahead[:, 1]
    arrays["future_xy_m"], arrays["future_valid"] = future, valid
    np.savez(labels_path, **arrays)
    return DriveRecord("d1", frames_dir, labels_path, 1, "train", "key")


def test_route_only_crop_shows_the_rest_of_the_drive(tmp_path: Path, frames_dir: Path) -> None:
    record = _drive(tmp_path, frames_dir)
    ds = NavigateDataset([record], road_map(), NavigateConfig(crop_px=CROP_PX))
    # 30 rows 1 s apart: the last 7 have no full 7 s future and are dropped, and counted.
    assert len(ds) == ROWS - TRAJ_STEPS
    assert ds.stats.examples == ROWS - TRAJ_STEPS
    assert ds.stats.dropped_horizon == TRAJ_STEPS
    assert ds.drives[0].matched.route == TO_C
    # Row 10: 60 m along A > B (x = -40), the junction 30 m ahead; the drive turned left.
    crops = ds.map_crops(10)
    assert crops.shape == (2, CROP_PX, CROP_PX)
    everything, route = crops[MAP_ALL], crops[MAP_ROUTE]
    assert _px(everything, 20.0, 0.0) > 200 and _px(route, 20.0, 0.0) > 200
    assert _px(everything, 40.0, 30.0) > 200 and _px(route, 40.0, 30.0) > 200  # B > C
    assert _px(everything, 40.0, -30.0) > 200  # B > D: a road, not the route
    assert _px(route, 40.0, -30.0) == 0
    assert _px(everything, 20.0, 3.0) > 200  # B > A, the other direction: not the route
    assert _px(route, 20.0, 4.0) == 0
    # The route crop is a subset of the all-roads crop.
    assert not np.any((route > 127) & (everything == 0))
    # Row 20: 120 m along, on B > C at (0, 24.3) heading north; A > B is behind the route now
    # (y = 0, 24 m behind the car, 30 m west = to its left).
    on_bc = ds.map_crops(20)
    assert ds.drives[0].matched.route[int(ds.drives[0].matched.route_index[20])] == BC
    assert _px(on_bc[MAP_ROUTE], 10.0, 0.0) > 200
    assert _px(on_bc[MAP_ALL], -24.3, 30.0) > 200
    assert _px(on_bc[MAP_ROUTE], -24.3, 30.0) == 0
    # Targets: the true future in the ego frame, 6 m a second straight ahead on A > B.
    np.testing.assert_allclose(ds.targets()[0][:3], [[6.0, 0.0], [12.0, 0.0], [18.0, 0.0]])


def test_predicted_location_centres_the_crop_on_the_estimate(
    tmp_path: Path, frames_dir: Path
) -> None:
    record = _drive(tmp_path, frames_dir)
    labels = record.labels()
    n = labels["t_s"].shape[0]
    # The localizer places the car 10 m further east than it is, and misses frame 3.
    valid = np.ones(n, dtype=bool)
    valid[3] = False
    est = LocationEstimates(
        labels["x_m"].astype(np.float64) + 10.0,
        labels["y_m"].astype(np.float64),
        labels["heading_rad"].astype(np.float64),
        valid,
    )
    folder = tmp_path / "estimates"
    write_estimates(folder, "d1", est)
    config = NavigateConfig(crop_px=CROP_PX, location="predicted", predictions=str(folder))
    ds = NavigateDataset([record], road_map(), config)
    assert ds.stats.dropped_no_estimate == 1
    assert len(ds) == ROWS - TRAJ_STEPS - 1
    true_ds = NavigateDataset([record], road_map(), NavigateConfig(crop_px=CROP_PX))
    # Row 5 (30 m along A > B, x = -70): the estimate is 10 m on, so the junction's turns
    # come 10 m nearer in the crop; targets stay the true ones.
    shifted, true_crop = ds.map_crops(4)[MAP_ALL], true_ds.map_crops(5)[MAP_ALL]
    np.testing.assert_array_equal(shifted[10:], true_crop[:-10])
    np.testing.assert_allclose(ds.targets()[4], true_ds.targets()[5])


def test_config_validates_itself() -> None:
    with pytest.raises(ValueError, match="location"):
        NavigateConfig(location="guessed")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="frame_stride"):
        NavigateConfig(frame_stride=0)
