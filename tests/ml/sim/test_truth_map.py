"""The world's true centreline map is a connected road graph that keeps every road."""

import collections

import numpy as np
import pytest

from ml.sim.town import Town, _resample, centreline_roads
from ml.sim.world import make_town


@pytest.fixture(scope="module")
def town(tmp_path_factory: pytest.TempPathFactory) -> Town:
    return make_town("helsinki", 0, tmp_path_factory.mktemp("town"))


def test_lines_meet_at_junction_centres(town: Town) -> None:
    lines = centreline_roads(town)
    ends = collections.Counter(tuple(np.round(p, 3)) for line in lines for p in (line[0], line[-1]))
    centres = {tuple(np.round(np.asarray(xy), 3)) for xy in town.junctions_m.values()}
    assert set(ends) <= centres
    # A connected network: every junction a line ends at is shared with another line.
    assert all(count >= 2 for count in ends.values())


def test_every_directed_road_lies_on_a_line(town: Town) -> None:
    lines = [_resample(line[1:-1]) for line in centreline_roads(town)]
    for road in town.roads:
        shape = _resample(road.shape_m)
        nearest = min(
            min(np.mean(np.hypot(*(shape - line).T)), np.mean(np.hypot(*(shape[::-1] - line).T)))
            for line in lines
        )
        assert nearest < 12.0, (road.from_node, road.to_node)


def test_parallel_roads_between_the_same_junctions_are_kept(town: Town) -> None:
    pairs = collections.Counter(frozenset((r.from_node, r.to_node)) for r in town.roads)
    doubled = sum(1 for count in pairs.values() if count == 2)
    assert doubled > 0
    assert len(centreline_roads(town)) > len(pairs)
