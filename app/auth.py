"""API keys: random, shown once, stored hashed; each bound to one fleet and one role."""

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.errors import Problem
from app.models import ApiKey, Fleet, Role, utcnow

KEY_PREFIX = "nvl"


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key, its fleet and its role."""

    key_id: str
    fleet_id: str
    role: Role


def _hash_secret(secret: str) -> str:
    # Keys carry 256 random bits, so a fast hash is enough: no password stretching needed.
    return hashlib.sha256(secret.encode()).hexdigest()


def generate_key() -> tuple[str, str, str]:
    """Return (plaintext key, public prefix, secret hash). The plaintext is never stored."""
    prefix = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    return f"{KEY_PREFIX}_{prefix}_{secret}", prefix, _hash_secret(secret)


def get_or_create_fleet(session: Session, name: str) -> Fleet:
    fleet = session.scalar(select(Fleet).where(Fleet.name == name))
    if fleet is None:
        fleet = Fleet(name=name)
        session.add(fleet)
        session.flush()
    return fleet


def create_key(session: Session, fleet: Fleet, role: Role, name: str = "") -> tuple[ApiKey, str]:
    plaintext, prefix, secret_hash = generate_key()
    key = ApiKey(
        fleet_id=fleet.id, role=role.value, name=name, prefix=prefix, secret_sha256=secret_hash
    )
    session.add(key)
    session.flush()
    return key, plaintext


_UNAUTHORIZED = {"WWW-Authenticate": 'Bearer realm="navloc"'}


def authenticate(session: Session, token: str | None) -> Principal:
    if not token:
        raise Problem(
            401,
            "missing_api_key",
            "This endpoint needs an API key.",
            fix="Send `Authorization: Bearer <key>` (or `X-API-Key: <key>`); an admin creates "
            "keys with `navloc keys create` or POST /v1/keys.",
            field="Authorization",
            headers=_UNAUTHORIZED,
        )
    parts = token.split("_", 2)
    key = None
    if len(parts) == 3 and parts[0] == KEY_PREFIX:
        key = session.scalar(select(ApiKey).where(ApiKey.prefix == parts[1]))
    if (
        key is None
        or key.revoked_at is not None
        or not hmac.compare_digest(key.secret_sha256, _hash_secret(parts[2]))
    ):
        raise Problem(
            401,
            "invalid_api_key",
            "The API key is unknown, malformed or revoked.",
            fix="Check the key you send; ask a fleet admin for a new one if it was revoked.",
            field="Authorization",
            headers=_UNAUTHORIZED,
        )
    now = utcnow()
    # Coarse on purpose: one write a minute per key, not one per PATCH.
    if key.last_used_at is None or now - key.last_used_at > timedelta(minutes=1):
        key.last_used_at = now
    return Principal(key_id=key.id, fleet_id=key.fleet_id, role=Role(key.role))


def check_role(principal: Principal, allowed: frozenset[Role]) -> None:
    if principal.role not in allowed:
        names = ", ".join(sorted(r.value for r in allowed))
        raise Problem(
            403,
            "forbidden_role",
            f"A {principal.role.value} key may not call this endpoint; it needs one of: {names}.",
            fix="Use a key with one of those roles.",
            field="Authorization",
        )
