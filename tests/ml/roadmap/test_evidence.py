"""Roads driven once: kept when consistent, dropped when a stray trace (ml.roadmap.evidence)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ml.roadmap.align import build_map
from ml.roadmap.evidence import BranchConfig, EvidenceConfig, judge_rare_roads
from ml.roadmap.fit import MapBuildConfig
from ml.roadmap.graph import Intersection, NodeIndex, RoadId

# A busy road A -> B along y = 0; C south-east of it, D north-east, off the road.
NODES = [
    Intersection("A", 0.0, 0.0, 10.0),
    Intersection("B", 300.0, 0.0, 10.0),
    Intersection("C", 300.0, -150.0, 10.0),
    Intersection("D", 300.0, 40.0, 10.0),
]
ALL_KEPT = EvidenceConfig(min_off_share=0.0)


def _polyline(points: list[tuple[float, float]], rng: np.random.Generator) -> np.ndarray:
    """A drive through the points, 0.5 m steps, 0.2 m noise."""
    pts = np.asarray(points, dtype=np.float64)
    out = []
    for p, q in itertools.pairwise(pts):
        n = max(int(np.linalg.norm(q - p) / 0.5), 1)
        out.append(p + (q - p) * (np.arange(n)[:, None] / n))
    xy = np.concatenate(out)
    return xy + rng.normal(0.0, 0.2, xy.shape)


def _tracks(rng: np.random.Generator) -> dict[str, list[np.ndarray]]:
    return {
        "busy": [_polyline([(-20, -1.6), (320, -1.6)], rng) for _ in range(5)],
        # Along the busy road for half of it, then off to C: a side street driven once.
        "street": [_polyline([(-20, -1.6), (150, -1.6), (300, -150), (300, -175)], rng)],
        # 10 m off the busy road (a GPS error past the duplicate filter), then into D: a stray.
        "stray": [_polyline([(-20, 10.0), (250, 10.0), (300, 40), (300, 65)], rng)],
        # The busy road driven once the other way, a lane north.
        "back": [_polyline([(320, 1.6), (-20, 1.6)], rng)],
    }


def test_rare_roads_judged_by_the_roads_around_them() -> None:
    rng = np.random.default_rng(5)
    t = _tracks(rng)
    idx = NodeIndex.build(NODES)
    every = build_map(
        t["busy"] + t["street"] + t["stray"] + t["back"], idx, MapBuildConfig(evidence=ALL_KEPT)
    )
    ev = {e.road: e for e in judge_rare_roads(every.segments, EvidenceConfig())}
    street, stray, back = RoadId("A", "C"), RoadId("A", "D"), RoadId("B", "A")
    assert set(ev) == {street, stray, back}
    assert ev[stray].off_share < 0.2 and not ev[stray].kept
    assert ev[street].off_share > 0.5 and ev[street].kept
    assert ev[back].reverse_confirmed and ev[back].kept
    judged = build_map(t["busy"] + t["street"] + t["stray"] + t["back"], idx, MapBuildConfig())
    assert stray not in judged.segments and {street, back} <= set(judged.segments)
    assert not any(stray in (getattr(s, "in_road", None), getattr(s, "out_road", None))
                   for s in judged.segments)  # fmt: skip
    # Nothing confirmed: every road is judged rare, and the rule is off with 1.
    off = build_map(t["stray"], idx, MapBuildConfig(evidence=EvidenceConfig(confirm_traversals=1)))
    assert stray in off.segments


def test_a_branch_node_where_a_rare_road_leaves_the_busy_one() -> None:
    rng = np.random.default_rng(6)
    t = _tracks(rng)
    idx = NodeIndex.build(NODES)
    branched = build_map(
        t["busy"] + t["street"], idx, MapBuildConfig(branch=BranchConfig(), evidence=ALL_KEPT)
    )
    extra = [n for n in branched.nodes.nodes if n.node_id.startswith("branch")]
    assert len(extra) == 1
    # The street leaves the road at x = 150 and is 12 m (near_m) off it ~12 m later.
    assert abs(extra[0].x_m - 155.0) < 15.0 and abs(extra[0].y_m) < 3.0
    b = extra[0].node_id
    # The shared stretch joined the busy road's bucket; the street's own part is alone.
    assert branched.segments[RoadId("A", b)].n_traversals == 6
    assert branched.segments[RoadId(b, "C")].n_traversals == 1
    assert RoadId(b, "B") in branched.segments and RoadId("A", "C") not in branched.segments


def test_evidence_config_refuses_nonsense() -> None:
    with pytest.raises(ValueError):
        EvidenceConfig(min_off_share=1.5)
    with pytest.raises(ValueError):
        EvidenceConfig(confirm_traversals=0)
    with pytest.raises(ValueError):
        BranchConfig(radius_m=0.0)
