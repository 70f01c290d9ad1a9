"""Map rasters at 1 px = 1 m: the area image and the navigation net's ego-centred crops.

Paper § Learning to Navigate: the navigation net takes "two binary images of the analytical
road map", all roads around the location and only the route's segments, where "the width of a
pixel in the map images represents 1m" and the map is "centered at the predicted vehicle
location". § Learning to Localize draws its dot on an image of the whole area.

Both come from one pre-rendered area layer per content (all roads; a route), drawn once with
anti-aliased polylines; a crop is then one ``cv2.warpAffine`` (tens of microseconds for
128 x 128) instead of drawing the segments again per frame.

Area pixel <-> metre transform (``AreaRaster``), OpenCV's convention that integer pixel
coordinates are pixel centres: with k = px_per_m and (x0_m, y0_m) the local-frame point at the
centre of the top-left pixel,

    col = (x_m - x0_m) * k          x_m = x0_m + col / k
    row = (y0_m - y_m) * k          y_m = y0_m - row / k

The y axis flips: image rows go down (south), local y goes north. ``to_px`` returns
(col, row) as floats; round them for an index (``image[row, col]``).

Ego crops (``ego_crop``): size_px x size_px, heading pointing up (row decreasing), the car's
left to the image's left; the car at the image centre ((size_px - 1) / 2 in both axes, the
paper's "centered") unless ``car_px`` says otherwise. In crop pixels (u col, v row) around the
car (cu, cv) with crop scale k_c: forward_m = (cv - v) / k_c, left_m = (cu - u) / k_c.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from ml.roadmap.graph import SegmentId
from ml.roadmap.map import RoadMap

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]

ROAD_WIDTH_M = 3.0  # a lane: the two directions of a road, 3 m apart, touch but stay visible
MARGIN_M = 64.0  # half a 128 px crop: a car at the map's edge still sees a full crop
MAX_AREA_PX = 400_000_000  # 20 km x 20 km at 1 px/m; beyond, it is not one area
_SHIFT = 4  # cv2 fixed-point bits: polyline vertices at 1/16 px, not rounded to whole pixels


@dataclass(frozen=True, eq=False)
class AreaRaster:
    """A uint8 (H, W) layer of the area with its pixel <-> metre transform (module docstring).

    x0_m, y0_m: local-frame metres at the centre of pixel (row 0, col 0); px_per_m: scale.
    """

    image: U8Array
    x0_m: float
    y0_m: float
    px_per_m: float

    def __post_init__(self) -> None:
        if self.image.ndim != 2 or self.image.dtype != np.uint8:
            raise ValueError("AreaRaster.image must be a uint8 (H, W) array")
        if not (math.isfinite(self.px_per_m) and self.px_per_m > 0):
            raise ValueError("AreaRaster.px_per_m must be > 0")

    @property
    def height_px(self) -> int:
        return int(self.image.shape[0])

    @property
    def width_px(self) -> int:
        return int(self.image.shape[1])

    def to_px(self, xy_m: npt.ArrayLike) -> FloatArray:
        """(..., 2) local-frame metres (x east, y north) -> (..., 2) pixels (col, row)."""
        p = np.asarray(xy_m, dtype=np.float64)
        col = (p[..., 0] - self.x0_m) * self.px_per_m
        row = (self.y0_m - p[..., 1]) * self.px_per_m
        return np.stack((col, row), axis=-1)

    def to_m(self, px: npt.ArrayLike) -> FloatArray:
        """(..., 2) pixels (col, row) -> (..., 2) local-frame metres (x east, y north)."""
        p = np.asarray(px, dtype=np.float64)
        x = self.x0_m + p[..., 0] / self.px_per_m
        y = self.y0_m - p[..., 1] / self.px_per_m
        return np.stack((x, y), axis=-1)

    def like(self, image: U8Array) -> AreaRaster:
        """Another layer on the same grid (e.g. the route's)."""
        if image.shape != self.image.shape:
            raise ValueError(f"layer shape {image.shape} != area shape {self.image.shape}")
        return AreaRaster(image, self.x0_m, self.y0_m, self.px_per_m)


def _grid(road_map: RoadMap, px_per_m: float, margin_m: float) -> tuple[float, float, int, int]:
    """(x0_m, y0_m, width_px, height_px) covering every sample and node disc plus margin_m."""
    pts = [road_map.samples(s)[1] for s in road_map.segments]
    c, r = road_map.nodes.centres_m, road_map.nodes.radii_m[:, None]
    xy = np.concatenate([*pts, c - r, c + r])
    lo, hi = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    # Whole metres for the origin: the same map always gets the same grid, and two maps of
    # one area built from different drives get grids that differ by whole pixels.
    x0, y1 = math.floor(lo[0]), math.ceil(hi[1])
    width = math.ceil((hi[0] - x0) * px_per_m) + 1
    height = math.ceil((y1 - lo[1]) * px_per_m) + 1
    if width * height > MAX_AREA_PX:
        raise ValueError(
            f"area raster {width} x {height} px is too large; lower px_per_m ({px_per_m})"
        )
    return float(x0), float(y1), width, height


def _cv2_thickness(width_px: float) -> int:
    """cv2 thickness for a line about width_px wide.

    OpenCV draws a thick line (thickness t > 1) 2 * (t // 2) + 1 px wide, plus about half a
    pixel of anti-aliased fringe: t = 2 gives 3 px, t = 3 and t = 4 both 5 px. So the width is
    the nearest odd pixel count and t the smallest thickness that draws it.
    """
    odd = 2 * max(round((width_px - 1.0) / 2.0), 0) + 1
    return 1 if odd == 1 else odd - 1


def draw_segments(
    area: AreaRaster,
    road_map: RoadMap,
    seg_ids: Iterable[SegmentId],
    road_width_m: float = ROAD_WIDTH_M,
) -> AreaRaster:
    """A new layer on area's grid with seg_ids drawn (255, anti-aliased) on black."""
    image = np.zeros_like(area.image)
    thickness = _cv2_thickness(road_width_m * area.px_per_m)
    lines = []
    for seg_id in seg_ids:
        _, xy = road_map.samples(seg_id)
        lines.append(np.round(area.to_px(xy) * (1 << _SHIFT)).astype(np.int32))
    if lines:
        cv2.polylines(image, lines, False, 255, thickness, cv2.LINE_AA, _SHIFT)
    return area.like(image)


def area_raster(
    road_map: RoadMap,
    px_per_m: float = 1.0,
    margin_m: float = MARGIN_M,
    road_width_m: float = ROAD_WIDTH_M,
) -> AreaRaster:
    """The whole area with every segment (roads and turns) drawn: the all-roads layer."""
    x0, y0, width, height = _grid(road_map, px_per_m, margin_m)
    blank = AreaRaster(np.zeros((height, width), dtype=np.uint8), x0, y0, px_per_m)
    return draw_segments(blank, road_map, sorted(road_map.segments, key=str), road_width_m)


def route_layer(
    area: AreaRaster,
    road_map: RoadMap,
    route_segments: Sequence[SegmentId],
    road_width_m: float = ROAD_WIDTH_M,
) -> AreaRaster:
    """Only the route's segments (ml.roadmap.routing.Route.segments), on area's grid.

    Whole segments, the first one included: the paper's second map "only shows the road
    segments that are part of the vehicle's route".
    """
    missing = [s for s in route_segments if s not in road_map.segments]
    if missing:
        raise KeyError(f"route segments not in the map: {[str(s) for s in missing]}")
    return draw_segments(area, road_map, route_segments, road_width_m)


def crop_matrix(
    area: AreaRaster,
    pose_xy_m: tuple[float, float],
    heading_rad: float,
    size_px: int,
    crop_px_per_m: float | None = None,
    car_px: tuple[float, float] | None = None,
) -> FloatArray:
    """2 x 3 affine taking crop pixels (u, v) to area pixels (col, row), for WARP_INVERSE_MAP.

    Derivation: crop (u, v) -> ego (forward, left) -> local (x, y) via the pose -> area px.
    """
    k_area = area.px_per_m
    k_crop = crop_px_per_m or k_area
    cu, cv = car_px if car_px is not None else ((size_px - 1) / 2.0, (size_px - 1) / 2.0)
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    r = k_area / k_crop
    x, y = pose_xy_m
    return np.array(
        [
            [r * s, -r * c, r * (c * cv - s * cu) + k_area * (x - area.x0_m)],
            [r * c, r * s, -r * (s * cv + c * cu) + k_area * (area.y0_m - y)],
        ],
        dtype=np.float64,
    )


def ego_crop(
    layer: AreaRaster,
    pose_xy_m: tuple[float, float],
    heading_rad: float,
    size_px: int = 128,
    crop_px_per_m: float | None = None,
    car_px: tuple[float, float] | None = None,
) -> U8Array:
    """(size_px, size_px) uint8 crop of layer around the pose, heading up (module docstring).

    crop_px_per_m defaults to the layer's scale (1 px = 1 m); outside the area reads 0.
    """
    if size_px < 1:
        raise ValueError("size_px must be >= 1")
    m = crop_matrix(layer, pose_xy_m, heading_rad, size_px, crop_px_per_m, car_px)
    out = cv2.warpAffine(
        layer.image,
        m,
        (size_px, size_px),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return np.asarray(out, dtype=np.uint8)


def ego_crops(
    layers: Sequence[AreaRaster],
    poses: npt.ArrayLike,
    size_px: int = 128,
    crop_px_per_m: float | None = None,
    car_px: tuple[float, float] | None = None,
) -> U8Array:
    """Poses (N, 3) rows (x_m, y_m, heading_rad) -> crops (N, len(layers), size_px, size_px).

    E.g. layers = (all roads, route): the navigation net's two map channels per frame.
    """
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    out = np.empty((p.shape[0], len(layers), size_px, size_px), dtype=np.uint8)
    for i, (x, y, h) in enumerate(p):
        for j, layer in enumerate(layers):
            out[i, j] = ego_crop(layer, (x, y), h, size_px, crop_px_per_m, car_px)
    return out
