"""POST /v1/navigate on a real trained localizer and navigator (issue 17): route, 7-point
trajectory with speed and steering, past frames from the request or from the session, and
clear 4xx for unknown nodes, missing history and wrong roles."""

import json
import uuid
from typing import Any

import httpx
import networkx as nx
import numpy as np

from ml.data.frames import FrameStore
from ml.roadmap.mapjson import road_map_from_json
from ml.roadmap.routing import routing_graph
from ml.trajectory import speed_steering_to_traj
from tests.app.serving_world import (
    Registered,
    Served,
    frame_png,
)
from tests.conftest import FleetKeys

# At 5 sampled frames/s (ml.sim.prepared.training_frames, past offsets 0.6, 1.2, 2.0 s).
PAST_BACK = (3, 6, 10)


def navigate(
    http: httpx.Client,
    fleet: FleetKeys,
    area_id: str,
    store: FrameStore,
    i: int,
    destination: str,
    *,
    past: bool = True,
    session: str | None = None,
    role: str = "driver",
) -> httpx.Response:
    files: list[tuple[str, tuple[str, bytes, str]]] = [
        ("frame", ("f.png", frame_png(store, i), "image/png"))
    ]
    if past:
        files += [("past", (f"p{b}.png", frame_png(store, i - b), "image/png")) for b in PAST_BACK]
    data: dict[str, Any] = {"area_id": area_id, "destination": destination}
    if session is not None:
        data |= {"session": session, "t_s": str(float(store[i][2]))}
    return http.post("/v1/navigate", files=files, data=data, headers=fleet.headers(role))


def _first_guided(
    http: httpx.Client,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> dict[str, Any]:
    """The first (frame, node) the models localize and route: a 7 s trajectory back."""
    store = FrameStore(served.seen_frames)
    seen = []
    for i in range(max(PAST_BACK), len(store), 7):
        for node in served.nodes:
            r = navigate(http, fleet, reg.area_id, store, i, node)
            seen.append((r.status_code, r.json().get("code")))
            if r.status_code == 200:
                return dict(r.json())
            assert r.status_code == 422, r.text
            assert r.json()["code"] in {"not_localized", "not_on_a_road", "destination_unreachable"}
            if r.json()["code"] == "not_localized":
                break  # the frame, not the node: try the next frame
    raise AssertionError(f"no frame was guided: {seen}")


def test_navigate_gives_route_and_trajectory(
    http: httpx.Client,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    body = _first_guided(http, fleet, reg, served)
    assert body["localization"]["localized"] and body["past_frames"] == "request"
    assert body["model"]["id"] == reg.models["navigator"]
    assert body["localization"]["model"]["id"] == reg.models["localizer"]
    assert (body["map_version"], body["stale"]) == (1, False)
    route = body["route"]
    assert route["segments"] and route["length_m"] >= 0
    assert route["geometry"]["type"] == "LineString"
    assert all(i["dist_m"] >= 0 for i in route["instructions"])
    points = body["trajectory"]
    assert [p["t_s"] for p in points] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    assert len(body["speed_mps"]) == len(body["steering_deg"]) == 7
    # Speed and steering are the one definition's (ml/trajectory.py) of the car-frame points.
    back = speed_steering_to_traj(
        np.array(body["speed_mps"]), np.radians(np.array(body["steering_deg"]))
    )
    xy = np.array([[p["x_m"], p["y_m"]] for p in points])
    assert np.allclose(back, xy, atol=0.05)
    assert all(abs(p["lat"]) <= 90 and abs(p["lon"]) <= 180 for p in points)


def test_past_frames_from_the_session(
    http: httpx.Client,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    store = FrameStore(served.seen_frames)
    node = served.nodes[0]
    session = uuid.uuid4().hex
    # A fresh session has no past frames yet.
    r = navigate(http, fleet, reg.area_id, store, 20, node, past=False, session=session)
    assert r.status_code in (409, 422), r.text
    if r.status_code == 409:
        assert (r.json()["code"], r.json()["field"]) == ("not_enough_history", "session")
    for i in range(21, 33):  # 2.4 s of frames through /v1/localize, same session
        http.post(
            "/v1/localize",
            files={"frame": ("f.png", frame_png(store, i), "image/png")},
            data={"area_id": reg.area_id, "session": session, "t_s": str(float(store[i][2]))},
            headers=fleet.headers("driver"),
        ).raise_for_status()
    outcomes = set()
    for i in range(33, len(store), 3):
        for node in served.nodes:
            r = navigate(http, fleet, reg.area_id, store, i, node, past=False, session=session)
            outcomes.add(r.json().get("code"))
            if r.status_code == 200:
                assert r.json()["past_frames"] == "session"
                assert r.json()["localization"]["frames_in_session"] > 10
                return
            # The session keeps up: history is never what is missing now.
            assert r.json()["code"] in {
                "not_localized",
                "not_on_a_road",
                "destination_unreachable",
            }, r.text
            if r.json()["code"] == "not_localized":
                break
    raise AssertionError(f"no frame was guided from the session: {outcomes}")


def test_navigate_refusals(
    http: httpx.Client,
    fleet: FleetKeys,
    other_fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    store = FrameStore(served.seen_frames)
    node = served.nodes[0]
    r = navigate(http, fleet, reg.area_id, store, 20, "no-such-node")
    assert r.status_code == 404 and (r.json()["code"], r.json()["field"]) == (
        "node_not_found",
        "destination",
    )
    r = navigate(http, fleet, reg.area_id, store, 20, node, past=False)
    assert r.status_code == 409 and (r.json()["code"], r.json()["field"]) == (
        "not_enough_history",
        "past",
    )
    two = http.post(
        "/v1/navigate",
        files=[
            ("frame", ("f.png", frame_png(store, 20), "image/png")),
            ("past", ("a.png", frame_png(store, 16), "image/png")),
            ("past", ("b.png", frame_png(store, 14), "image/png")),
        ],
        data={"area_id": reg.area_id, "destination": node},
        headers=fleet.headers("driver"),
    )
    assert two.status_code == 422 and two.json()["code"] == "wrong_past_frames"
    bad_past = http.post(
        "/v1/navigate",
        files=[
            ("frame", ("f.png", frame_png(store, 20), "image/png")),
            *[("past", (f"{k}.png", b"junk", "image/png")) for k in range(3)],
        ],
        data={"area_id": reg.area_id, "destination": node},
        headers=fleet.headers("driver"),
    )
    assert bad_past.status_code == 415 and bad_past.json()["field"] == "past.0"
    assert navigate(http, fleet, reg.area_id, store, 20, node, role="device").status_code == 403
    r = navigate(http, other_fleet, reg.area_id, store, 20, node)
    assert r.status_code == 404 and r.json()["code"] == "area_not_found"


def test_unreachable_destinations_are_a_clear_422(
    http: httpx.Client,
    fleet: FleetKeys,
    reg: Registered,
    served: Served,
) -> None:
    """A node no mapped road enters, and a node behind the car on the directed road graph
    (its road's successors never lead there), answer 422 destination_unreachable naming the
    node, never a 500 or a made-up route."""
    doc = json.loads((served.prepared / "map.json").read_text())
    road_map, _ = road_map_from_json(doc)
    graph = routing_graph(road_map)
    entered = {r["to_node"] for r in doc["roads"]}
    nowhere = sorted(set(served.nodes) - entered)[0]
    store = FrameStore(served.seen_frames)
    behind_checked = False
    for i in range(max(PAST_BACK), len(store), 7):
        for node in sorted(entered):
            r = navigate(http, fleet, reg.area_id, store, i, node)
            if r.status_code == 200:
                break
        else:
            continue
        refused = navigate(http, fleet, reg.area_id, store, i, nowhere)
        assert refused.status_code == 422, refused.text
        problem = refused.json()
        assert (problem["code"], problem["field"]) == ("destination_unreachable", "destination")
        assert nowhere in problem["detail"] and problem["fix"]
        # The route starts on the car's segment: nodes whose roads it never reaches.
        start = next(s for s in road_map.segments if str(s) == r.json()["route"]["segments"][0])
        ahead = {start, *nx.descendants(graph, start)}
        behind = sorted(
            n for n in entered if not any(getattr(s, "to_node", None) == n for s in ahead)
        )
        if not behind:
            continue
        refused = navigate(http, fleet, reg.area_id, store, i, behind[0])
        assert refused.status_code == 422, refused.text
        problem = refused.json()
        assert (problem["code"], problem["field"]) == ("destination_unreachable", "destination")
        assert "cannot be reached" in problem["detail"] and behind[0] in problem["detail"]
        behind_checked = True
        break
    assert behind_checked, "no guided frame had a mapped node behind it"
