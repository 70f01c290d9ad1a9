"""NavigateDataset: the navigation nets' examples (paper § Learning to Navigate; issue 16 item 1).

One example per labelled frame whose 7 s horizon lies inside the drive:

    rgb   (3, H, W) uint8       the current frame
    gray  (3, H', W') uint8     three gray frames of the last 2 s, oldest last
    maps  (2, S, S) uint8       1 px = 1 m crops centred on the car, heading up: all roads
                                (MAP_ALL) and the route only (MAP_ROUTE)
    traj  (7, 2) float32        the future points at t + 1 ... 7 s, ego frame (x fwd, y left)

as numpy arrays (torch's default collate makes tensors of them), so a DataLoader worker
copies bytes and runs two cv2.warpAffine per example, nothing more.

The route is the one the drive actually took next, up to its last segment (its destination):
the drive's label positions are map-matched onto segments once per drive (MapProjector, with
the heading so the two directions of a road stay apart), short flickers at segment joins are
dropped, gaps are bridged on the routing graph, and a frame's route is the sequence from its
own segment on. Each distinct rest-of-route is drawn once per drive on a small grid around
the frames that use it (route_layer of ml/roadmap/raster.py), so no frame draws anything.

The crop centre is the labelled pose ("true" location) or a localizer's estimate of that frame
("predicted" location, `NavigateConfig.location`): estimates are read from
`<predictions>/<drive_id>.npz` with per-frame arrays (one row per label row) x_m, y_m,
heading_rad (radians CCW from +x, the labels' local frame) and valid (bool); ESTIMATE_KEYS.
The targets are always in the true ego frame: the camera's, which is what the net sees.

Left out and counted (`NavigateStats`): frames whose horizon runs past the drive's end
(`dropped_horizon`), frames without a valid state or future for any other reason
(`dropped_invalid`), and in the predicted setting frames without a valid estimate
(`dropped_no_estimate`).

The map modules (cv2, scipy) are imported where used, so importing `ml.data` stays light.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
import numpy.typing as npt

from ml.data.frames import FrameStore
from ml.data.record import DriveRecord
from ml.trajectory import TRAJ_STEP_S, TRAJ_STEPS

if TYPE_CHECKING:
    from ml.roadmap.graph import SegmentId
    from ml.roadmap.map import RoadMap
    from ml.roadmap.project import MapProjector
    from ml.roadmap.raster import AreaRaster

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
U8Array = npt.NDArray[np.uint8]

Location = Literal["true", "predicted"]
LOCATIONS: Final = ("true", "predicted")
ESTIMATE_KEYS: Final = ("x_m", "y_m", "heading_rad", "valid")
MAP_ALL: Final = 0
MAP_ROUTE: Final = 1
Example = tuple[U8Array, U8Array, U8Array, npt.NDArray[np.float32]]


@dataclass(frozen=True)
class NavigateConfig:
    crop_px: int = 128  # S: the crop's side; 1 px = 1 m, the car at its centre
    location: Location = "true"
    predictions: str = ""  # folder of <drive_id>.npz estimates, for location == "predicted"
    rgb_size_px: tuple[int, int] | None = None  # (W, H) stored size; None: the first stored
    road_width_m: float = 3.0
    min_run_frames: int = 3  # a segment matched for fewer consecutive frames is a flicker
    # Keep every k-th usable frame: at 5 frames/s neighbours are near duplicates, so a bench
    # or a quick run sees the same variety from fewer examples (not counted as dropped).
    frame_stride: int = 1

    def __post_init__(self) -> None:
        if self.location not in LOCATIONS:
            raise ValueError(f"location: expected one of {LOCATIONS}, got {self.location!r}")
        if self.crop_px < 8:
            raise ValueError("crop_px must be >= 8")
        if self.road_width_m <= 0 or self.min_run_frames < 1:
            raise ValueError("road_width_m must be > 0 and min_run_frames >= 1")
        if self.frame_stride < 1:
            raise ValueError("frame_stride must be >= 1")


@dataclass(frozen=True)
class NavigateStats:
    examples: int = 0
    dropped_horizon: int = 0
    dropped_invalid: int = 0
    dropped_no_estimate: int = 0

    def __add__(self, other: NavigateStats) -> NavigateStats:
        return NavigateStats(
            self.examples + other.examples,
            self.dropped_horizon + other.dropped_horizon,
            self.dropped_invalid + other.dropped_invalid,
            self.dropped_no_estimate + other.dropped_no_estimate,
        )


@dataclass(frozen=True, eq=False)
class LocationEstimates:
    """A localizer's per-frame poses of one drive (one row per label row)."""

    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray
    valid: BoolArray

    def __post_init__(self) -> None:
        n = self.x_m.shape[0]
        if any(a.shape != (n,) for a in (self.x_m, self.y_m, self.heading_rad, self.valid)):
            raise ValueError("estimates: x_m, y_m, heading_rad, valid must all be (N,)")


def read_estimates(folder: Path, drive_id: str) -> LocationEstimates:
    path = Path(folder) / f"{drive_id}.npz"
    with np.load(path) as npz:
        missing = [k for k in ESTIMATE_KEYS if k not in npz.files]
        if missing:
            raise ValueError(f"{path}: estimates lack {missing}")
        x, y, h = (np.asarray(npz[k], dtype=np.float64) for k in ESTIMATE_KEYS[:3])
        valid = np.asarray(npz["valid"], dtype=bool) & np.isfinite(x + y + h)
    return LocationEstimates(x, y, h, valid)


def write_estimates(folder: Path, drive_id: str, estimates: LocationEstimates) -> Path:
    """The file read_estimates reads (written by the localization bench, and by tests)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{drive_id}.npz"
    tmp = folder / f".{drive_id}.tmp.npz"
    np.savez(
        tmp,
        x_m=estimates.x_m,
        y_m=estimates.y_m,
        heading_rad=estimates.heading_rad,
        valid=estimates.valid,
    )
    tmp.replace(path)
    return path


# --------------------------------------------------------------------------- map matching


@dataclass(frozen=True, eq=False)
class MatchedRoute:
    """A drive's route and each frame's place on it.

    route: the segments the drive took, in order; route_index (N,): the frame's segment in
    route; arc_m (N,): the frame's arc length on that segment.
    """

    route: tuple[SegmentId, ...]
    route_index: IntArray
    arc_m: FloatArray


def _runs(seg: IntArray) -> list[tuple[int, int, int]]:
    """(segment, start, stop) runs of equal values, -1 (unmatched) runs left out."""
    out = []
    start = 0
    for i in range(1, seg.size + 1):
        if i == seg.size or seg[i] != seg[start]:
            if seg[start] >= 0:
                out.append((int(seg[start]), start, i))
            start = i
    return out


def match_route(
    road_map: RoadMap,
    projector: MapProjector,
    xy_m: FloatArray,
    heading_rad: FloatArray,
    valid: BoolArray,
    min_run_frames: int = 3,
) -> MatchedRoute:
    """Map-match a drive's poses (N, 2), (N,), (N,) into its route (see the module doc)."""
    import networkx as nx

    from ml.roadmap.map import successors
    from ml.roadmap.routing import routing_graph

    n = xy_m.shape[0]
    seg = np.full(n, -1, dtype=np.int64)
    arc = np.full(n, np.nan)
    if valid.any():
        proj = projector.project(xy_m[valid], heading_rad[valid])
        seg[valid] = proj.segment
        arc[valid] = proj.arc_m
    runs = [r for r in _runs(seg) if r[2] - r[1] >= min_run_frames] or _runs(seg)
    if not runs:
        raise ValueError("no frame of the drive matches the map")
    graph = routing_graph(road_map)
    route: list[SegmentId] = []
    run_index: list[int] = []  # per kept run: its index in route
    for k, _, _ in runs:
        seg_id = projector.seg_ids[k]
        if route and seg_id == route[-1]:
            run_index.append(len(route) - 1)
            continue
        if route and seg_id not in successors(route[-1], road_map.segments):
            try:
                bridge = nx.shortest_path(graph, route[-1], seg_id, weight="weight")[1:-1]
            except nx.NetworkXNoPath:
                bridge = []  # a jump the graph cannot explain: keep both ends as matched
            route.extend(bridge)
        route.append(seg_id)
        run_index.append(len(route) - 1)
    route_index = np.empty(n, dtype=np.int64)
    out_arc = np.empty(n)
    # Frames before the first kept run belong to it, at its start; a frame in a dropped
    # flicker or off the map belongs to the run before it, at that segment's end (flickers
    # sit at the joins).
    route_index[: runs[0][1]] = run_index[0]
    out_arc[: runs[0][1]] = 0.0
    for r, ((k, start, stop), ri) in enumerate(zip(runs, run_index, strict=True)):
        seg_len = road_map.segments[projector.seg_ids[k]].length_m
        route_index[start:stop] = ri
        out_arc[start:stop] = np.clip(np.nan_to_num(arc[start:stop]), 0.0, seg_len)
        gap_end = runs[r + 1][1] if r + 1 < len(runs) else n
        route_index[stop:gap_end] = ri
        out_arc[stop:gap_end] = seg_len
    return MatchedRoute(tuple(route), route_index, out_arc)


# --------------------------------------------------------------------------- the dataset


@dataclass(eq=False)
class _Drive:
    record: DriveRecord
    frames: IntArray  # (n,) label/frame rows of the examples
    centre: FloatArray  # (n, 3) crop centre x_m, y_m, heading_rad
    pose: FloatArray  # (n, 3) labelled pose
    speed_mps: FloatArray  # (n,)
    traj_m: npt.NDArray[np.float32]  # (n, 7, 2)
    matched: MatchedRoute  # over all label rows
    layers: dict[int, AreaRaster]  # route index -> the rest of the route from there
    stats: NavigateStats
    store: FrameStore | None = field(default=None, repr=False)


def _drop_counts(labels: Mapping[str, npt.NDArray[Any]]) -> tuple[BoolArray, int, int]:
    """(usable (N,), dropped_horizon, dropped_invalid)."""
    t = np.asarray(labels["t_s"], dtype=np.float64)
    state = np.asarray(labels["state_valid"], dtype=bool)
    future = np.asarray(labels["future_valid"], dtype=bool)
    usable = state & future
    t_end = t[state].max() if state.any() else -math.inf
    horizon = TRAJ_STEPS * TRAJ_STEP_S
    past_end = state & ~future & (t + horizon > t_end)
    return usable, int(past_end.sum()), int((~usable).sum() - past_end.sum())


def _local_grid(centres: FloatArray, half_m: float, px_per_m: float) -> AreaRaster:
    from ml.roadmap.raster import AreaRaster

    lo = centres[:, :2].min(axis=0) - half_m
    hi = centres[:, :2].max(axis=0) + half_m
    x0, y0 = math.floor(lo[0]), math.ceil(hi[1])
    width = math.ceil((hi[0] - x0) * px_per_m) + 1
    height = math.ceil((y0 - lo[1]) * px_per_m) + 1
    return AreaRaster(np.zeros((height, width), dtype=np.uint8), float(x0), float(y0), px_per_m)


class NavigateDataset:
    """Examples of `records` on `road_map` (module docstring); index -> Example."""

    def __init__(
        self,
        records: Sequence[DriveRecord],
        road_map: RoadMap,
        config: NavigateConfig | None = None,
        estimates: Mapping[str, LocationEstimates] | None = None,
    ) -> None:
        from ml.roadmap.project import MapProjector
        from ml.roadmap.raster import area_raster

        self.config = config or NavigateConfig()
        self.road_map = road_map
        projector = MapProjector.build(road_map)
        self.all_roads = area_raster(road_map, road_width_m=self.config.road_width_m)
        self.drives = [self._prepare(r, projector, estimates) for r in records]
        sizes = [d.frames.size for d in self.drives]
        self._drive_of = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
        self._local = np.concatenate(
            [np.arange(s, dtype=np.int64) for s in sizes] or [np.empty(0, dtype=np.int64)]
        )
        self.stats = sum((d.stats for d in self.drives), NavigateStats())

    def _estimates(
        self, record: DriveRecord, given: Mapping[str, LocationEstimates] | None
    ) -> LocationEstimates:
        if given is not None and record.drive_id in given:
            return given[record.drive_id]
        if not self.config.predictions:
            raise ValueError(f"location 'predicted' needs estimates for {record.drive_id}")
        return read_estimates(Path(self.config.predictions), record.drive_id)

    def _prepare(
        self,
        record: DriveRecord,
        projector: MapProjector,
        estimates: Mapping[str, LocationEstimates] | None,
    ) -> _Drive:
        from ml.roadmap.raster import route_layer

        labels = record.labels()
        n = labels["t_s"].shape[0]
        usable, horizon, invalid = _drop_counts(labels)
        pose = np.stack(
            [np.asarray(labels[k], dtype=np.float64) for k in ("x_m", "y_m", "heading_rad")], 1
        )
        state = np.asarray(labels["state_valid"], dtype=bool)
        matched = match_route(
            self.road_map, projector, pose[:, :2], pose[:, 2], state, self.config.min_run_frames
        )
        centre = pose
        no_estimate = 0
        if self.config.location == "predicted":
            est = self._estimates(record, estimates)
            if est.x_m.shape[0] != n:
                raise ValueError(f"{record.drive_id}: {est.x_m.shape[0]} estimates, {n} labels")
            centre = np.stack((est.x_m, est.y_m, est.heading_rad), axis=1)
            no_estimate = int((usable & ~est.valid).sum())
            usable = usable & est.valid
        rows = np.flatnonzero(usable)[:: self.config.frame_stride]
        # Half the crop's diagonal: a crop at any heading stays inside its route layer.
        half_m = self.config.crop_px * math.sqrt(0.5) / self.all_roads.px_per_m + 2.0
        layers: dict[int, AreaRaster] = {}
        for k in np.unique(matched.route_index[rows]):
            grid = _local_grid(centre[rows[matched.route_index[rows] == k]], half_m, 1.0)
            layers[int(k)] = route_layer(
                grid, self.road_map, matched.route[int(k) :], self.config.road_width_m
            )
        return _Drive(
            record=record,
            frames=rows.astype(np.int64),
            centre=centre[rows],
            pose=pose[rows],
            speed_mps=np.asarray(labels["speed_mps"], dtype=np.float64)[rows],
            traj_m=np.asarray(labels["future_xy_m"], dtype=np.float32)[rows],
            matched=matched,
            layers=layers,
            stats=NavigateStats(rows.size, horizon, invalid, no_estimate),
        )

    def __len__(self) -> int:
        return int(self._drive_of.size)

    def _store(self, drive: _Drive) -> FrameStore:
        # Opened lazily, in the process that reads: memmaps do not travel to spawned workers.
        if drive.store is None:
            drive.store = drive.record.frames(self.config.rgb_size_px)
        return drive.store

    def __getstate__(self) -> dict[str, Any]:
        for d in self.drives:
            d.store = None
        return self.__dict__

    def locate(self, i: int) -> tuple[int, int]:
        """Example i -> (drive index, local example index in that drive)."""
        return int(self._drive_of[i]), int(self._local[i])

    def map_crops(self, i: int) -> U8Array:
        """(2, S, S) crops of example i: MAP_ALL, MAP_ROUTE."""
        from ml.roadmap.raster import ego_crop

        d, j = self.locate(i)
        drive = self.drives[d]
        x, y, h = drive.centre[j]
        layer = drive.layers[int(drive.matched.route_index[drive.frames[j]])]
        size = self.config.crop_px
        return np.stack(
            (ego_crop(self.all_roads, (x, y), h, size), ego_crop(layer, (x, y), h, size))
        )

    def __getitem__(self, i: int) -> Example:
        if not -len(self) <= i < len(self):
            raise IndexError(f"example {i} out of range for {len(self)}")
        i %= len(self)
        d, j = self.locate(i)
        drive = self.drives[d]
        rgb, gray, _ = self._store(drive)[int(drive.frames[j])]
        if gray.shape[0] != 3:
            raise ValueError(f"{drive.record.drive_id}: {gray.shape[0]} past frames, need 3")
        return (
            np.ascontiguousarray(rgb.transpose(2, 0, 1)),
            np.ascontiguousarray(gray),
            self.map_crops(i),
            drive.traj_m[j],
        )

    # Per-example views for evaluation, in dataset order.

    def poses(self) -> FloatArray:
        """(M, 3) labelled poses x_m, y_m, heading_rad."""
        return np.concatenate([d.pose for d in self.drives] or [np.empty((0, 3))])

    def targets(self) -> FloatArray:
        """(M, 7, 2) true future points, ego frame."""
        return np.concatenate(
            [d.traj_m.astype(np.float64) for d in self.drives] or [np.empty((0, 7, 2))]
        )

    def speeds_mps(self) -> FloatArray:
        return np.concatenate([d.speed_mps for d in self.drives] or [np.empty(0)])

    def places(self) -> list[tuple[tuple[SegmentId, ...], int, float]]:
        """Per example: (the drive's route, the index of the frame's segment on it, arc_m)."""
        out = []
        for d in self.drives:
            for f in d.frames:
                out.append(
                    (d.matched.route, int(d.matched.route_index[f]), float(d.matched.arc_m[f]))
                )
        return out
