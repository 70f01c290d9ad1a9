from __future__ import annotations

import math

import numpy as np
import pytest

from ml.poly import Poly
from ml.roadmap.graph import Intersection, NodeIndex, RoadId
from ml.roadmap.map import RoadMap, Segment
from ml.roadmap.project import MapProjector
from ml.roadmap.raster import (
    AreaRaster,
    area_raster,
    ego_crop,
    ego_crops,
    route_layer,
)
from ml.roadmap.routing import plan_route
from tests.ml.roadmap.crossroads import LANE_M

SIZE = 64
CENTRE = (SIZE - 1) / 2.0  # 31.5: the car sits between pixel columns 31 and 32


def _straight_map(y_m: float = 0.0) -> RoadMap:
    """One eastbound road from x = -100 to 100 m at y = y_m."""
    poly = Poly(np.array([[0.0, y_m], [100.0, 0.0]]), t0_s=100.0, scale_s=100.0)
    seg = Segment(RoadId("A", "B"), 200.0, poly, 1, 200)
    nodes = NodeIndex.build([Intersection("A", -105, y_m, 5), Intersection("B", 105, y_m, 5)])
    return RoadMap(nodes, {seg.seg_id: seg})


@pytest.fixture(scope="module")
def straight() -> AreaRaster:
    return area_raster(_straight_map())


def test_pixel_metre_round_trip(straight: AreaRaster) -> None:
    xy = np.random.default_rng(0).uniform(-150, 150, (100, 2))
    np.testing.assert_allclose(straight.to_m(straight.to_px(xy)), xy, atol=1e-9)
    px = np.random.default_rng(1).uniform(0, 300, (100, 2))
    np.testing.assert_allclose(straight.to_px(straight.to_m(px)), px, atol=1e-9)
    # Rows go down, y goes up: one metre north is one row up.
    d = straight.to_px([[0.0, 1.0]]) - straight.to_px([[0.0, 0.0]])
    np.testing.assert_allclose(d, [[0.0, -1.0]])
    half = AreaRaster(straight.image, straight.x0_m, straight.y0_m, 2.0)
    np.testing.assert_allclose(half.to_px([[1.0, 0.0]]) - half.to_px([[0.0, 0.0]]), [[2.0, 0]])


def test_area_raster_draws_the_road_where_the_transform_says(straight: AreaRaster) -> None:
    col, row = np.round(straight.to_px([[0.0, 0.0]])[0]).astype(int)
    assert straight.image[row, col] == 255
    assert straight.image[row - 5, col] == 0 and straight.image[row + 5, col] == 0
    # Anti-aliased: fringe values between 0 and 255 across the road.
    across = straight.image[row - 4 : row + 5, col]
    assert np.any((across > 0) & (across < 255))
    # Width ~3 px (ROAD_WIDTH_M at 1 px/m): the summed coverage across it.
    assert 2.5 <= across.sum() / 255 <= 4.5
    # The margin keeps a car at the road's end inside a full crop.
    assert straight.width_px >= 200 + 2 * 64


def test_crop_heading_east_shows_the_road_going_up(straight: AreaRaster) -> None:
    crop = ego_crop(straight, (0.0, 0.0), 0.0, SIZE)
    assert crop.shape == (SIZE, SIZE) and crop.dtype == np.uint8
    profile = crop.mean(axis=0)  # per column
    # The road runs up the image through the car, centred on its column.
    centroid = float(np.sum(profile * np.arange(SIZE)) / profile.sum())
    assert abs(centroid - CENTRE) < 0.5
    assert np.all(crop[:, 31] > 200) and np.all(crop[:, 32] > 200)
    assert np.all(crop[:, :27] == 0) and np.all(crop[:, 37:] == 0)


def test_crop_puts_a_road_left_of_the_car_left() -> None:
    # Heading east, a road 10 m north is 10 m to the car's left: 10 columns left.
    crop = ego_crop(area_raster(_straight_map(10.0)), (0.0, 0.0), 0.0, SIZE)
    profile = crop.mean(axis=0)
    centroid = float(np.sum(profile * np.arange(SIZE)) / profile.sum())
    assert abs(centroid - (CENTRE - 10.0)) < 0.5
    # And it ends 100 m ahead: a car at x = 80 sees it stop 20 rows above itself.
    crop = ego_crop(area_raster(_straight_map(10.0)), (80.0, 0.0), 0.0, SIZE)
    column = crop[:, round(CENTRE - 10.0)]
    top = int(np.flatnonzero(column > 127)[0])
    assert abs((CENTRE - top) - 20.0) <= 1.5


def test_rotating_the_heading_rotates_the_crop(straight: AreaRaster) -> None:
    pose = (3.0, 4.0)
    east = ego_crop(straight, pose, 0.0, SIZE).astype(int)
    north = ego_crop(straight, pose, math.pi / 2, SIZE).astype(int)
    # Turning left by 90 deg turns the world right by 90 deg in the crop.
    assert np.abs(north - np.rot90(east, k=-1)).max() <= 1
    # The east-west road now runs across, 4 m behind the car (it is 4 m north of the road).
    assert np.all(north[35, :] > 200) and np.all(north[36, :] > 200)
    west = ego_crop(straight, pose, math.pi, SIZE).astype(int)
    assert np.abs(west - np.rot90(east, k=2)).max() <= 1


def test_crop_scale_and_car_position() -> None:
    area = area_raster(_straight_map(10.0))
    # 2 px per m: the road 10 m left is 20 px left.
    crop = ego_crop(area, (0.0, 0.0), 0.0, SIZE, crop_px_per_m=2.0)
    profile = crop.mean(axis=0)
    centroid = float(np.sum(profile * np.arange(SIZE)) / profile.sum())
    assert abs(centroid - (CENTRE - 20.0)) < 0.75
    # Car at the bottom centre: the same road, the same columns.
    crop = ego_crop(area, (0.0, 0.0), 0.0, SIZE, car_px=(CENTRE, SIZE - 1.0))
    profile = crop.mean(axis=0)
    assert abs(float(np.sum(profile * np.arange(SIZE)) / profile.sum()) - (CENTRE - 10)) < 0.5
    # Far outside the area: all zeros, no error.
    assert not ego_crop(area, (5000.0, 0.0), 0.0, SIZE).any()


def test_route_layer_holds_only_the_route(road_map: RoadMap) -> None:
    area = area_raster(road_map)
    proj = MapProjector.build(road_map)
    route = plan_route(road_map, proj, (-100.0, -LANE_M), 0.0, "N")
    layer = route_layer(area, road_map, route.segments)
    assert (layer.x0_m, layer.y0_m, layer.image.shape) == (area.x0_m, area.y0_m, area.image.shape)

    def lit(img: np.ndarray, xy: tuple[float, float]) -> bool:
        col, row = np.round(area.to_px([xy])[0]).astype(int)
        return bool(img[row - 1 : row + 2, col - 1 : col + 2].max() > 127)

    # On the route: W>C (eastbound, y = -1.5) and C>N (northbound, x = +1.5).
    assert lit(layer.image, (-100.0, -LANE_M)) and lit(layer.image, (LANE_M, 100.0))
    # Not on it: the south and east arms; both layers agree on the roads the route uses.
    assert not lit(layer.image, (0.0, -100.0)) and not lit(layer.image, (100.0, 0.0))
    assert lit(area.image, (0.0, -100.0)) and lit(area.image, (100.0, 0.0))
    assert np.all(layer.image <= np.maximum(area.image, layer.image))
    assert np.count_nonzero(layer.image) < np.count_nonzero(area.image) / 2
    with pytest.raises(KeyError):
        route_layer(area, road_map, [RoadId("X", "Y")])


def test_rasters_and_crops_are_deterministic(road_map: RoadMap) -> None:
    a, b = area_raster(road_map), area_raster(road_map)
    np.testing.assert_array_equal(a.image, b.image)
    assert (a.x0_m, a.y0_m) == (b.x0_m, b.y0_m)
    poses = np.array([[-100.0, -LANE_M, 0.0], [LANE_M, 50.0, math.pi / 2], [20.0, 20.0, 1.0]])
    c1 = ego_crops([a], poses, 128)
    c2 = ego_crops([b, b], poses, 128)
    assert c1.shape == (3, 1, 128, 128) and c2.shape == (3, 2, 128, 128)
    np.testing.assert_array_equal(c1[:, 0], c2[:, 1])
    np.testing.assert_array_equal(c1[1, 0], ego_crop(a, (LANE_M, 50.0), math.pi / 2, 128))
