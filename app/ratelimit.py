"""Per-key rate limits on uploads and inference (issue 19 part 8): 429 with Retry-After.

The algorithm is GCRA (the generic cell rate algorithm, a token bucket kept as one number):
each key of each kind stores its "theoretical arrival time" (TAT). A request is allowed when
the TAT, pushed one emission interval (1 / rate) further, stays within burst intervals of
now; otherwise the caller waits exactly the excess, which is the Retry-After. Why GCRA and not
a library's window counters (`limits`, the one slowapi wraps, offers fixed, moving and sliding
windows only): it is exactly "a sustained rate with bursts", one float of state per key, one
atomic Lua script in Redis (read, compare, write, expire; no race between two API instances),
and its clock can be given, so the tests check the refusal and the reset at exact instants
instead of sleeping. A fixed-window INCR+EXPIRE would let a key send twice its limit across a
window boundary.

Storage follows app.runtime.sessions: Redis when `cache_url` is set (every API worker counts
together; the clock is the Redis server's, shared by all), otherwise this process.

Routes take UploadRateLimit or InferRateLimit in `dependencies=[...]`; they depend on the
same auth dependency as the route, so the key is authenticated once, and a request without a
valid key is a 401, never a 429. A WebSocket calls rate_limit_wait_s() per frame.
"""

import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Protocol

from fastapi import Depends, Request
from starlette.concurrency import run_in_threadpool

from app.auth import Principal
from app.config import Settings
from app.deps import DeviceAuth, DriverAuth
from app.errors import Problem, problem_response_doc

log = logging.getLogger(__name__)

Clock = Callable[[], float]  # seconds; only differences matter
MAX_KEYS_IN_PROCESS = 100_000
REDIS_TIMEOUT_S = 0.5  # a slow Redis must not hold a phone's request for long


class RateKind(StrEnum):
    upload = "upload"
    infer = "infer"


@dataclass(frozen=True)
class Rate:
    """A sustained rate with a burst: `burst` requests at once, then one per interval."""

    per_s: float
    burst: int

    @property
    def interval_s(self) -> float:
        return 1.0 / self.per_s

    @property
    def window_s(self) -> float:
        """How far ahead of now a key's TAT may run before it is refused."""
        return self.burst * self.interval_s


def rates_from_settings(settings: Settings) -> dict[RateKind, Rate]:
    """The limits in force; a kind whose rate is 0 is not limited (absent)."""
    rates: dict[RateKind, Rate] = {}
    if settings.rate_upload_per_min > 0:
        per_s = settings.rate_upload_per_min / 60.0
        rates[RateKind.upload] = Rate(per_s, settings.rate_upload_burst)
    if settings.rate_infer_per_s > 0:
        rates[RateKind.infer] = Rate(settings.rate_infer_per_s, settings.rate_infer_burst)
    return rates


def gcra(tat_s: float | None, now_s: float, rate: Rate) -> tuple[float, float]:
    """One GCRA step: (new TAT, wait in s). wait > 0 means refused, and the TAT is unchanged."""
    start = now_s if tat_s is None else max(tat_s, now_s)
    new_tat = start + rate.interval_s
    wait_s = new_tat - now_s - rate.window_s
    if wait_s > 0:
        return start, wait_s
    return new_tat, 0.0


class BucketStore(Protocol):
    def acquire(self, key: str, rate: Rate) -> float:
        """Charge one request to `key`; the seconds to wait (0: allowed)."""
        ...


class MemoryBuckets:
    """In-process TATs, the oldest used dropped first past `size` keys."""

    def __init__(self, clock: Clock = time.monotonic, size: int = MAX_KEYS_IN_PROCESS) -> None:
        self.clock, self.size = clock, size
        self._tat: OrderedDict[str, float] = OrderedDict()
        self._lock = threading.Lock()

    def acquire(self, key: str, rate: Rate) -> float:
        with self._lock:
            now = self.clock()
            tat, wait_s = gcra(self._tat.get(key), now, rate)
            self._tat[key] = tat
            self._tat.move_to_end(key)
            # A dropped key restarts with a full burst; only past `size` live keys.
            while len(self._tat) > self.size:
                self._tat.popitem(last=False)
        return wait_s


# The same step as gcra(), in milliseconds, atomic in Redis. Numbers leave Lua as strings:
# Redis would truncate a Lua number to an integer.
GCRA_LUA = """
local now
if ARGV[3] == '' then
  local t = redis.call('TIME')
  now = tonumber(t[1]) * 1000 + tonumber(t[2]) / 1000
else
  now = tonumber(ARGV[3])
end
local interval = tonumber(ARGV[1])
local window = tonumber(ARGV[2])
local tat = tonumber(redis.call('GET', KEYS[1])) or now
if tat < now then tat = now end
local new_tat = tat + interval
local wait = new_tat - now - window
if wait > 0 then return tostring(wait) end
redis.call('SET', KEYS[1], string.format('%.3f', new_tat), 'PX', math.ceil(new_tat - now) + 1)
return '0'
"""


class RedisBuckets:
    """TATs in Redis, shared by every API instance; they expire once fully refilled."""

    def __init__(self, url: str, clock: Clock | None = None) -> None:
        import redis

        self.client = redis.Redis.from_url(
            url, socket_timeout=REDIS_TIMEOUT_S, socket_connect_timeout=REDIS_TIMEOUT_S
        )
        self.script = self.client.register_script(GCRA_LUA)
        # None: the Redis server's clock, the only one all instances share. A given clock
        # (tests) is sent with each call instead.
        self.clock = clock

    def acquire(self, key: str, rate: Rate) -> float:
        now_ms = "" if self.clock is None else repr(self.clock() * 1000.0)
        wait_ms = self.script(
            keys=[key], args=[rate.interval_s * 1000.0, rate.window_s * 1000.0, now_ms]
        )
        return float(wait_ms) / 1000.0


class RateLimiter:
    """The limits of one app: which store, and the rate of each kind."""

    def __init__(self, settings: Settings, clock: Clock | None = None) -> None:
        self.rates = rates_from_settings(settings)
        self.store: BucketStore = (
            RedisBuckets(settings.cache_url, clock)
            if settings.cache_url
            else MemoryBuckets(clock or time.monotonic)
        )

    def wait_s(self, kind: RateKind, key_id: str) -> float:
        rate = self.rates.get(kind)
        if rate is None:
            return 0.0
        try:
            return self.store.acquire(f"navloc:rate:{kind}:{key_id}", rate)
        except Exception:
            # Fail open: a Redis outage must not take uploads and guidance down with it.
            log.exception("rate limit store failed; request allowed")
            return 0.0


_limiter_lock = threading.Lock()


def limiter_of(app: Any) -> RateLimiter:
    """The app's limiter, made on first use (a test may set app.state.rate_limiter first)."""
    limiter: RateLimiter | None = getattr(app.state, "rate_limiter", None)
    if limiter is None:
        with _limiter_lock:
            limiter = getattr(app.state, "rate_limiter", None)
            if limiter is None:
                limiter = RateLimiter(app.state.settings)
                app.state.rate_limiter = limiter
    return limiter


def rate_limit_wait_s(app: Any, principal: Principal, kind: RateKind) -> float:
    """Charge one request of `kind` to the caller's key: seconds to wait, 0 when allowed.

    For callers that cannot answer 429 themselves (a WebSocket, per frame)."""
    return limiter_of(app).wait_s(kind, principal.key_id)


def retry_after_header(wait_s: float) -> str:
    # Retry-After is whole seconds (RFC 9110); rounding up keeps a prompt retry allowed.
    return str(max(1, math.ceil(wait_s)))


def enforce_rate_limit(app: Any, principal: Principal, kind: RateKind) -> None:
    wait_s = rate_limit_wait_s(app, principal, kind)
    if wait_s <= 0:
        return
    rate = limiter_of(app).rates[kind]
    raise Problem(
        429,
        "rate_limited",
        f"This key sent {kind} requests faster than {rate.per_s:g}/s (bursts of {rate.burst}).",
        fix=f"Retry after {retry_after_header(wait_s)} s (Retry-After), and send more slowly.",
        headers={"Retry-After": retry_after_header(wait_s)},
    )


async def _enforce(app: Any, principal: Principal, kind: RateKind) -> None:
    # `async def` dependencies: the in-process buckets are a dict under a lock, so as plain
    # defs each request paid a thread-pool hop for microseconds of work; Redis is I/O, so
    # that store alone still runs in the pool.
    if isinstance(limiter_of(app).store, MemoryBuckets):
        enforce_rate_limit(app, principal, kind)
    else:
        await run_in_threadpool(enforce_rate_limit, app, principal, kind)


async def limit_uploads(request: Request, principal: DeviceAuth) -> None:
    await _enforce(request.app, principal, RateKind.upload)


async def limit_inference(request: Request, principal: DriverAuth) -> None:
    await _enforce(request.app, principal, RateKind.infer)


UploadRateLimit = Depends(limit_uploads)
InferRateLimit = Depends(limit_inference)
# app.access declares the 429 on each route that depends on one of these.
RATE_LIMIT_DEPENDENCIES = frozenset({limit_uploads, limit_inference})

RATE_LIMITED_RESPONSE: dict[str, Any] = {
    **problem_response_doc(429),
    "description": "Too many requests from this key; retry after Retry-After seconds",
    "headers": {
        "Retry-After": {
            "description": "Seconds to wait before the next request is allowed.",
            "schema": {"type": "integer", "minimum": 1},
        }
    },
}
