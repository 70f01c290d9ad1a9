"""Raw tus requests with httpx, for tests that need to see each status code."""

import base64
import hashlib
from typing import Any

import httpx

TUS = {"Tus-Resumable": "1.0.0"}
PROBLEM_CT = "application/problem+json"
_MISSING = object()


def assert_problem(
    resp: httpx.Response, status: int, code: str, field: object = _MISSING
) -> dict[str, Any]:
    """An RFC 9457 problem with this status and code (and field, when given)."""
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM_CT), resp.headers
    body: dict[str, Any] = resp.json()
    assert body["status"] == status
    assert body["code"] == code, body
    if field is not _MISSING:
        assert body.get("field") == field, body
    return body


def metadata(**values: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in values.items())


def create(
    http: httpx.Client,
    headers: dict[str, str],
    drive_id: str,
    kind: str,
    data: bytes,
    filename: str = "file.bin",
    sha256: str | None = None,
) -> httpx.Response:
    meta = metadata(
        drive_id=drive_id,
        kind=kind,
        filename=filename,
        sha256=sha256 or hashlib.sha256(data).hexdigest(),
    )
    return http.post(
        "/v1/uploads",
        headers={**headers, **TUS, "Upload-Length": str(len(data)), "Upload-Metadata": meta},
    )


def patch(
    http: httpx.Client, headers: dict[str, str], url: str, offset: int, body: bytes
) -> httpx.Response:
    return http.patch(
        url,
        headers={
            **headers,
            **TUS,
            "Upload-Offset": str(offset),
            "Content-Type": "application/offset+octet-stream",
        },
        content=body,
    )


def upload(
    http: httpx.Client,
    headers: dict[str, str],
    drive_id: str,
    kind: str,
    data: bytes,
    filename: str = "file.bin",
    sha256: str | None = None,
) -> httpx.Response:
    """Create and send the whole file in one PATCH; returns the final PATCH's response."""
    created = create(http, headers, drive_id, kind, data, filename, sha256)
    assert created.status_code == 201, created.text
    return patch(http, headers, created.headers["Location"], 0, data)
