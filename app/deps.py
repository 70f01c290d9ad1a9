"""Request dependencies as Annotated aliases: session, storage, settings and the caller."""

from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import Depends, Header, Request
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from app.auth import Principal, PrincipalCache, authenticate, check_role
from app.config import Settings
from app.db import session_scope
from app.jobs import JobQueue
from app.models import Role
from app.storage import Storage


# The app-state lookups are `async def` on purpose: FastAPI runs a plain `def` dependency in
# its thread pool, and these do no I/O, so each would cost a thread hop per request for nothing
# (bench/serve.py found ~7 hops around a 3 ms forward pass).
async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_storage(request: Request) -> Storage:
    storage: Storage = request.app.state.storage
    return storage


async def get_sessionmaker(request: Request) -> sessionmaker[Session]:
    factory: sessionmaker[Session] = request.app.state.sessionmaker
    return factory


def get_session(request: Request) -> Iterator[Session]:
    """One transaction per request: commit on success, roll back on error (DESIGN.md #5).

    A plain generator: its commit blocks on the database, so it runs in the thread pool."""
    factory: sessionmaker[Session] = request.app.state.sessionmaker
    with session_scope(factory) as session:
        yield session


# scope="function": the commit runs before the response is sent, so a client that got its 201
# can never race a commit that has not happened yet (or that then fails).
SessionDep = Annotated[Session, Depends(get_session, scope="function")]
StorageDep = Annotated[Storage, Depends(get_storage)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


async def get_jobs(request: Request) -> JobQueue:
    jobs: JobQueue = request.app.state.jobs
    return jobs


JobsDep = Annotated[JobQueue, Depends(get_jobs)]
SessionFactoryDep = Annotated[sessionmaker[Session], Depends(get_sessionmaker)]


def _bearer(authorization: str | None, x_api_key: str | None) -> str | None:
    if x_api_key:
        return x_api_key.strip()
    if authorization and authorization.lower().startswith("bearer "):
        return authorization[7:].strip()
    return None


class RequireRole:
    """Declares which roles may call a route; admin may call every route of its fleet.

    The route-walk test reads `roles` off each route's dependencies, so every protected
    route must use exactly one of these.
    """

    def __init__(self, *roles: Role) -> None:
        self.roles = frozenset({*roles, Role.admin})

    async def __call__(
        self,
        request: Request,
        factory: SessionFactoryDep,
        authorization: Annotated[str | None, Header(include_in_schema=False)] = None,
        x_api_key: Annotated[str | None, Header(include_in_schema=False)] = None,
    ) -> Principal:
        # `async def`: a key seen in the last seconds is answered from the app's
        # PrincipalCache, on the event loop; only a lookup goes to the thread pool.
        token = _bearer(authorization, x_api_key)
        cache = principals_of(request.app)
        principal = cache.get(token) if token else None
        if principal is None:
            principal = await run_in_threadpool(_authenticate, factory, token)
            if token:
                cache.put(token, principal)
        check_role(principal, self.roles)
        return principal


def _authenticate(factory: sessionmaker[Session], token: str | None) -> Principal:
    # Its own short transaction: a long streaming PATCH must not hold the key row's write.
    with session_scope(factory) as session:
        return authenticate(session, token)


def principals_of(app: Any) -> PrincipalCache:
    cache: PrincipalCache = app.state.principals
    return cache


DeviceAuth = Annotated[Principal, Depends(RequireRole(Role.device))]
DriverAuth = Annotated[Principal, Depends(RequireRole(Role.driver))]
AdminAuth = Annotated[Principal, Depends(RequireRole(Role.admin))]
AnyAuth = Annotated[Principal, Depends(RequireRole(Role.device, Role.driver))]
