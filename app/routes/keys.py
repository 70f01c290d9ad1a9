"""/v1/keys: fleet admins create, list and revoke their fleet's API keys."""

from fastapi import APIRouter, Request, Response
from sqlalchemy import select

from app.audit import record
from app.auth import create_key
from app.db import on_commit
from app.deps import AdminAuth, AnyAuth, SessionDep, principals_of
from app.errors import Problem, problems
from app.models import ApiKey, Fleet, utcnow
from app.schemas import KeyCreate, KeyCreated, KeyRead, Me

router = APIRouter(prefix="/v1", tags=["keys"])


@router.get("/me", response_model=Me, summary="Who the key belongs to")
def whoami(principal: AnyAuth, session: SessionDep) -> Me:
    fleet = session.get(Fleet, principal.fleet_id)
    assert fleet is not None
    return Me(
        key_id=principal.key_id, fleet_id=fleet.id, fleet_name=fleet.name, role=principal.role
    )


@router.post("/keys", status_code=201, response_model=KeyCreated, summary="Create an API key")
def create_api_key(body: KeyCreate, principal: AdminAuth, session: SessionDep) -> KeyCreated:
    fleet = session.get(Fleet, principal.fleet_id)
    assert fleet is not None
    key, plaintext = create_key(session, fleet, body.role, body.name)
    record(session, principal, "key.create", "key", key.id, {"role": key.role, "name": key.name})
    return KeyCreated(**KeyRead.model_validate(key).model_dump(), key=plaintext)


@router.get("/keys", response_model=list[KeyRead], summary="List the fleet's API keys")
def list_api_keys(principal: AdminAuth, session: SessionDep) -> list[KeyRead]:
    keys = session.scalars(
        select(ApiKey).where(ApiKey.fleet_id == principal.fleet_id).order_by(ApiKey.created_at)
    ).all()
    return [KeyRead.model_validate(k) for k in keys]


@router.delete(
    "/keys/{key_id}", status_code=204, summary="Revoke an API key", responses=problems(409)
)
def revoke_api_key(
    request: Request, key_id: str, principal: AdminAuth, session: SessionDep
) -> Response:
    key = session.scalar(
        select(ApiKey).where(ApiKey.id == key_id, ApiKey.fleet_id == principal.fleet_id)
    )
    if key is None:
        raise Problem(
            404,
            "key_not_found",
            f"No API key {key_id!r} in your fleet.",
            fix="List keys with GET /v1/keys.",
            field="key_id",
        )
    if key.id == principal.key_id:
        raise Problem(
            409,
            "revoking_own_key",
            "A key cannot revoke itself; the fleet would risk losing its last admin key.",
            fix="Revoke it with another admin key.",
            field="key_id",
        )
    if key.revoked_at is None:  # revoking twice is a no-op, and so not a second entry
        key.revoked_at = utcnow()
        record(session, principal, "key.revoke", "key", key.id, {"role": key.role})
        # Once committed, this worker refuses it at once (other workers: app.auth's TTL).
        revoked, cache = key.id, principals_of(request.app)
        on_commit(session, lambda: cache.forget_key(revoked))
    return Response(status_code=204)
