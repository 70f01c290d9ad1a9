"""Train/test splits by drive, never by frame (issue 14).

Neighbouring frames of one drive are near copies of each other: a split by frame would put
the same road, light and traffic on both sides and measure memorisation. A drive is the unit.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from typing import Final, Protocol

TRAIN: Final = "train"
TEST: Final = "test"
SPLITS: Final = (TRAIN, TEST)


def _rank(seed: int, drive_id: str) -> str:
    # A hash, not random.shuffle: the order of a drive depends on (seed, id) only, so listing
    # the drives in another order, or adding one, leaves the other drives' order unchanged.
    return hashlib.sha256(f"{seed}:{drive_id}".encode()).hexdigest()


def split_by_drive(drive_ids: Iterable[str], test_share: float, seed: int) -> dict[str, str]:
    """drive id -> "train" | "test"; round(n * test_share) drives go to test.

    With two or more drives and 0 < test_share < 1, each split gets at least one drive.
    Deterministic in (set of ids, test_share, seed), whatever the order of drive_ids.
    """
    ids = list(drive_ids)
    if len(set(ids)) != len(ids):
        raise ValueError("drive_ids lists a drive more than once")
    if not 0.0 <= test_share <= 1.0:
        raise ValueError(f"test_share must be in [0, 1], got {test_share}")
    n = len(ids)
    n_test = round(n * test_share)
    if n >= 2 and 0.0 < test_share < 1.0:
        n_test = min(max(n_test, 1), n - 1)
    ranked = sorted(ids, key=lambda d: _rank(seed, d))
    test = set(ranked[:n_test])
    return {d: (TEST if d in test else TRAIN) for d in ids}


class _Split(Protocol):
    @property
    def drive_id(self) -> str: ...

    @property
    def split(self) -> str: ...


def check_drive_splits(items: Iterable[_Split]) -> None:
    """Raise ValueError when a drive appears in two splits (or in an unknown split)."""
    seen: dict[str, str] = {}
    both: set[str] = set()
    for item in items:
        if item.split not in SPLITS:
            raise ValueError(f"drive {item.drive_id!r}: split {item.split!r} not in {SPLITS}")
        if seen.setdefault(item.drive_id, item.split) != item.split:
            both.add(item.drive_id)
    if both:
        raise ValueError(f"drives in more than one split (frames would leak): {sorted(both)}")
