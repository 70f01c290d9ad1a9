"""API keys: random, shown once, stored hashed; each bound to one fleet and one role."""

import collections
import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy import bindparam, select, update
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


# Built once with a bound prefix, and columns rather than an ORM object: every request runs
# it, and building the statement and loading the entity cost more than the query itself.
_KEY_BY_PREFIX = select(
    ApiKey.id,
    ApiKey.fleet_id,
    ApiKey.role,
    ApiKey.secret_sha256,
    ApiKey.revoked_at,
    ApiKey.last_used_at,
).where(ApiKey.prefix == bindparam("prefix"))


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
        key = session.execute(_KEY_BY_PREFIX, {"prefix": parts[1]}).first()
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
        session.execute(update(ApiKey).where(ApiKey.id == key.id).values(last_used_at=now))
    return Principal(key_id=key.id, fleet_id=key.fleet_id, role=Role(key.role))


PRINCIPAL_TTL_S = 2.0
MAX_CACHED_PRINCIPALS = 10_000


class PrincipalCache:
    """Keys authenticated in the last PRINCIPAL_TTL_S, so a phone sending 5 frames a second
    costs one key lookup (and one thread hop) per TTL, not per frame.

    Keyed by the token's SHA-256: a hit is the same secret that the database accepted. A
    revocation through this process (DELETE /v1/keys/{id}) drops its entries at commit; one
    through another API worker is refused here within PRINCIPAL_TTL_S. Only accepted keys are
    kept: an unknown or revoked key goes to the database every time."""

    def __init__(self, ttl_s: float = PRINCIPAL_TTL_S, size: int = MAX_CACHED_PRINCIPALS) -> None:
        self.ttl_s, self.size = ttl_s, size
        self._items: collections.OrderedDict[str, tuple[float, Principal]] = (
            collections.OrderedDict()
        )
        self._lock = threading.Lock()

    @staticmethod
    def _digest(token: str) -> str:
        return hashlib.sha256(token.encode()).hexdigest()

    def get(self, token: str) -> Principal | None:
        digest = self._digest(token)
        with self._lock:
            found = self._items.get(digest)
            if found is None or found[0] < time.monotonic():
                self._items.pop(digest, None)
                return None
            return found[1]

    def put(self, token: str, principal: Principal) -> None:
        digest = self._digest(token)
        with self._lock:
            self._items[digest] = (time.monotonic() + self.ttl_s, principal)
            self._items.move_to_end(digest)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def forget_key(self, key_id: str) -> None:
        with self._lock:
            for digest in [d for d, (_, p) in self._items.items() if p.key_id == key_id]:
                del self._items[digest]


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
