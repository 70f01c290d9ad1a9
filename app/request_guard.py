"""Refuse control characters in the request's path and query before any route reads them.

No id, name or filter value of ours holds a control character, and PostgreSQL cannot even
compare text with a NUL in it: the query fails with a DataError, which reached clients as a
500 on Postgres only (SQLite stores NUL). So such a request is answered here, the same on
both databases: a path that holds one names nothing (404), a query value that holds one is
malformed (422, naming the parameter).
"""

import re
from urllib.parse import parse_qsl

from starlette.types import ASGIApp, Receive, Scope, Send

from app.errors import Problem, problem_response

_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def _query_problem(query_string: bytes) -> Problem | None:
    for name, value in parse_qsl(query_string.decode("latin-1"), keep_blank_values=True):
        if _CONTROL.search(name) or _CONTROL.search(value):
            return Problem(
                422,
                "control_character_in_query",
                f"query parameter {name!r} holds a control character (NUL, newline, ...).",
                fix="Send ids and filter values as printed by the API, without control characters.",
                field=f"query.{name}",
            )
    return None


def _path_problem(path: str) -> Problem | None:
    if _CONTROL.search(path):
        return Problem(
            404,
            "not_found",
            "The path holds a control character (NUL, newline, ...); no object has such an id.",
            fix="Use an id exactly as the API returned it.",
        )
    return None


class ControlCharacterGuard:
    """ASGI middleware: HTTP requests only (a WebSocket checks its own messages)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            problem = _path_problem(scope["path"]) or _query_problem(scope["query_string"])
            if problem is not None:
                await problem_response(problem, scope["path"].replace("\x00", ""))(
                    scope, receive, send
                )
                return
        await self.app(scope, receive, send)
