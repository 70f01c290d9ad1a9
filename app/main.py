"""create_app(): lifespan (engine, storage, sweeper), routers and problem+json errors; `app`,
the instance `uvicorn app.main:app` serves."""

import asyncio
import contextlib
import gc
import logging
from collections.abc import AsyncIterator, Iterator, Sequence
from contextlib import asynccontextmanager
from importlib.metadata import version

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware
from fastapi.routing import APIRoute
from starlette.routing import BaseRoute

from app.access import install_problem_openapi
from app.auth import PrincipalCache
from app.config import Settings
from app.db import make_engine, make_sessionmaker
from app.errors import install_problem_handlers
from app.jobs import JobQueue, make_celery
from app.request_guard import ControlCharacterGuard
from app.routes import (
    areas,
    audit,
    drives,
    fleet,
    health,
    jobs,
    keys,
    localize,
    models,
    navigate,
    stream,
    uploads,
)
from app.runtime import MapCache
from app.runtime.models import ModelCache
from app.runtime.service import Runtime
from app.runtime.sessions import session_store
from app.storage import storage_from_settings
from app.sweep import sweep_expired_uploads
from app.tus import TUS_EXPOSED_HEADERS, TusHeadersMiddleware

log = logging.getLogger(__name__)

# Routes callable without a key: health for load balancers, tus OPTIONS for capability
# discovery (it reveals only server limits), and the API docs.
PUBLIC_ROUTES = frozenset(
    {
        ("GET", "/v1/health"),
        ("OPTIONS", "/v1/uploads"),
        ("OPTIONS", "/v1/uploads/{upload_id}"),
        ("GET", "/openapi.json"),
        ("GET", "/docs"),
        ("HEAD", "/docs"),
        ("GET", "/docs/oauth2-redirect"),
        ("GET", "/redoc"),
        ("HEAD", "/openapi.json"),
        ("HEAD", "/docs/oauth2-redirect"),
        ("HEAD", "/redoc"),
    }
)


async def _sweep_forever(app: FastAPI, interval_s: float) -> None:
    settings: Settings = app.state.settings
    while True:
        await asyncio.sleep(interval_s)
        try:
            await run_in_threadpool(
                sweep_expired_uploads, app.state.sessionmaker, settings.resolved_upload_dir
            )
        except Exception:
            log.exception("upload sweep failed")


_imports_frozen = False


def _freeze_imports() -> None:
    """Move what the process imported (torch, numpy, SQLAlchemy: ~10^5 objects) out of the
    collector's reach, once per process: it lives as long as the process, and rescanning it on
    every full collection, which a stream of request messages triggers, cost ~20 % of a
    1 GiB upload's server CPU (bench/ingest.py: 4.1-4.4 s -> 3.4-3.5 s). Only the first app
    freezes, so an app created and dropped later (tests) is still collected."""
    global _imports_frozen
    if not _imports_frozen:
        gc.collect()
        gc.freeze()
        _imports_frozen = True


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    settings.resolved_upload_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.resolved_database_url)
    app.state.engine = engine
    app.state.sessionmaker = make_sessionmaker(engine)
    app.state.storage = storage_from_settings(settings)
    app.state.jobs = JobQueue(settings, app.state.sessionmaker, make_celery(settings))
    app.state.maps = MapCache(app.state.storage)
    app.state.runtime = Runtime(
        app.state.maps,
        ModelCache(app.state.storage, settings.data_dir / "models", settings.inference_backend),
        session_store(settings.cache_url),
    )
    sweeper = asyncio.create_task(_sweep_forever(app, settings.sweep_interval_s))
    _freeze_imports()
    try:
        yield
    finally:
        sweeper.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sweeper
        engine.dispose()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    app = FastAPI(
        title="navloc",
        version=version("navloc"),
        summary="Drive ingestion, maps, training and guidance from a phone camera.",
        lifespan=_lifespan,
    )
    app.state.settings = settings
    app.state.principals = PrincipalCache()
    install_problem_handlers(app)
    app.add_middleware(ControlCharacterGuard)  # inside Tus: its 404s carry Tus-Resumable too
    app.add_middleware(TusHeadersMiddleware)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["*"],
            allow_headers=["*"],
            expose_headers=TUS_EXPOSED_HEADERS,
        )
    for module in (health, keys, drives, uploads, jobs, areas, models, localize, navigate, stream):
        app.include_router(module.router)
    app.include_router(fleet.router)
    app.include_router(audit.router)
    app.include_router(drives.devices)
    install_problem_openapi(app, iter_api_routes(app.routes))
    return app


def iter_api_routes(routes: Sequence[BaseRoute]) -> Iterator[APIRoute]:
    """Every APIRoute, also those inside included routers (FastAPI >= 0.16x nests them).

    Our routers carry their full prefix themselves and are included without one, so each
    route's `path` is the path clients call.
    """
    for route in routes:
        if isinstance(route, APIRoute):
            yield route
        nested = getattr(route, "original_router", None)
        if nested is not None:
            yield from iter_api_routes(nested.routes)


# `uvicorn app.main:app`, FastAPI's conventional entry point: settings from the environment,
# like `navloc serve`. Building it is cheap and touches no database or disk (the lifespan
# does, when a server starts it). No `import app.<module>` may follow this line: it would
# rebind `app` to the package, and every request would answer 500.
app = create_app()
