"""The model registry over HTTP: roles and fleets on every route, promotion against the
shadow evaluation, rollback, staleness after a new map, and one active model per area and
kind enforced by the database (issue 17).

Model rows are written straight into the database here (what a finished train and evaluate
job leave); the jobs themselves are tested in test_models_train.py.
"""

import logging
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
from sqlalchemy.exc import IntegrityError

from app.config import Settings
from app.db import session_scope
from app.models import ModelState, ModelVersion
from tests.app.serving_world import add_area, add_map_version, db, file_entry, next_map_version
from tests.conftest import FleetKeys


@dataclass
class World:
    area_id: str
    map_ids: list[str]


def make_area(settings: Settings, fleet: FleetKeys) -> World:
    with session_scope(db(settings)) as session:
        area = add_area(session, fleet.id, "block", (60.17, 24.94), (60.16, 24.92, 60.18, 24.96))
        return World(area.id, [add_map_version(session, area).id])


def add_map_version_to(settings: Settings, world: World) -> None:
    """Version n + 1 of the area's map, made active."""
    next_map_version(settings, world.map_ids)


def make_model(
    settings: Settings,
    fleet: FleetKeys,
    world: World,
    *,
    version: int,
    state: ModelState,
    score: float | None = None,
    beside: str | None = None,
    beside_score: float | None = None,
    kind: str = "localizer",
    onnx: bytes | None = None,
) -> str:
    """A trained model row; `score` its headline metric, measured beside model `beside`."""
    files: dict[str, Any] = {}
    if onnx is not None:
        key = f"test-models/{world.area_id}/{kind}-{version}.onnx"
        files["model.onnx"] = file_entry(settings, key, onnx)
    metric = "pos_median_m" if kind == "localizer" else "ade_m"
    evaluation = None
    if score is not None:
        evaluation = {
            "metric": metric,
            "candidate": {metric: score},
            "active": None if beside is None else {metric: beside_score},
            "active_model_id": beside,
        }
    with session_scope(db(settings)) as session:
        model = ModelVersion(
            fleet_id=fleet.id,
            area_id=world.area_id,
            kind=kind,
            config_name="ours2",
            version=version,
            state=state.value,
            map_version_id=world.map_ids[-1],
            map_version=len(world.map_ids),
            train_config={"task": kind},
            drive_ids=["d1", "d2"],
            annotation_versions={"d1": {"split": "train"}, "d2": {"split": "test"}},
            files=files,
            metrics={},
            evaluation=evaluation,
        )
        session.add(model)
        session.flush()
        return model.id


@pytest.fixture
def world(settings: Settings, fleet: FleetKeys) -> World:
    return make_area(settings, fleet)


def _promote(http: httpx.Client, fleet: FleetKeys, model_id: str, **body: Any) -> httpx.Response:
    return http.post(f"/v1/models/{model_id}/promote", json=body, headers=fleet.headers("admin"))


def test_role_matrix_on_every_model_route(
    http: httpx.Client,
    settings: Settings,
    fleet: FleetKeys,
    other_fleet: FleetKeys,
    world: World,
) -> None:
    model_id = make_model(
        settings, fleet, world, version=1, state=ModelState.candidate, score=2.0, onnx=b"onnx!"
    )
    train_body = {"configs": [{"kind": "localizer", "name": "ours2"}]}
    routes: list[tuple[str, str, dict[str, Any] | None, set[str]]] = [
        # method, path, body, roles allowed
        ("POST", f"/v1/areas/{world.area_id}/train", train_body, {"admin"}),
        ("GET", "/v1/models", None, {"admin", "driver"}),
        ("GET", f"/v1/models/{model_id}", None, {"admin", "driver"}),
        ("GET", f"/v1/models/{model_id}/onnx", None, {"admin", "driver"}),
        ("POST", f"/v1/models/{model_id}/promote", {}, {"admin"}),
        ("POST", f"/v1/models/{model_id}/rollback", None, {"admin"}),
    ]
    for method, path, body, allowed in routes:
        assert http.request(method, path, json=body).status_code == 401, path
        for role in ("device", "driver"):
            r = http.request(method, path, json=body, headers=fleet.headers(role))
            if role in allowed:
                assert r.status_code == 200, (path, role, r.text)
            else:
                assert r.status_code == 403, (path, role, r.text)
                assert r.headers["content-type"].startswith("application/problem+json")
        # Another fleet's admin: the objects do not exist for it.
        r = http.request(method, path, json=body, headers=other_fleet.headers("admin"))
        if path == "/v1/models":
            assert r.status_code == 200 and r.json() == []
        else:
            assert r.status_code == 404, (path, r.text)
            assert r.json()["code"] in {"model_not_found", "area_not_found"}
    assert (
        http.get(f"/v1/models/{model_id}/onnx", headers=fleet.headers("driver")).content == b"onnx!"
    )


def test_promote_refused_when_worse_unless_forced(
    http: httpx.Client,
    settings: Settings,
    fleet: FleetKeys,
    world: World,
    caplog: pytest.LogCaptureFixture,
) -> None:
    active = make_model(settings, fleet, world, version=1, state=ModelState.candidate)
    assert _promote(http, fleet, active).json()["state"] == "active"
    worse = make_model(
        settings,
        fleet,
        world,
        version=2,
        state=ModelState.candidate,
        score=3.5,
        beside=active,
        beside_score=2.0,
    )
    r = _promote(http, fleet, worse)
    assert r.status_code == 409, r.text
    problem = r.json()
    assert problem["code"] == "promotion_refused" and problem["field"] == "force"
    assert "3.500 > 2.000" in problem["detail"]
    assert problem["headline"] == {
        "metric": "pos_median_m",
        "candidate": 3.5,
        "active": 2.0,
        "active_model_id": active,
    }
    assert (
        http.get(f"/v1/models/{active}", headers=fleet.headers("driver")).json()["state"]
        == "active"
    )
    with caplog.at_level(logging.WARNING, logger="app.registry"):
        r = _promote(http, fleet, worse, force=True, reason="night drives")
    assert r.status_code == 200 and r.json()["state"] == "active"
    assert any("(forced): night drives" in m for m in caplog.messages)
    listed = http.get(
        "/v1/models", params={"area_id": world.area_id}, headers=fleet.headers("driver")
    ).json()
    assert {m["id"]: m["state"] for m in listed} == {active: "retired", worse: "active"}


def test_promote_needs_a_current_evaluation(
    http: httpx.Client, settings: Settings, fleet: FleetKeys, world: World
) -> None:
    first = make_model(settings, fleet, world, version=1, state=ModelState.candidate)
    assert _promote(http, fleet, first).status_code == 200
    unevaluated = make_model(settings, fleet, world, version=2, state=ModelState.candidate)
    r = _promote(http, fleet, unevaluated)
    assert r.status_code == 409 and "no evaluation" in r.json()["detail"]
    # Evaluated beside some other model than the one active now: out of date.
    stale_eval = make_model(
        settings,
        fleet,
        world,
        version=3,
        state=ModelState.candidate,
        score=1.0,
        beside="someoneelse",
        beside_score=2.0,
    )
    r = _promote(http, fleet, stale_eval)
    assert r.status_code == 409 and "out of date" in r.json()["detail"]
    training = make_model(settings, fleet, world, version=4, state=ModelState.training)
    r = _promote(http, fleet, training, force=True)
    assert r.status_code == 409 and r.json()["code"] == "model_not_promotable"


def test_better_candidate_promotes_and_rollback_restores(
    http: httpx.Client, settings: Settings, fleet: FleetKeys, world: World
) -> None:
    admin = fleet.headers("admin")
    first = make_model(settings, fleet, world, version=1, state=ModelState.candidate)
    assert _promote(http, fleet, first).status_code == 200
    better = make_model(
        settings,
        fleet,
        world,
        version=2,
        state=ModelState.candidate,
        score=1.5,
        beside=first,
        beside_score=2.0,
    )
    promoted = _promote(http, fleet, better).json()
    assert promoted["state"] == "active" and promoted["previous_id"] == first
    assert promoted["headline"]["candidate"] == 1.5
    # Only the active model rolls back.
    r = http.post(f"/v1/models/{first}/rollback", headers=admin)
    assert r.status_code == 409 and r.json()["code"] == "model_not_active"
    r = http.post(f"/v1/models/{better}/rollback", headers=admin)
    assert r.status_code == 200, r.text
    assert r.json()["id"] == first and r.json()["state"] == "active"
    states = {
        m["id"]: m["state"]
        for m in http.get("/v1/models", params={"kind": "localizer"}, headers=admin).json()
    }
    assert states == {first: "active", better: "retired"}
    # The first model replaced none: nothing to roll back to.
    r = http.post(f"/v1/models/{first}/rollback", headers=admin)
    assert r.status_code == 409 and r.json()["code"] == "no_previous_model"


def test_stale_after_a_new_map_version(
    http: httpx.Client, settings: Settings, fleet: FleetKeys, world: World
) -> None:
    model_id = make_model(settings, fleet, world, version=1, state=ModelState.candidate)
    read = http.get(f"/v1/models/{model_id}", headers=fleet.headers("driver")).json()
    assert (read["map_version"], read["active_map_version"], read["stale"]) == (1, 1, False)
    add_map_version_to(settings, world)
    read = http.get(f"/v1/models/{model_id}", headers=fleet.headers("driver")).json()
    assert (read["map_version"], read["active_map_version"], read["stale"]) == (1, 2, True)
    # Lineage is part of the read.
    assert read["drive_ids"] == ["d1", "d2"]
    assert read["annotation_versions"]["d2"]["split"] == "test"


def test_database_allows_one_active_model_per_area_and_kind(
    settings: Settings, fleet: FleetKeys, world: World
) -> None:
    make_model(settings, fleet, world, version=1, state=ModelState.active)
    # Another kind may be active beside it.
    make_model(settings, fleet, world, version=1, state=ModelState.active, kind="navigator")
    with pytest.raises(IntegrityError):
        make_model(settings, fleet, world, version=2, state=ModelState.active)


def test_model_filters_and_bad_values(
    http: httpx.Client, settings: Settings, fleet: FleetKeys, world: World
) -> None:
    loc = make_model(settings, fleet, world, version=1, state=ModelState.candidate)
    nav = make_model(settings, fleet, world, version=1, state=ModelState.failed, kind="navigator")
    headers = fleet.headers("driver")
    got = http.get("/v1/models", params={"kind": "navigator"}, headers=headers).json()
    assert [m["id"] for m in got] == [nav]
    got = http.get("/v1/models", params={"state": "candidate"}, headers=headers).json()
    assert [m["id"] for m in got] == [loc]
    r = http.get("/v1/models", params={"kind": "pilot"}, headers=headers)
    assert r.status_code == 422 and r.json()["field"] == "query.kind"
    r = http.get(f"/v1/models/{nav}/onnx", headers=headers)
    assert r.status_code == 404 and r.json()["code"] == "onnx_not_available"
