"""/v1/health: liveness and database reachability; public, for load balancers."""

from importlib.metadata import version

from fastapi import APIRouter
from sqlalchemy import text

from app.deps import SessionDep
from app.schemas import Health

router = APIRouter(prefix="/v1", tags=["health"])


@router.get("/health", response_model=Health, summary="Service health (no key needed)")
def health(session: SessionDep) -> Health:
    session.execute(text("SELECT 1"))
    return Health(status="ok", database="ok", version=version("navloc"))
