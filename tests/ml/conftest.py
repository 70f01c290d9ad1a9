"""A tiny prepared world for the nets' tests: simulated drives, annotated, mapped, refined.

Four drives of 90 s on the small procedural grid town, so that the held-out drive runs on
roads the training drives saw. Built once per test session (about a minute on 2 cores).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ml.sim.prepared import prepare_world
from ml.sim.world import WorldConfig, simulate_world

TINY_NET_WORLD = WorldConfig(
    drives=4,
    minutes=1.5,
    seed=11,
    width_px=160,
    height_px=90,
    plan_simulations=50,
    test_share=0.25,
    town="grid",
)


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The prepared folder (ml.sim.prepared): manifest.json, map.json, drives/, labels/,
    truth/."""
    root = tmp_path_factory.mktemp("tiny_world")
    simulate_world(TINY_NET_WORLD, root / "world")
    prepare_world(root / "world", root / "prepared", say=lambda message: None)
    return root / "prepared"
