"""Fixtures: the synthetic crossroads of crossroads.py, driven and mapped once per session."""

from __future__ import annotations

import numpy as np
import pytest

from ml.roadmap.align import build_map
from ml.roadmap.fit import MapBuildConfig
from ml.roadmap.graph import NodeIndex
from ml.roadmap.map import RoadMap
from tests.ml.roadmap.crossroads import ROUTES, drive, nodes


@pytest.fixture(scope="session")
def tracks() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [drive(r, rng) for r in ROUTES]


@pytest.fixture(scope="session")
def config() -> MapBuildConfig:
    return MapBuildConfig()


@pytest.fixture(scope="session")
def road_map(tracks: list[np.ndarray], config: MapBuildConfig) -> RoadMap:
    return build_map(tracks, NodeIndex.build(nodes()), config)
