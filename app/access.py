"""Who may call what: the access table of every operation, and the problems each declares.

ACCESS is the policy, written by hand next to the routes: for each operation, the roles that
may call it, the status a permitted caller gets, and whether the request names objects of the
caller's fleet. tests/app/test_roles.py calls every operation of the OpenAPI document as every
kind of caller and compares each answer with expected_status(); an operation missing here fails
that test, so a new route cannot escape it. It is deliberately not derived from the routes'
RequireRole dependencies: it is what those must implement.

declare_problem_responses() makes the OpenAPI document honest about the problems every route
shares (issue 19): 401 and 403 where a key is needed, 404 where the path names something, 422
where anything is validated, 400 where a JSON body may not parse, 429 (with Retry-After)
where a per-key rate limit applies (app.ratelimit), all as problem+json.
"""

import enum
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute

from app.deps import RequireRole
from app.errors import PROBLEM_SCHEMA, ProblemRead, problem_response_doc
from app.models import Role
from app.ratelimit import RATE_LIMIT_DEPENDENCIES, RATE_LIMITED_RESPONSE

DEVICE = frozenset({Role.device, Role.admin})
DRIVER = frozenset({Role.driver, Role.admin})
ADMIN = frozenset({Role.admin})
ANY_ROLE = frozenset(Role)
PUBLIC: frozenset[Role] = frozenset()


@dataclass(frozen=True)
class Access:
    """One operation's policy.

    roles: the roles that may call it; empty means public (no key is read at all).
    ok: the status a permitted caller of the owning fleet gets for a well-formed request.
    names_fleet_object: the request names an object (a path id, the drive in Upload-Metadata,
        the area of a frame) that belongs to one fleet; a permitted key of another fleet gets
        404, never 403, so the object's existence does not leak.
    """

    roles: frozenset[Role]
    ok: int
    names_fleet_object: bool = False

    def __post_init__(self) -> None:
        if not 200 <= self.ok < 300:
            raise ValueError(f"ok must be a 2xx status, not {self.ok}")
        if not self.roles and self.names_fleet_object:
            raise ValueError("a public operation cannot be scoped to a fleet")


class Caller(enum.StrEnum):
    """Who calls, relative to the fleet that owns the objects the request names."""

    no_key = "no_key"
    revoked = "revoked"
    own = "own"  # a key of the owning fleet
    other = "other"  # a key of another fleet


# (METHOD, path as in the OpenAPI document) -> policy.
ACCESS: dict[tuple[str, str], Access] = {
    ("GET", "/v1/health"): Access(PUBLIC, 200),
    ("GET", "/v1/me"): Access(ANY_ROLE, 200),
    ("GET", "/v1/fleet/settings"): Access(ADMIN, 200),
    ("PATCH", "/v1/fleet/settings"): Access(ADMIN, 200),
    ("POST", "/v1/keys"): Access(ADMIN, 201),
    ("GET", "/v1/keys"): Access(ADMIN, 200),
    ("DELETE", "/v1/keys/{key_id}"): Access(ADMIN, 204, True),
    ("POST", "/v1/drives"): Access(DEVICE, 201),
    ("GET", "/v1/drives"): Access(DEVICE, 200),
    ("GET", "/v1/drives/{drive_id}"): Access(DEVICE, 200, True),
    ("DELETE", "/v1/drives/{drive_id}"): Access(ADMIN, 204, True),
    ("DELETE", "/v1/devices/{device_id}/drives"): Access(ADMIN, 200, True),
    ("GET", "/v1/audit"): Access(ADMIN, 200),
    ("GET", "/v1/drives/{drive_id}/annotation"): Access(DEVICE, 200, True),
    ("GET", "/v1/drives/{drive_id}/annotation/{name}"): Access(DEVICE, 200, True),
    ("GET", "/v1/drives/{drive_id}/labels"): Access(DEVICE, 200, True),
    ("OPTIONS", "/v1/uploads"): Access(PUBLIC, 204),
    ("POST", "/v1/uploads"): Access(DEVICE, 201, True),  # names its drive in the metadata
    ("OPTIONS", "/v1/uploads/{upload_id}"): Access(PUBLIC, 204),
    ("HEAD", "/v1/uploads/{upload_id}"): Access(DEVICE, 200, True),
    ("GET", "/v1/uploads/{upload_id}"): Access(DEVICE, 200, True),
    ("PATCH", "/v1/uploads/{upload_id}"): Access(DEVICE, 204, True),
    ("DELETE", "/v1/uploads/{upload_id}"): Access(DEVICE, 204, True),
    ("GET", "/v1/jobs"): Access(ADMIN, 200),
    ("GET", "/v1/jobs/{job_id}"): Access(ADMIN, 200, True),
    ("POST", "/v1/jobs/{job_id}/cancel"): Access(ADMIN, 200, True),
    ("POST", "/v1/jobs/{job_id}/retry"): Access(ADMIN, 200, True),
    ("POST", "/v1/areas"): Access(ADMIN, 201),
    ("GET", "/v1/areas"): Access(DRIVER, 200),
    ("GET", "/v1/areas/{area_id}"): Access(DRIVER, 200, True),
    ("GET", "/v1/areas/{area_id}/nodes"): Access(DRIVER, 200, True),
    ("PUT", "/v1/areas/{area_id}/nodes"): Access(ADMIN, 200, True),
    ("GET", "/v1/areas/{area_id}/node-proposals"): Access(ADMIN, 200, True),
    ("POST", "/v1/areas/{area_id}/node-proposals/accept"): Access(ADMIN, 200, True),
    ("POST", "/v1/areas/{area_id}/maps"): Access(ADMIN, 202, True),
    ("GET", "/v1/areas/{area_id}/maps"): Access(DRIVER, 200, True),
    ("GET", "/v1/areas/{area_id}/maps/{version}"): Access(DRIVER, 200, True),
    ("POST", "/v1/areas/{area_id}/maps/{version}/activate"): Access(ADMIN, 200, True),
    ("GET", "/v1/areas/{area_id}/maps/{version}/{name}"): Access(DRIVER, 200, True),
    ("GET", "/v1/areas/{area_id}/route"): Access(DRIVER, 200, True),
    ("POST", "/v1/areas/{area_id}/collection-plan"): Access(ADMIN, 200, True),
    ("POST", "/v1/areas/{area_id}/train"): Access(ADMIN, 202, True),
    ("GET", "/v1/models"): Access(DRIVER, 200),
    ("GET", "/v1/models/{model_id}"): Access(DRIVER, 200, True),
    ("POST", "/v1/models/{model_id}/promote"): Access(ADMIN, 200, True),
    ("POST", "/v1/models/{model_id}/rollback"): Access(ADMIN, 200, True),
    ("GET", "/v1/models/{model_id}/onnx"): Access(DRIVER, 200, True),
    # Both name their area in the form: another fleet's area is a 404.
    ("POST", "/v1/localize"): Access(DRIVER, 200, True),
    ("POST", "/v1/navigate"): Access(DRIVER, 200, True),
}

# WebSocket routes (absent from the OpenAPI document, so not in ACCESS): path -> the roles
# that may open them. app/routes/stream.py enforces it; tests/app/test_stream.py checks it
# (another fleet's area closes the socket with area_not_found, as ACCESS's 404).
STREAMS: dict[str, frozenset[Role]] = {"/v1/stream": DRIVER}


def expected_status(access: Access, caller: Caller, role: Role | None) -> int:
    """The status the policy promises `caller` (with a key of `role`, if it has a key)."""
    if not access.roles:
        return access.ok
    if caller in (Caller.no_key, Caller.revoked) or role is None:
        return 401
    if role not in access.roles:
        # The role is refused whatever the request names, so this 403 leaks nothing.
        return 403
    if caller is Caller.other and access.names_fleet_object:
        return 404
    return access.ok


def _dependants(dependant: Dependant) -> Iterator[Dependant]:
    yield dependant
    for sub in dependant.dependencies:
        yield from _dependants(sub)


def _needs_key(route: APIRoute) -> bool:
    return any(isinstance(d.call, RequireRole) for d in _dependants(route.dependant))


def _rate_limited(route: APIRoute) -> bool:
    # By identity: a dependency's callable may be an unhashable instance.
    calls = [d.call for d in _dependants(route.dependant)]
    return any(call is limit for call in calls for limit in RATE_LIMIT_DEPENDENCIES)


def _validates_input(route: APIRoute) -> bool:
    """Mirrors FastAPI's own rule for adding a 422 (any parameter or body, hidden or not)."""
    return any(
        d.path_params or d.query_params or d.header_params or d.cookie_params or d.body_params
        for d in _dependants(route.dependant)
    )


def declare_problem_responses(routes: Iterable[APIRoute]) -> None:
    """Add the shared problems to each route's `responses` (before the document is built).

    A route's own declarations (app.errors.problems) are kept; 422 replaces FastAPI's
    default, whose body (HTTPValidationError) is not what the app sends."""
    for route in routes:
        shared: list[int] = []
        if _needs_key(route):
            shared += [401, 403]
        if route.param_convertors:  # a path that names something may name nothing
            shared.append(404)
        if _validates_input(route):
            shared.append(422)
        if route.body_field is not None:
            shared.append(400)  # a body that is not even JSON (FastAPI's "error parsing the body")
        # A copy: routes may share one `responses` dict (a module constant), and each gets
        # only its own shared problems.
        limited: dict[int | str, dict[str, Any]] = (
            {429: RATE_LIMITED_RESPONSE} if _rate_limited(route) else {}
        )
        route.responses = {
            **{status: problem_response_doc(status) for status in shared},
            **limited,
            **route.responses,
        }


def install_problem_openapi(app: FastAPI, routes: Iterable[APIRoute]) -> None:
    """Declare the shared problems and put the Problem schema into the document."""
    declare_problem_responses(routes)
    build: Callable[[], dict[str, Any]] = app.openapi

    def openapi() -> dict[str, Any]:
        doc = app.openapi_schema
        if doc is None:
            doc = build()  # FastAPI's own: builds the document and caches it on the app
            schemas = doc.setdefault("components", {}).setdefault("schemas", {})
            problem = ProblemRead.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(problem.pop("$defs", {}))
            schemas[PROBLEM_SCHEMA] = problem
        return doc

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented extension point
