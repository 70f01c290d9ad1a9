"""The API fuzzed from its own OpenAPI document (issue 19, part 1).

Schemathesis generates requests for every operation the served /openapi.json declares, valid
and invalid, and sends them to the app on uvicorn on a real port with no key and with a key of
each role. Every response must be declared (status, content type, body schema, headers), no
response may be a 5xx, and every 4xx must be the project's problem+json with a code, a detail
and a fix. Path ids are drawn from the fuzzer's values and from real objects of the caller's
fleet (a drive, an upload, an area, a job), so requests also reach past the 404s.

NAVLOC_FUZZ_EXAMPLES sets the examples per operation and caller: small in CI (the default keeps
this file within ~3 minutes on 2 cores), larger and with fresh random cases
(NAVLOC_FUZZ_RANDOM=1) in `make fuzz`.
"""

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from schemathesis.checks import CheckContext, not_a_server_error
from schemathesis.core.transport import Response
from schemathesis.generation.case import Case
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    missing_required_header,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
    unsupported_method,
)

from app.config import Settings
from app.db import migrate
from app.main import create_app
from app.models import Role
from app.server import serve_in_thread
from app.tus import TUS_VERSION
from tests import tus_helpers as tus
from tests.conftest import drive_body, make_settings, new_fleet

FUZZ_EXAMPLES = int(os.environ.get("NAVLOC_FUZZ_EXAMPLES", "8"))
# CI replays the same cases every run; `make fuzz` draws new ones each time.
FUZZ_RANDOM = os.environ.get("NAVLOC_FUZZ_RANDOM", "") == "1"
CALLERS = ["none", *(r.value for r in Role)]
PROBLEM_CT = "application/problem+json"


@dataclass(frozen=True)
class World:
    """The served app and, per role, a key of one fleet plus real ids of that fleet."""

    base_url: str
    keys: dict[str, str]
    ids: dict[str, list[str]]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, database_factory) -> Iterator[World]:  # type: ignore[no-untyped-def]
    settings: Settings = make_settings(tmp_path_factory.mktemp("fuzz"), database_factory())
    migrate(settings)
    fleet = new_fleet(settings)
    with (
        serve_in_thread(create_app(settings)) as url,
        httpx.Client(base_url=url, timeout=60) as http,
    ):
        admin, device = fleet.headers("admin"), fleet.headers("device")
        drive = http.post("/v1/drives", json=drive_body(), headers=device)
        assert drive.status_code == 201, drive.text
        drive_id = drive.json()["id"]
        created = tus.create(http, device, drive_id, "gps", b"t,lat,lon\n" * 10, "a.csv")
        assert created.status_code == 201, created.text
        upload_id = created.headers["Location"].rsplit("/", 1)[-1]
        bounds = {"min_lat": 60.16, "min_lon": 24.92, "max_lat": 60.18, "max_lon": 24.96}
        area = http.post("/v1/areas", json={"name": "fuzz", "bounds": bounds}, headers=admin)
        assert area.status_code == 201, area.text
        area_id = area.json()["id"]
        job = http.post(f"/v1/areas/{area_id}/maps", headers=admin)
        assert job.status_code == 202, job.text
        yield World(
            base_url=url,
            keys={"admin": fleet.admin, "device": fleet.device, "driver": fleet.driver},
            ids={
                "drive_id": [drive_id],
                "upload_id": [upload_id],
                "area_id": [area_id],
                "job_id": [job.json()["id"]],
            },
        )


# The document the app serves (tests/app/test_openapi.py keeps the committed copy equal to it).
schema = schemathesis.openapi.from_dict(create_app(Settings()).openapi())


def problem_shape(ctx: CheckContext, response: Response, case: Case) -> bool | None:
    """Every 4xx is RFC 9457 problem+json with the project's code, detail and fix."""
    if not 400 <= response.status_code < 500:
        return None
    content_type = response.headers.get("content-type", [""])[0]
    assert content_type.startswith(PROBLEM_CT), f"4xx with content type {content_type!r}"
    if case.method.upper() == "HEAD":
        return True  # HEAD answers carry no body
    body = response.json()
    assert isinstance(body, dict), body
    for name in ("code", "detail", "fix"):
        assert isinstance(body.get(name), str) and body[name], f"4xx without {name}: {body}"
    assert body.get("status") == response.status_code, body
    return True


CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    response_headers_conformance,
    negative_data_rejection,
    missing_required_header,
    unsupported_method,
    problem_shape,
]


@pytest.mark.parametrize("caller", CALLERS)
@schema.parametrize()
@schema.given(data=st.data())
@settings(
    max_examples=FUZZ_EXAMPLES,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=not FUZZ_RANDOM,
    database=None,
)
def test_fuzzed_api(
    case: Case,
    data: st.DataObject,
    caller: str,
    world: World,
    record_property: Callable[[str, object], None],
) -> None:
    for name in list(case.path_parameters or {}):
        known = world.ids.get(name)
        if known and data.draw(st.booleans(), label=f"real {name}"):
            case.path_parameters[name] = data.draw(st.sampled_from(known))
    # The tus routes refuse anything but this version first (412); half the time send it, so
    # the fuzzed lengths, offsets, metadata and checksums get past that check.
    speaks_tus = case.headers is not None and "Tus-Resumable" in case.headers
    if speaks_tus and data.draw(st.booleans(), label="real Tus-Resumable"):
        case.headers["Tus-Resumable"] = TUS_VERSION
    headers = {} if caller == "none" else {"Authorization": f"Bearer {world.keys[caller]}"}
    # Each case's status, or what it broke, goes to the junit report bench/harden.py reads.
    try:
        response = case.call_and_validate(base_url=world.base_url, headers=headers, checks=CHECKS)
    except Exception as exc:
        record_property("violation", str(exc)[:300])
        raise
    record_property("status", response.status_code)
