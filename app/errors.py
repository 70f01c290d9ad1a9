"""RFC 9457 problem+json for every error a client can cause (DESIGN.md convention 8)."""

import logging
from collections.abc import Mapping
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from sqlalchemy.exc import DBAPIError
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger(__name__)

PROBLEM_MEDIA_TYPE = "application/problem+json"
PROBLEM_BASE = "https://navloc.dev/problems/"
PROBLEM_SCHEMA = "Problem"


class FieldErrorRead(BaseModel):
    field: str = Field(description="Where: location and name, dotted (body.camera.fps).")
    message: str


class ProblemRead(BaseModel):
    """The body of every 4xx (RFC 9457 problem+json with the project's code and fix)."""

    type: str
    title: str
    status: int
    detail: str = Field(description="What is wrong, for people.")
    instance: str = Field(description="The request path.")
    code: str = Field(description="Stable machine-readable code, e.g. drive_not_found.")
    fix: str = Field(description="What to change so the request succeeds.")
    field: str | None = Field(None, description="The header, parameter or body field at fault.")
    errors: list[FieldErrorRead] | None = Field(None, description="Each invalid field (422).")


# Why a status may answer, for the OpenAPI document; a route declares its own with problems().
PROBLEM_DESCRIPTIONS = {
    400: "Malformed header, parameter or body",
    401: "No API key, or an unknown or revoked one",
    403: "The key's role may not call this operation",
    404: "No such object in the caller's fleet",
    409: "Conflicts with the object's current state",
    410: "The upload is gone (terminated, expired or rejected)",
    412: "Unsupported Tus-Resumable version",
    413: "Larger than the server accepts",
    415: "Unsupported file or media type",
    422: "A parameter or the body fails validation",
    423: "Another request holds the upload's lock",
    460: "The body does not match Upload-Checksum",
    507: "The server is out of storage; retry later",
}


def problem_response_doc(status: int) -> dict[str, Any]:
    """One OpenAPI response entry: problem+json with the Problem schema."""
    ref = {"$ref": f"#/components/schemas/{PROBLEM_SCHEMA}"}
    description = PROBLEM_DESCRIPTIONS.get(status, "Problem")
    return {"description": description, "content": {PROBLEM_MEDIA_TYPE: {"schema": ref}}}


def problems(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """`responses=` for a route decorator: the problems the route itself may answer.

    401/403 (keyed routes), 404 (routes with path parameters) and 422 (routes with
    parameters) are added to every route by app.access.declare_problem_responses."""
    return {status: problem_response_doc(status) for status in statuses}


class Problem(Exception):  # noqa: N818  (an RFC 9457 "problem", not an error kind)
    """A client-caused error: status, a short code, what is wrong (detail) and how to fix it."""

    def __init__(
        self,
        status: int,
        code: str,
        detail: str,
        *,
        fix: str = "",
        field: str | None = None,
        headers: Mapping[str, str] | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.code = code
        self.detail = detail
        self.fix = fix
        self.field = field
        self.headers = dict(headers or {})
        self.extra = dict(extra or {})

    def body(self, instance: str) -> dict[str, Any]:
        body: dict[str, Any] = {
            "type": PROBLEM_BASE + self.code,
            "title": self.code.replace("_", " "),
            "status": self.status,
            "detail": self.detail,
            "instance": instance,
            "code": self.code,
        }
        if self.field is not None:
            body["field"] = self.field
        if self.fix:
            body["fix"] = self.fix
        body.update(self.extra)
        return body


def problem_response(problem: Problem, instance: str) -> JSONResponse:
    return JSONResponse(
        problem.body(instance),
        status_code=problem.status,
        headers=problem.headers,
        media_type=PROBLEM_MEDIA_TYPE,
    )


def _validation_problem(exc: RequestValidationError) -> Problem:
    errors = []
    for err in exc.errors():
        loc = [str(p) for p in err.get("loc", ())]
        errors.append({"field": ".".join(loc), "message": err.get("msg", "")})
    first = errors[0] if errors else {"field": "", "message": "invalid request"}
    return Problem(
        422,
        "invalid_request",
        f"{first['field']}: {first['message']}",
        fix="Correct the named field(s) as described in `errors` and send the request again.",
        field=first["field"],
        extra={"errors": errors},
    )


_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    415: "unsupported_media_type",
}


def install_problem_handlers(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(exc, request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return problem_response(_validation_problem(exc), request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, "http_error")
        fix = (
            "Check the URL and method against /openapi.json."
            if exc.status_code in (404, 405)
            else "Correct the request as the detail says and send it again."
        )
        problem = Problem(
            exc.status_code, code, str(exc.detail), fix=fix, headers=dict(exc.headers or {})
        )
        return problem_response(problem, request.url.path)

    @app.exception_handler(DBAPIError)
    async def _database(request: Request, exc: DBAPIError) -> JSONResponse:
        problem = nul_text_problem(exc)
        if problem is None:
            return await _bug(request, exc)
        return problem_response(problem, request.url.path)

    @app.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> JSONResponse:
        # A 5xx is a bug (DESIGN.md); log it whole and tell the client nothing internal.
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        problem = Problem(500, "internal_error", "The server hit an internal error.")
        return problem_response(problem, request.url.path)


def holds_nul(value: Any) -> bool:
    """Whether a value (text, or JSON of texts) holds a NUL, which PostgreSQL cannot store."""
    # JSON columns arrive wrapped (psycopg's Json keeps the object in .obj).
    value = getattr(value, "obj", value)
    if isinstance(value, str):
        return "\x00" in value
    if isinstance(value, dict):
        return any(holds_nul(k) or holds_nul(v) for k, v in value.items())
    if isinstance(value, list | tuple):
        return any(holds_nul(v) for v in value)
    return False


def nul_text_problem(exc: DBAPIError) -> Problem | None:
    """PostgreSQL refuses NUL in text (SQLite stores it): a 422 naming the column, not a 500.

    Path and query values are refused before routing (app.request_guard); this catches what
    the bodies carry into any text column, so the answer is the same on both databases'
    contract: nothing is stored, and the client learns which value to fix.
    """
    if "NUL" not in str(exc.orig):
        return None
    params = exc.params if isinstance(exc.params, dict) else {}
    names = sorted(name for name, value in params.items() if holds_nul(value))
    field = names[0] if names else None
    return Problem(
        422,
        "nul_character",
        f"{field or 'a text value'} holds a NUL character, which no stored text may hold.",
        fix="Remove the NUL (0x00) characters from the value and send the request again.",
        field=field,
    )
