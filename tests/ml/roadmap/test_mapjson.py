from __future__ import annotations

import copy
import json
import math
from typing import Any

import numpy as np
import pytest

from ml.geo import LocalFrame
from ml.roadmap.map import RoadMap
from ml.roadmap.mapjson import (
    FORMAT,
    VERSION,
    map_json_bytes,
    road_map_from_json,
    road_map_to_json,
)
from ml.roadmap.project import MapProjector
from ml.roadmap.routing import plan_route
from tests.ml.roadmap.crossroads import LANE_M

FRAME = LocalFrame(60.17, 24.94)


@pytest.fixture(scope="module")
def doc(road_map: RoadMap) -> dict[str, Any]:
    return road_map_to_json(road_map, FRAME, {"area": "crossroads", "drives": [1, 2]})


def test_document_is_json_safe_and_describes_the_map(
    doc: dict[str, Any], road_map: RoadMap
) -> None:
    text = json.dumps(doc, allow_nan=False)
    assert json.loads(text) == doc
    assert (doc["format"], doc["version"]) == (FORMAT, VERSION)
    assert doc["frame"]["origin_lat_deg"] == 60.17
    assert [n["id"] for n in doc["nodes"]] == ["C", "E", "N", "S", "W"]
    centre = doc["nodes"][0]
    assert math.isclose(centre["lat"], 60.17, abs_tol=1e-9)
    assert math.isclose(centre["lon"], 24.94, abs_tol=1e-9)
    assert len(doc["segments"]) == len(road_map.segments)
    kinds = {s["kind"] for s in doc["segments"]}
    assert kinds == {"road", "turn"}
    turn = next(s for s in doc["segments"] if s["kind"] == "turn")
    assert turn["node"] == "C" and turn["in_road"]["to_node"] == "C"
    road = next(s for s in doc["segments"] if s["id"] == "W>C")
    assert sorted(road["x_m"]) == road["x_m"]  # eastbound: x grows along the samples
    assert len(road["x_m"]) == len(road["y_m"]) == road_map.samples(road_map.roads()[0])[0].size
    w_c = next(r for r in doc["roads"] if r["id"] == "W>C")
    assert "W>C|C>E" in w_c["turns"]
    b = doc["bounds_m"]
    assert b["x_min"] < -200 < 200 < b["x_max"] and b["y_min"] < -200 < 200 < b["y_max"]
    assert doc["meta"] == {"area": "crossroads", "drives": [1, 2]}


def test_same_map_gives_identical_bytes(road_map: RoadMap, doc: dict[str, Any]) -> None:
    again = road_map_to_json(road_map, FRAME, {"drives": [1, 2], "area": "crossroads"})
    assert map_json_bytes(again) == map_json_bytes(doc)
    rebuilt, frame = road_map_from_json(json.loads(map_json_bytes(doc)))
    assert map_json_bytes(road_map_to_json(rebuilt, frame, doc["meta"])) == map_json_bytes(doc)


def test_round_trip_rebuilds_an_equal_map(road_map: RoadMap, doc: dict[str, Any]) -> None:
    rebuilt, frame = road_map_from_json(json.loads(json.dumps(doc)))
    assert frame.origin_lat_deg == FRAME.origin_lat_deg
    assert frame.origin_lon_deg == FRAME.origin_lon_deg
    assert rebuilt.nodes.nodes == road_map.nodes.nodes
    assert sorted(rebuilt.segments, key=str) == sorted(road_map.segments, key=str)
    for seg_id, seg in road_map.segments.items():
        other = rebuilt.segments[seg_id]
        assert other.length_m == seg.length_m and other.n_traversals == seg.n_traversals
        d, xy = road_map.samples(seg_id)
        d2, xy2 = rebuilt.samples(seg_id)
        np.testing.assert_allclose(d2, d, rtol=0, atol=1e-9)
        np.testing.assert_allclose(xy2, xy, rtol=0, atol=1e-9)
    # The document's own samples are the rounded view of the same curve.
    for s in doc["segments"]:
        seg_id = next(k for k in rebuilt.segments if str(k) == s["id"])
        xy = rebuilt.samples(seg_id)[1]
        np.testing.assert_allclose(np.c_[s["x_m"], s["y_m"]], xy, rtol=0, atol=1e-4)


def test_round_trip_routes_and_projects_identically(road_map: RoadMap, doc: dict[str, Any]) -> None:
    rebuilt, _ = road_map_from_json(doc)
    proj_a, proj_b = MapProjector.build(road_map), MapProjector.build(rebuilt)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-210.0, 210.0, (500, 2))
    heading = rng.uniform(-math.pi, math.pi, 500)
    pa, pb = proj_a.project(pts, heading), proj_b.project(pts, heading)
    assert proj_a.seg_ids == proj_b.seg_ids
    np.testing.assert_array_equal(pa.segment, pb.segment)
    np.testing.assert_array_equal(pa.arc_m, pb.arc_m)
    np.testing.assert_array_equal(pa.lateral_m, pb.lateral_m)
    for dest in ("N", "E", "S"):
        ra = plan_route(road_map, proj_a, (-100.0, -LANE_M), 0.0, dest)
        rb = plan_route(rebuilt, proj_b, (-100.0, -LANE_M), 0.0, dest)
        assert ra.segments == rb.segments and ra.instructions == rb.instructions
        assert ra.length_m == rb.length_m
        np.testing.assert_array_equal(ra.geometry_m, rb.geometry_m)


@pytest.mark.parametrize(
    ("path", "value", "match"),
    [
        (("version",), 99, "version"),
        (("segments", 0, "kind"), "lane", "kind"),
        (("segments", 0, "poly", "coef"), [1.0, 2.0], "coef"),
        (("nodes", 0, "id"), "Z", "not in nodes"),
        (("nodes",), [], "nodes"),
    ],
)
def test_malformed_documents_are_refused(
    doc: dict[str, Any], path: tuple[Any, ...], value: Any, match: str
) -> None:
    bad = copy.deepcopy(doc)
    target: Any = bad
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    with pytest.raises(ValueError, match=match):
        road_map_from_json(bad)


def test_meta_must_be_json_safe(road_map: RoadMap) -> None:
    with pytest.raises(ValueError, match="meta"):
        road_map_to_json(road_map, FRAME, {"x": float("nan")})
