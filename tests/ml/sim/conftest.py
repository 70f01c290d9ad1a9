"""One tiny simulated world shared by the sim tests (2 drives x 20 s at 160x90)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ml.sim.town import Town, load_town
from ml.sim.world import WorldConfig, simulate_world

TINY = WorldConfig(
    drives=2,
    minutes=20 / 60,
    seed=7,
    width_px=160,
    height_px=90,
    plan_simulations=50,
    test_share=0.5,
)


@pytest.fixture(scope="session")
def town() -> Town:
    return load_town()


@pytest.fixture(scope="session")
def world_dir(tmp_path_factory: pytest.TempPathFactory, town: Town) -> Path:
    out = tmp_path_factory.mktemp("world")
    simulate_world(TINY, out, town=town)
    return out
