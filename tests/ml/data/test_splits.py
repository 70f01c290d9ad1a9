"""Splits by drive: deterministic, order-free, stable as drives are added, no overlap."""

import pytest

from ml.data.splits import check_drive_splits, split_by_drive

IDS = [f"drive-{i:02d}" for i in range(40)]


def test_deterministic_whatever_the_order() -> None:
    a = split_by_drive(IDS, 0.25, seed=7)
    b = split_by_drive(list(reversed(IDS)), 0.25, seed=7)
    assert a == b
    assert sum(v == "test" for v in a.values()) == 10
    assert set(a) == set(IDS) and set(a.values()) == {"train", "test"}


def test_seed_changes_the_split() -> None:
    assert split_by_drive(IDS, 0.25, seed=7) != split_by_drive(IDS, 0.25, seed=8)


def test_adding_drives_moves_few() -> None:
    before = split_by_drive(IDS, 0.25, seed=7)
    after = split_by_drive([*IDS, "drive-new"], 0.25, seed=7)
    moved = [d for d in IDS if before[d] != after[d]]
    assert len(moved) <= 1  # at most the one drive pushed across the rank cut


def test_small_sets_get_both_splits() -> None:
    assert sorted(split_by_drive(["a", "b"], 0.1, seed=0).values()) == ["test", "train"]
    assert set(split_by_drive(["a", "b", "c"], 0.0, seed=0).values()) == {"train"}
    assert split_by_drive([], 0.2, seed=0) == {}


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="more than once"):
        split_by_drive(["a", "a"], 0.5, seed=0)
    with pytest.raises(ValueError, match="test_share"):
        split_by_drive(["a"], 1.5, seed=0)


class _Item:
    def __init__(self, drive_id: str, split: str) -> None:
        self.drive_id, self.split = drive_id, split


def test_check_finds_a_drive_in_two_splits() -> None:
    check_drive_splits([_Item("a", "train"), _Item("a", "train"), _Item("b", "test")])
    with pytest.raises(ValueError, match=r"\['a'\]"):
        check_drive_splits([_Item("a", "train"), _Item("b", "test"), _Item("a", "test")])
    with pytest.raises(ValueError, match="val"):
        check_drive_splits([_Item("a", "val")])
