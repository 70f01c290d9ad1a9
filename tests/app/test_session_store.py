"""app.runtime.sessions: both stores keep a session's state and its gray frames alike, frames
apart from the state (written once each), and forget both after the TTL."""

from collections.abc import Iterator

import pytest
import redis

from app.runtime import sessions
from app.runtime.sessions import MemorySessions, RedisSessions, SessionStore

REDIS_URL = "redis://127.0.0.1:6379/15"


@pytest.fixture(params=["memory", "redis"])
def store(request: pytest.FixtureRequest) -> Iterator[SessionStore]:
    if request.param == "memory":
        yield MemorySessions()
        return
    client = redis.Redis.from_url(REDIS_URL)
    client.flushdb()
    yield RedisSessions(REDIS_URL)
    client.flushdb()


def test_frames_round_trip_and_missing_ones_are_none(store: SessionStore) -> None:
    store.put_frame("s:gray:1.0", b"\x00\x01" * 10)
    store.put_frame("s:gray:1.2", b"\xff" * 20)
    store.put_frame("s:gray:1.0", b"\x02" * 20)  # the same frame sent again replaces it
    got = store.get_frames(["s:gray:1.2", "s:gray:9.9", "s:gray:1.0"])
    assert got == [b"\xff" * 20, None, b"\x02" * 20]
    assert store.get_frames([]) == []


def test_a_new_state_leaves_the_kept_frames_alone(store: SessionStore) -> None:
    store.put_frame("s:gray:1.0", b"x" * 8)
    store.put("s", {"gray": [[1.0, "s:gray:1.0"]], "obs": []})
    store.put("s", {"gray": [], "obs": [{"t_s": 2.0}]})  # the next frame's state
    assert store.get("s") == {"gray": [], "obs": [{"t_s": 2.0}]}
    assert store.get_frames(["s:gray:1.0"]) == [b"x" * 8]


def test_memory_frames_expire_with_the_ttl(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [100.0]
    monkeypatch.setattr(sessions.time, "monotonic", lambda: now[0])
    store = MemorySessions(ttl_s=10.0)
    store.put_frame("k", b"frame")
    now[0] += 9.9
    assert store.get_frames(["k"]) == [b"frame"]
    now[0] += 0.2
    assert store.get_frames(["k"]) == [None]


def test_memory_frames_are_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sessions, "FRAMES_PER_SESSION", 3)
    store = MemorySessions(size=2)  # 2 sessions x 3 frames
    for i in range(8):
        store.put_frame(f"k{i}", bytes([i]))
    got = store.get_frames([f"k{i}" for i in range(8)])
    assert got == [None, None, b"\x02", b"\x03", b"\x04", b"\x05", b"\x06", b"\x07"]
