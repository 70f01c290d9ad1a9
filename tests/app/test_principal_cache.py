"""app.auth.PrincipalCache: accepted keys are remembered for PRINCIPAL_TTL_S, no longer."""

import pytest

from app import auth
from app.auth import Principal, PrincipalCache
from app.models import Role

ALICE = Principal(key_id="k1", fleet_id="f1", role=Role.driver)
BOB = Principal(key_id="k2", fleet_id="f1", role=Role.admin)


class Clock:
    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    c = Clock()
    monkeypatch.setattr(auth.time, "monotonic", c)
    return c


def test_a_cached_key_expires_after_its_ttl(clock: Clock) -> None:
    cache = PrincipalCache(ttl_s=2.0)
    cache.put("nvl_a_secret", ALICE)
    clock.now_s += 1.9
    assert cache.get("nvl_a_secret") == ALICE
    clock.now_s += 0.2
    assert cache.get("nvl_a_secret") is None


def test_only_the_same_token_hits(clock: Clock) -> None:
    cache = PrincipalCache()
    cache.put("nvl_a_secret", ALICE)
    assert cache.get("nvl_a_secreT") is None
    assert cache.get("nvl_a_secret") == ALICE


def test_forget_key_drops_every_token_of_that_key_only(clock: Clock) -> None:
    cache = PrincipalCache()
    cache.put("nvl_a_one", ALICE)
    cache.put("nvl_a_two", ALICE)
    cache.put("nvl_b_three", BOB)
    cache.forget_key("k1")
    assert cache.get("nvl_a_one") is None and cache.get("nvl_a_two") is None
    assert cache.get("nvl_b_three") == BOB


def test_the_oldest_entry_leaves_first_when_full(clock: Clock) -> None:
    cache = PrincipalCache(size=2)
    cache.put("t1", ALICE)
    cache.put("t2", ALICE)
    assert cache.get("t1") == ALICE  # a hit does not make it younger: put order counts
    cache.put("t3", BOB)
    assert cache.get("t1") is None
    assert cache.get("t2") == ALICE and cache.get("t3") == BOB
