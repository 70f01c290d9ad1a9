from __future__ import annotations

from pathlib import Path

import numpy as np

from ml.roadmap.map import RoadMap
from ml.roadmap.plots import (
    busiest_node,
    map_over_traces_png,
    plot_join_closeup,
    plot_map_over_traces,
    plot_route_crops,
)
from ml.roadmap.project import MapProjector
from ml.roadmap.routing import plan_route
from tests.ml.roadmap.crossroads import LANE_M

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _valid_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert len(data) > 10_000  # a drawn figure, not an empty canvas
    assert not list(path.parent.glob(f".{path.name}.*"))  # no temp file left


def test_map_over_traces(road_map: RoadMap, tracks: list[np.ndarray], tmp_path: Path) -> None:
    out = plot_map_over_traces(road_map, tracks, tmp_path / "a" / "map.png")
    assert out == tmp_path / "a" / "map.png"
    _valid_png(out)
    data = map_over_traces_png(road_map, tracks)
    assert data[:8] == PNG_MAGIC and data == out.read_bytes()


def test_join_closeup(road_map: RoadMap, tracks: list[np.ndarray], tmp_path: Path) -> None:
    assert busiest_node(road_map) == "C"
    _valid_png(plot_join_closeup(road_map, tmp_path / "join.png", traces=tracks))
    _valid_png(plot_join_closeup(road_map, tmp_path / "join_w.png", node_id="W"))


def test_route_with_crops(road_map: RoadMap, tmp_path: Path) -> None:
    route = plan_route(road_map, MapProjector.build(road_map), (-150.0, -LANE_M), 0.0, "N")
    _valid_png(plot_route_crops(road_map, route, tmp_path / "route.png", n_crops=3))
