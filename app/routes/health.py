"""/v1/health: liveness and database reachability; public, for load balancers."""

from importlib.metadata import version

from fastapi import APIRouter
from sqlalchemy import text
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from app.db import session_scope
from app.deps import SessionFactoryDep
from app.schemas import Health

router = APIRouter(prefix="/v1", tags=["health"])

# Read once: importlib.metadata parses the package's METADATA file on every call, which was
# a third of this route's CPU.
VERSION = version("navloc")


def _ping(factory: sessionmaker[Session]) -> None:
    with session_scope(factory) as session:
        session.execute(text("SELECT 1"))


@router.get("/health", response_model=Health, summary="Service health (no key needed)")
async def health(factory: SessionFactoryDep) -> Health:
    # One thread-pool hop for the query (a SessionDep and a plain def would take two).
    await run_in_threadpool(_ping, factory)
    return Health(status="ok", database="ok", version=VERSION)
