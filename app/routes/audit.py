"""/v1/audit: the fleet's audit log of admin actions (issue 19 #8), newest first."""

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import and_, or_, select

from app.deps import AdminAuth, SessionDep
from app.drives import decode_cursor, encode_cursor
from app.errors import Problem, problems
from app.models import ApiKey, AuditEntry
from app.schemas import AuditEntryRead, AuditPage

router = APIRouter(prefix="/v1/audit", tags=["audit"])


def _aware(moment: datetime | None, name: str) -> datetime | None:
    if moment is not None and moment.tzinfo is None:
        raise Problem(
            400,
            "naive_datetime",
            f"{name} has no time zone.",
            fix="Give an ISO 8601 time with Z or an offset, e.g. 2026-01-01T00:00:00Z.",
            field=name,
        )
    return moment


@router.get(
    "",
    response_model=AuditPage,
    summary="The fleet's audit log, newest first",
    responses=problems(400),
)
def list_audit(
    principal: AdminAuth,
    session: SessionDep,
    action: Annotated[
        str | None, Query(max_length=64, description="Only this action, e.g. drive.delete.")
    ] = None,
    target_type: Annotated[str | None, Query(max_length=32, description="e.g. model.")] = None,
    target_id: Annotated[str | None, Query(max_length=200)] = None,
    since: Annotated[datetime | None, Query(description="At or after (with a time zone).")] = None,
    until: Annotated[datetime | None, Query(description="Before (with a time zone).")] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: str | None = None,
) -> AuditPage:
    """Who (key and role) did what (action on a target) and when: keys made and revoked,
    retrains, promotions, rollbacks, map builds and activations, node edits, deletions and
    blur settings. Only the caller's fleet."""
    query = select(AuditEntry).where(AuditEntry.fleet_id == principal.fleet_id)
    if action is not None:
        query = query.where(AuditEntry.action == action)
    if target_type is not None:
        query = query.where(AuditEntry.target_type == target_type)
    if target_id is not None:
        query = query.where(AuditEntry.target_id == target_id)
    if (start := _aware(since, "since")) is not None:
        query = query.where(AuditEntry.created_at >= start)
    if (end := _aware(until, "until")) is not None:
        query = query.where(AuditEntry.created_at < end)
    if cursor is not None:
        created_at, entry_id = decode_cursor(cursor)
        query = query.where(
            or_(
                AuditEntry.created_at < created_at,
                and_(AuditEntry.created_at == created_at, AuditEntry.id < entry_id),
            )
        )
    query = query.order_by(AuditEntry.created_at.desc(), AuditEntry.id.desc())
    rows = list(session.scalars(query.limit(limit + 1)).all())
    more = len(rows) > limit
    rows = rows[:limit]
    key_ids = {r.actor_key_id for r in rows if r.actor_key_id}
    names = {
        row.id: row.name
        for row in session.execute(select(ApiKey.id, ApiKey.name).where(ApiKey.id.in_(key_ids)))
    }
    return AuditPage(
        items=[
            AuditEntryRead(
                id=r.id,
                created_at=r.created_at,
                actor_key_id=r.actor_key_id,
                actor_key_name=names.get(r.actor_key_id or "") or None,
                actor_role=r.actor_role,
                action=r.action,
                target_type=r.target_type,
                target_id=r.target_id,
                detail=r.detail,
            )
            for r in rows
        ],
        next_cursor=encode_cursor(rows[-1]) if more and rows else None,
    )
