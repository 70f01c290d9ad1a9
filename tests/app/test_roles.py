"""Every role on every route (issue 19, part 2), built from the OpenAPI document itself.

Each operation the app documents is called with no key, a revoked key, a key of each role of
the fleet that owns the objects the request names, and a key of each role of another fleet.
Each answer must be the status app.access.expected_status() derives from the ACCESS table kept
next to the routes: a route missing from the table fails, and so does a row the document
lacks. Another fleet's objects answer 404, never 403.

The owning fleet's objects are made through the API on a real port: keys (one revoked), drives
with GPS uploaded by tus, an area whose map a real worker builds, jobs, models queued for
training. Two shortcuts, both what a finished job leaves: as in test_areas.py, annotation (it
needs video) stores each drive's GPS labels as an annotation job's artifacts; as in
test_models.py, trained model versions are rows written into the database; as in
test_localize.py, the inference routes serve the small trained world of serving_world.py.
Operations that change or remove what they name (delete, cancel, retry, PATCH, promote, ...)
get a fresh object of the owning fleet for every call.
"""

import itertools
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.access import ACCESS, Access, Caller, expected_status
from app.config import Settings
from app.db import migrate
from app.main import create_app
from app.models import ModelState, Role
from app.server import serve_in_thread
from app.tus import OFFSET_CONTENT_TYPE, TUS_VERSION
from ml.data.frames import FrameStore
from ml.drive_annotation import REPORT
from ml.geo import LocalFrame
from tests import tus_helpers as tus
from tests.app import test_models
from tests.app.serving_world import (
    Served,
    frame_png,
    register,
    served,  # noqa: F401  (the session fixture)
)
from tests.app.test_areas import BOUNDS, CORNERS, LANE_M, ORIGIN, _near, upload_drives
from tests.app.test_navigate import PAST_BACK
from tests.conftest import FleetKeys, drive_body, new_fleet
from tests.jobs_helpers import fast_settings, make_worker, wait_for

PROBLEM_CT = "application/problem+json"
TUS = {"Tus-Resumable": TUS_VERSION}
METHODS = ("get", "put", "post", "delete", "options", "head", "patch")

# The operations of the document the app serves (test_openapi.py keeps the committed copy
# equal to it), collected once so each one is its own test.
DOCUMENT: dict[str, Any] = create_app(Settings()).openapi()
OPERATIONS = sorted(
    (method.upper(), path)
    for path, item in DOCUMENT["paths"].items()
    for method in item
    if method in METHODS
)


@dataclass
class Request:
    method: str
    url: str
    headers: dict[str, str] = field(default_factory=dict)
    json: Any = None
    content: bytes | None = None
    params: dict[str, str] | None = None
    files: list[tuple[str, tuple[str, bytes, str]]] | None = None
    data: dict[str, str] | None = None


@dataclass
class World:
    """The owning fleet ("own"), another fleet, a revoked key and the owning fleet's objects."""

    http: httpx.Client
    settings: Settings
    own: FleetKeys
    other: FleetKeys
    revoked_key: str
    drive_id: str
    upload_id: str
    area_id: str
    job_id: str
    node_id: str
    route_from: str
    map_version_id: str
    served_area_id: str = ""
    frames: list[tuple[str, tuple[str, bytes, str]]] = field(default_factory=list)
    destination: str = ""
    model_id: str = ""
    # Model versions written here are numbered apart from those training gives (1, 2, ...).
    _versions: Iterator[int] = field(default_factory=lambda: itertools.count(1000))

    def as_admin(self) -> dict[str, str]:
        return self.own.headers("admin")

    def new_drive(self) -> str:
        resp = self.http.post("/v1/drives", json=drive_body(), headers=self.own.headers())
        assert resp.status_code == 201, resp.text
        drive_id: str = resp.json()["id"]
        return drive_id

    def new_device_drive(self) -> str:
        """A phone of its own with one drive: the device id."""
        device_id = f"phone-{uuid.uuid4().hex[:8]}"
        body = drive_body(device_id=device_id)
        resp = self.http.post("/v1/drives", json=body, headers=self.own.headers())
        assert resp.status_code == 201, resp.text
        return device_id

    def new_upload(self, size: int = 20) -> str:
        resp = tus.create(self.http, self.own.headers(), self.new_drive(), "gps", b"x" * size)
        assert resp.status_code == 201, resp.text
        location: str = resp.headers["Location"]
        return location.rsplit("/", 1)[-1]

    def new_area(self) -> str:
        body = {"name": f"area-{uuid.uuid4().hex[:8]}", "bounds": BOUNDS}
        resp = self.http.post("/v1/areas", json=body, headers=self.as_admin())
        assert resp.status_code == 201, resp.text
        area_id: str = resp.json()["id"]
        return area_id

    def new_queued_job(self) -> str:
        """A map build of an empty area; no worker runs any more, so it stays queued."""
        resp = self.http.post(f"/v1/areas/{self.new_area()}/maps", headers=self.as_admin())
        assert resp.status_code == 202, resp.text
        assert resp.json()["status"] == "queued", resp.json()
        job_id: str = resp.json()["id"]
        return job_id

    def new_cancelled_job(self) -> str:
        job_id = self.new_queued_job()
        resp = self.http.post(f"/v1/jobs/{job_id}/cancel", headers=self.as_admin())
        assert resp.status_code == 200, resp.text
        return job_id

    def new_model(self) -> str:
        """A trained candidate (with its ONNX export) of the owning fleet's area."""
        return test_models.make_model(
            self.settings,
            self.own,
            test_models.World(self.area_id, [self.map_version_id]),
            version=next(self._versions),
            state=ModelState.candidate,
            kind="navigator",
            onnx=b"onnx",
        )

    def promote(self, model_id: str) -> None:
        resp = self.http.post(
            f"/v1/models/{model_id}/promote", json={"force": True}, headers=self.as_admin()
        )
        assert resp.status_code == 200, resp.text

    def new_active_model_with_previous(self) -> str:
        before, after = self.new_model(), self.new_model()
        self.promote(before)
        self.promote(after)
        return after

    def new_key(self) -> str:
        resp = self.http.post("/v1/keys", json={"role": "device"}, headers=self.as_admin())
        assert resp.status_code == 201, resp.text
        key_id: str = resp.json()["id"]
        return key_id


Recipe = Callable[[World], Request]


def _get(url: str, **params: str) -> Recipe:
    return lambda w: Request("GET", url.format(w=w), params=params or None)


# How to make a well-formed request for each operation; urls name the owning fleet's objects.
RECIPES: dict[tuple[str, str], Recipe] = {
    ("GET", "/v1/health"): _get("/v1/health"),
    ("GET", "/v1/me"): _get("/v1/me"),
    ("GET", "/v1/fleet/settings"): _get("/v1/fleet/settings"),
    # The value it has already (the default): the world's later annotations stay blurred.
    ("PATCH", "/v1/fleet/settings"): lambda w: Request(
        "PATCH", "/v1/fleet/settings", json={"blur_frames": True}
    ),
    ("POST", "/v1/keys"): lambda w: Request("POST", "/v1/keys", json={"role": "driver"}),
    ("GET", "/v1/keys"): _get("/v1/keys"),
    ("DELETE", "/v1/keys/{key_id}"): lambda w: Request("DELETE", f"/v1/keys/{w.new_key()}"),
    ("POST", "/v1/drives"): lambda w: Request("POST", "/v1/drives", json=drive_body()),
    ("GET", "/v1/drives"): _get("/v1/drives"),
    ("GET", "/v1/drives/{drive_id}"): _get("/v1/drives/{w.drive_id}"),
    ("DELETE", "/v1/drives/{drive_id}"): (
        lambda w: Request("DELETE", f"/v1/drives/{w.new_drive()}")
    ),
    ("DELETE", "/v1/devices/{device_id}/drives"): lambda w: Request(
        "DELETE", f"/v1/devices/{w.new_device_drive()}/drives"
    ),
    ("GET", "/v1/audit"): _get("/v1/audit", action="key.create"),
    ("GET", "/v1/drives/{drive_id}/annotation"): _get("/v1/drives/{w.drive_id}/annotation"),
    ("GET", "/v1/drives/{drive_id}/annotation/{name}"): _get(
        "/v1/drives/{w.drive_id}/annotation/" + REPORT
    ),
    ("GET", "/v1/drives/{drive_id}/labels"): _get("/v1/drives/{w.drive_id}/labels"),
    ("OPTIONS", "/v1/uploads"): lambda w: Request("OPTIONS", "/v1/uploads", headers=TUS),
    ("POST", "/v1/uploads"): lambda w: Request(
        "POST",
        "/v1/uploads",
        headers={
            **TUS,
            "Upload-Length": "20",
            "Upload-Metadata": tus.metadata(
                drive_id=w.drive_id, kind="gps", filename="a.csv", sha256="0" * 64
            ),
        },
    ),
    ("OPTIONS", "/v1/uploads/{upload_id}"): (
        lambda w: Request("OPTIONS", f"/v1/uploads/{w.upload_id}", headers=TUS)
    ),
    ("HEAD", "/v1/uploads/{upload_id}"): (
        lambda w: Request("HEAD", f"/v1/uploads/{w.upload_id}", headers=TUS)
    ),
    ("GET", "/v1/uploads/{upload_id}"): _get("/v1/uploads/{w.upload_id}"),
    ("PATCH", "/v1/uploads/{upload_id}"): lambda w: Request(
        "PATCH",
        f"/v1/uploads/{w.new_upload()}",
        headers={**TUS, "Upload-Offset": "0", "Content-Type": OFFSET_CONTENT_TYPE},
        content=b"x" * 10,  # half of it: the upload stays open, nothing is parsed yet
    ),
    ("DELETE", "/v1/uploads/{upload_id}"): (
        lambda w: Request("DELETE", f"/v1/uploads/{w.new_upload()}", headers=TUS)
    ),
    ("GET", "/v1/jobs"): _get("/v1/jobs"),
    ("GET", "/v1/jobs/{job_id}"): _get("/v1/jobs/{w.job_id}"),
    ("POST", "/v1/jobs/{job_id}/cancel"): (
        lambda w: Request("POST", f"/v1/jobs/{w.new_queued_job()}/cancel")
    ),
    ("POST", "/v1/jobs/{job_id}/retry"): (
        lambda w: Request("POST", f"/v1/jobs/{w.new_cancelled_job()}/retry")
    ),
    ("POST", "/v1/areas"): lambda w: Request(
        "POST", "/v1/areas", json={"name": f"a-{uuid.uuid4().hex[:8]}", "bounds": BOUNDS}
    ),
    ("GET", "/v1/areas"): _get("/v1/areas"),
    ("GET", "/v1/areas/{area_id}"): _get("/v1/areas/{w.area_id}"),
    ("GET", "/v1/areas/{area_id}/nodes"): _get("/v1/areas/{w.area_id}/nodes"),
    ("PUT", "/v1/areas/{area_id}/nodes"): (
        lambda w: Request("PUT", f"/v1/areas/{w.new_area()}/nodes", json={"nodes": []})
    ),
    ("GET", "/v1/areas/{area_id}/node-proposals"): _get("/v1/areas/{w.area_id}/node-proposals"),
    ("POST", "/v1/areas/{area_id}/node-proposals/accept"): lambda w: Request(
        "POST", f"/v1/areas/{w.new_area()}/node-proposals/accept", json={"node_ids": None}
    ),
    ("POST", "/v1/areas/{area_id}/maps"): (
        lambda w: Request("POST", f"/v1/areas/{w.new_area()}/maps")
    ),
    ("GET", "/v1/areas/{area_id}/maps"): _get("/v1/areas/{w.area_id}/maps"),
    ("GET", "/v1/areas/{area_id}/maps/{version}"): _get("/v1/areas/{w.area_id}/maps/1"),
    ("POST", "/v1/areas/{area_id}/maps/{version}/activate"): (
        lambda w: Request("POST", f"/v1/areas/{w.area_id}/maps/1/activate")
    ),
    ("GET", "/v1/areas/{area_id}/maps/{version}/{name}"): _get(
        "/v1/areas/{w.area_id}/maps/1/map.json"
    ),
    ("GET", "/v1/areas/{area_id}/route"): lambda w: Request(
        "GET",
        f"/v1/areas/{w.area_id}/route",
        params={"from": w.route_from, "heading": "90", "to": w.node_id},
    ),
    ("POST", "/v1/areas/{area_id}/collection-plan"): lambda w: Request(
        "POST",
        f"/v1/areas/{w.area_id}/collection-plan",
        json={"budget_m": 5000, "simulations": 5, "drives": 1},
    ),
    ("POST", "/v1/localize"): lambda w: Request(
        "POST", "/v1/localize", files=w.frames[:1], data={"area_id": w.served_area_id}
    ),
    ("POST", "/v1/navigate"): lambda w: Request(
        "POST",
        "/v1/navigate",
        files=w.frames,
        data={"area_id": w.served_area_id, "destination": w.destination},
    ),
    ("POST", "/v1/areas/{area_id}/train"): lambda w: Request(
        "POST",
        f"/v1/areas/{w.area_id}/train",
        json={"configs": [{"kind": "localizer", "name": "roles", "steps": 1}]},
    ),
    ("GET", "/v1/models"): _get("/v1/models"),
    ("GET", "/v1/models/{model_id}"): _get("/v1/models/{w.model_id}"),
    ("GET", "/v1/models/{model_id}/onnx"): _get("/v1/models/{w.model_id}/onnx"),
    ("POST", "/v1/models/{model_id}/promote"): lambda w: Request(
        "POST", f"/v1/models/{w.new_model()}/promote", json={"force": True, "reason": "roles"}
    ),
    ("POST", "/v1/models/{model_id}/rollback"): (
        lambda w: Request("POST", f"/v1/models/{w.new_active_model_with_previous()}/rollback")
    ),
}


# This test is about access, not recovery: a lease long enough that a busy machine's late
# heartbeat never hands the map build to a second attempt (test_jobs_chaos.py tests that).
LEASE_S = 120.0


def _build_map(http: httpx.Client, own: FleetKeys, area_id: str) -> dict[str, Any]:
    resp = http.post(f"/v1/areas/{area_id}/maps", headers=own.headers("admin"))
    assert resp.status_code == 202, resp.text
    url = f"/v1/jobs/{resp.json()['id']}"

    def finished() -> dict[str, Any] | None:
        job: dict[str, Any] = http.get(url, headers=own.headers("admin")).json()
        return job if job["status"] in ("succeeded", "failed", "dead") else None

    return wait_for(finished, 600, 0.5, "the map build")


def _serve(world: World, served: Served) -> None:  # noqa: F811
    """The trained world's map and models as an area of the owning fleet, and a frame and
    destination its models localize and route (not every frame is localized)."""
    reg = register(world.settings, world.own, served)
    store = FrameStore(served.seen_frames)
    world.served_area_id = reg.area_id
    for i in range(max(PAST_BACK), len(store), 7):
        frames = [("frame", ("f.png", frame_png(store, i), "image/png"))]
        frames += [("past", (f"p{b}.png", frame_png(store, i - b), "image/png")) for b in PAST_BACK]
        for node in served.nodes:
            resp = world.http.post(
                "/v1/navigate",
                files=frames,
                data={"area_id": reg.area_id, "destination": node},
                headers=world.own.headers("driver"),
            )
            if resp.status_code == 200:
                world.frames, world.destination = frames, node
                return
    raise AssertionError("the served models guided no frame")


def _revoked_admin_key(http: httpx.Client, own: FleetKeys) -> str:
    made = http.post("/v1/keys", json={"role": "admin"}, headers=own.headers("admin"))
    assert made.status_code == 201, made.text
    gone = http.delete(f"/v1/keys/{made.json()['id']}", headers=own.headers("admin"))
    assert gone.status_code == 204, gone.text
    key: str = made.json()["key"]
    return key


@pytest.fixture(scope="module")
def world(
    tmp_path_factory: pytest.TempPathFactory,
    database_factory,  # type: ignore[no-untyped-def]
    served: Served,  # noqa: F811
) -> Iterator[World]:
    tmp: Path = tmp_path_factory.mktemp("roles")
    settings = fast_settings(tmp / "var", database_factory(), job_lease_s=LEASE_S)
    migrate(settings)
    own, other = new_fleet(settings), new_fleet(settings)
    worker = make_worker(
        "roles",
        settings.data_dir,
        settings.resolved_database_url,
        tmp,
        extra_env={"NAVLOC_JOB_LEASE_S": str(LEASE_S)},
    )
    with (
        serve_in_thread(create_app(settings)) as url,
        httpx.Client(base_url=url, timeout=60) as http,
    ):
        area = http.post(
            "/v1/areas", json={"name": "block", "bounds": BOUNDS}, headers=own.headers("admin")
        )
        assert area.status_code == 201, area.text
        area_id = area.json()["id"]
        drive_ids = upload_drives(http, own, settings)
        worker.start()
        try:  # stopped also when it never gets ready: a slow start must not leak a worker
            worker.wait_ready()
            job = _build_map(http, own, area_id)
        finally:
            # From here on no job runs, so the jobs the calls queue stay queued.
            worker.stop()
        assert job["status"] == "succeeded", job
        proposals = http.get(
            f"/v1/areas/{area_id}/node-proposals", headers=own.headers("admin")
        ).json()
        node_id = next(
            p["node_id"] for p in proposals if _near(p["lat"], p["lon"], CORNERS["C"], 10)
        )
        lat, lon = LocalFrame(*ORIGIN).to_wgs84(150.0, -LANE_M)
        upload = tus.create(http, own.headers(), drive_ids[0], "gps", b"x" * 20)
        assert upload.status_code == 201, upload.text
        [version] = http.get(f"/v1/areas/{area_id}/maps", headers=own.headers("admin")).json()
        world = World(
            http=http,
            settings=settings,
            own=own,
            other=other,
            revoked_key=_revoked_admin_key(http, own),
            drive_id=drive_ids[0],
            upload_id=upload.headers["Location"].rsplit("/", 1)[-1],
            area_id=area_id,
            job_id=job["id"],
            node_id=node_id,
            route_from=f"{float(lat)},{float(lon)}",
            map_version_id=version["id"],
        )
        world.model_id = world.new_model()
        _serve(world, served)
        yield world


def _callers(world: World) -> Iterator[tuple[str, Caller, Role | None, str | None]]:
    """(label, caller, role, key) for everyone who calls each operation."""
    yield "no key", Caller.no_key, None, None
    yield "revoked admin key", Caller.revoked, None, world.revoked_key
    for role in Role:
        yield f"own {role.value}", Caller.own, role, getattr(world.own, role.value)
        yield f"other {role.value}", Caller.other, role, getattr(world.other, role.value)


def _send(http: httpx.Client, request: Request, key: str | None) -> httpx.Response:
    headers = dict(request.headers)
    if key is not None:
        headers["Authorization"] = f"Bearer {key}"
    return http.request(
        request.method,
        request.url,
        headers=headers,
        json=request.json,
        content=request.content,
        params=request.params,
        files=request.files,
        data=request.data,
    )


def _code_fits(code: str, status: int, caller: Caller) -> bool:
    """The refusal is the one the table means: the key's, the role's, or the object's."""
    if status == 401:
        return code == ("missing_api_key" if caller is Caller.no_key else "invalid_api_key")
    if status == 403:
        return code == "forbidden_role"
    # The object's own "not found" (drive_not_found, ...), not a path no route matches.
    return status == 404 and code.endswith("_not_found") and code != "not_found"


def _declared_media(method: str, path: str, status: int) -> set[str]:
    response = DOCUMENT["paths"][path][method.lower()]["responses"][str(status)]
    return set(response.get("content", {}))


def _declared_success(method: str, path: str) -> set[int]:
    responses = DOCUMENT["paths"][path][method.lower()]["responses"]
    return {int(s) for s in responses if s.isdigit() and 200 <= int(s) < 300}


@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_every_caller_gets_what_the_table_says(
    world: World, method: str, path: str, record_property: Callable[[str, object], None]
) -> None:
    access: Access | None = ACCESS.get((method, path))
    assert access is not None, (
        f"{method} {path} is not in app.access.ACCESS: add who may call it, and a recipe for a "
        "well-formed request to RECIPES in tests/app/test_roles.py"
    )
    recipe = RECIPES.get((method, path))
    assert recipe is not None, f"add a well-formed request for {method} {path} to RECIPES"
    assert access.ok in _declared_success(method, path), (method, path, access.ok)

    wrong = []
    callers = list(_callers(world))  # counted, then called
    record_property("cells", len(callers))  # bench/harden.py sums them over the routes
    for label, caller, role, key in callers:
        want = expected_status(access, caller, role)
        resp = _send(world.http, recipe(world), key)
        if resp.status_code != want:
            wrong.append(f"{label}: got {resp.status_code}, table says {want}: {resp.text[:300]}")
            continue
        if want < 300 and resp.content:
            media = resp.headers["content-type"].split(";")[0].strip()
            assert media in _declared_media(method, path, want), (label, media)
        if want >= 400:
            assert resp.headers["content-type"].startswith(PROBLEM_CT), (label, resp.headers)
            if method != "HEAD":
                body = resp.json()
                assert body["status"] == want, (label, resp.text)
                assert _code_fits(body["code"], want, caller), (label, resp.text)
    record_property("wrong", len(wrong))
    assert not wrong, f"{method} {path}:\n" + "\n".join(wrong)


def test_the_table_has_no_row_the_document_lacks() -> None:
    stale = set(ACCESS) - set(OPERATIONS)
    assert not stale, f"rows of app.access.ACCESS for operations that no longer exist: {stale}"
    assert not set(RECIPES) - set(OPERATIONS), set(RECIPES) - set(OPERATIONS)


def test_another_fleets_objects_are_404_never_403() -> None:
    """The policy itself: a key of another fleet that may call an operation never learns
    whether the object exists; a 403 only ever depends on the role."""
    for (method, path), access in ACCESS.items():
        for role in Role:
            other = expected_status(access, Caller.other, role)
            if access.names_fleet_object and role in access.roles:
                assert other == 404, (method, path, role)
            assert other != 403 or role not in access.roles, (method, path, role)
