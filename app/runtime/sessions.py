"""A driver session's recent frames, shared by every API worker (issue 17).

What a session remembers is small and JSON: the last seconds of per-frame localizations
(Ours3 smooths over them: ml.infer.smooth_history), Ours4's particles, and the times and keys
of the last ~2.5 s of gray frames the navigator needs as motion input. The frames themselves
(raw uint8, ~5 KB each) are kept apart, one entry each, written once: rewriting all ~13 of
them inside the state on every frame was 80 % of its bytes, read and written per frame. It
all lives in Redis when `cache_url` is set, so two workers behind a load balancer give the
same answers; otherwise in this process (the embedded default runs one worker). Entries
expire after SESSION_TTL_S.

A phone sends one frame at a time per session, so a read-modify-write per request is enough;
two frames of one session racing would lose one frame's entry, never corrupt the session.
"""

import json
import threading
import time
from collections import OrderedDict
from typing import Any, Protocol

SESSION_TTL_S = 600
MAX_SESSIONS_IN_PROCESS = 10_000
FRAMES_PER_SESSION = 32  # in-process bound: a 5 frames/s phone keeps ~13 of them


class SessionStore(Protocol):
    def get(self, key: str) -> dict[str, Any] | None: ...
    def put(self, key: str, value: dict[str, Any]) -> None: ...
    def put_frame(self, key: str, data: bytes) -> None: ...
    def get_frames(self, keys: list[str]) -> list[bytes | None]: ...


class MemorySessions:
    """In-process, least recently used first out, entries expiring after ttl_s."""

    def __init__(self, ttl_s: float = SESSION_TTL_S, size: int = MAX_SESSIONS_IN_PROCESS) -> None:
        self.ttl_s, self.size = ttl_s, size
        self._data: OrderedDict[str, tuple[float, str]] = OrderedDict()
        self._frames: OrderedDict[str, tuple[float, bytes]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: str) -> dict[str, Any] | None:
        with self._lock:
            found = self._data.get(key)
            if found is None or found[0] < time.monotonic():
                self._data.pop(key, None)
                return None
            self._data.move_to_end(key)
        value: dict[str, Any] = json.loads(found[1])
        return value

    def put(self, key: str, value: dict[str, Any]) -> None:
        # Stored as JSON, like Redis, so both stores hold exactly the same state.
        raw = json.dumps(value)
        with self._lock:
            self._data[key] = (time.monotonic() + self.ttl_s, raw)
            self._data.move_to_end(key)
            while len(self._data) > self.size:
                self._data.popitem(last=False)

    def put_frame(self, key: str, data: bytes) -> None:
        with self._lock:
            self._frames[key] = (time.monotonic() + self.ttl_s, data)
            self._frames.move_to_end(key)
            while len(self._frames) > self.size * FRAMES_PER_SESSION:
                self._frames.popitem(last=False)

    def get_frames(self, keys: list[str]) -> list[bytes | None]:
        now = time.monotonic()
        with self._lock:
            found = [self._frames.get(k) for k in keys]
        return [f[1] if f is not None and f[0] >= now else None for f in found]


class RedisSessions:
    def __init__(self, url: str, ttl_s: int = SESSION_TTL_S) -> None:
        import redis

        self.client = redis.Redis.from_url(url)
        self.ttl_s = ttl_s

    def get(self, key: str) -> dict[str, Any] | None:
        raw = self.client.get(key)
        if raw is None:
            return None
        value: dict[str, Any] = json.loads(raw)
        return value

    def put(self, key: str, value: dict[str, Any]) -> None:
        self.client.set(key, json.dumps(value), ex=self.ttl_s)

    def put_frame(self, key: str, data: bytes) -> None:
        self.client.set(key, data, ex=self.ttl_s)

    def get_frames(self, keys: list[str]) -> list[bytes | None]:
        if not keys:
            return []
        # A client made without decode_responses answers bytes (and None for a missing key).
        return [
            v if isinstance(v, bytes) or v is None else v.encode() for v in self.client.mget(keys)
        ]


def session_store(cache_url: str) -> SessionStore:
    return RedisSessions(cache_url) if cache_url else MemorySessions()


def session_key(fleet_id: str, area_id: str, session: str) -> str:
    # Scoped by fleet and area: one fleet's session id never reads another's frames.
    return f"navloc:session:{fleet_id}:{area_id}:{session}"
