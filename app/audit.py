"""The audit log of admin actions (issue 19 #8): who did what to which object, and when.

record() adds the entry to the caller's session, so it commits or rolls back with the action
it records: a failed action (a 4xx raised after the call, a crash before commit) leaves no
entry, and a committed action always has one.
"""

from typing import Any

from sqlalchemy.orm import Session

from app.auth import Principal
from app.models import ApiKey, AuditEntry


def _actor(key: Principal | ApiKey) -> tuple[str, str, str]:
    """(fleet id, key id, role) of either the request's Principal or an ApiKey row."""
    if isinstance(key, Principal):
        return key.fleet_id, key.key_id, key.role.value
    return key.fleet_id, key.id, str(key.role)


def record(
    session: Session,
    key: Principal | ApiKey,
    action: str,
    target_type: str,
    target_id: str | None,
    detail: dict[str, Any] | None = None,
) -> None:
    """Add one entry for `action` by `key` (the authenticated caller) in its own fleet.

    key: what the route's RequireRole dependency gave (a Principal), or the ApiKey row.
    action: dotted verb, e.g. "key.create", "drive.delete", "fleet.blur_frames".
    detail: JSON-serialisable facts worth keeping (counts, old and new values); never secrets.
    """
    fleet_id, key_id, role = _actor(key)
    session.add(
        AuditEntry(
            fleet_id=fleet_id,
            actor_key_id=key_id,
            actor_role=role,
            action=action,
            target_type=target_type,
            target_id=target_id,
            detail=dict(detail or {}),
        )
    )
    session.flush()
