"""A NUL byte in any path or query parameter gets a clear 4xx, on every operation (issue 19).

SQLite stores NUL in text, PostgreSQL refuses it ("A string literal cannot contain NUL"), so
an id or a filter holding one used to reach the database and come back as a 500 on Postgres
only. No id or filter value of ours ever holds a control character: such a request names
nothing (404 for a path id) or is malformed (422 for a query value). Run on both databases.
"""

import re
from typing import Any

import httpx
import pytest

from app.config import Settings
from app.main import create_app
from tests.conftest import FleetKeys, drive_body

DOCUMENT: dict[str, Any] = create_app(Settings()).openapi()
NUL = "%00"


def _operations() -> list[tuple[str, str, dict[str, Any]]]:
    found = []
    for path, item in DOCUMENT["paths"].items():
        for method, op in item.items():
            if method in ("get", "delete", "post", "put", "patch", "head"):
                found.append((method.upper(), path, op))
    return sorted(found, key=lambda t: (t[1], t[0]))


def _string_query_params(op: dict[str, Any]) -> list[str]:
    names = []
    for param in op.get("parameters", []):
        schema = param.get("schema", {})
        types = {schema.get("type")} | {s.get("type") for s in schema.get("anyOf", [])}
        if param["in"] == "query" and "string" in types:
            names.append(param["name"])
    return names


CASES = [
    pytest.param(method, path, op, id=f"{method} {path}")
    for method, path, op in _operations()
    if "{" in path or _string_query_params(op)
]


@pytest.mark.parametrize(("method", "path", "op"), CASES)
def test_nul_in_parameters_is_a_clear_4xx(
    http: httpx.Client, fleet: FleetKeys, method: str, path: str, op: dict[str, Any]
) -> None:
    headers = fleet.headers("admin")
    urls = []
    if "{" in path:
        urls.append(re.sub(r"\{[^}]+\}", f"x{NUL}y", path))
    filled = re.sub(r"\{[^}]+\}", "0" * 32, path)
    urls += [f"{filled}?{name}=a{NUL}b" for name in _string_query_params(op)]
    for url in urls:
        # Bodies are left out: the parameters are checked first, whatever the body.
        response = http.request(method, url, headers=headers)
        assert 400 <= response.status_code < 500, (url, response.status_code, response.text)
        if method != "HEAD":
            assert response.headers["content-type"].startswith("application/problem+json"), url


BODIES = [
    ("/v1/drives", "device", drive_body(device_id="phone\x00one"), "device_id"),
    ("/v1/drives", "device", drive_body(labels={"city": "hel\x00sinki"}), "labels"),
    ("/v1/keys", "admin", {"role": "driver", "name": "night\x00shift"}, "name"),
]


@pytest.mark.parametrize(("path", "role", "body", "field"), BODIES)
def test_nul_in_a_body_is_a_422_naming_the_field_and_stores_nothing(
    http: httpx.Client, fleet: FleetKeys, path: str, role: str, body: dict[str, Any], field: str
) -> None:
    before = http.get(path, headers=fleet.headers(role)).json()
    response = http.post(path, json=body, headers=fleet.headers(role))
    assert response.status_code == 422, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    problem = response.json()
    assert field in problem["field"] and problem["fix"]
    assert http.get(path, headers=fleet.headers(role)).json() == before
