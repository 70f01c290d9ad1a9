"""Table 1 is fair: every method's net within +-20 % of the segmentation net's parameters and
FLOPs (issue 15), at the default sizes and at the sizes the bench trains."""

from __future__ import annotations

import pytest

from ml.nets.budget import spread, within
from ml.tasks.localizer import METHODS, LocalizerTask, method_budgets
from tests.ml.nets.localizer_setup import TINY_SIZES

# bench/localize.py's "small" sizes (tests never import bench/: the bench checks its own at
# start too), and the tests' tiny ones.
SMALL = {
    "rgb_width_px": 96,
    "rgb_height_px": 54,
    "out_width_px": 64,
    "out_height_px": 64,
    "dot_radius_px": 7.5,
    "width": 12,
    "posenet_width": 14,
    "posenet_hidden": 640,
}


@pytest.mark.parametrize("sizes", [{}, SMALL, TINY_SIZES], ids=["default", "small", "tiny"])
def test_every_method_within_20_percent_of_seg(sizes: dict[str, int | float]) -> None:
    task = LocalizerTask(method="seg", manifest="unused.json", **sizes)  # type: ignore[arg-type]
    budgets = method_budgets(task)
    assert set(budgets) == set(METHODS)
    assert within(budgets, "seg", 0.2), spread(budgets, "seg")
    # The half-dot is one more output channel: the same backbone, not a bigger one.
    assert budgets["ours2"].params - budgets["seg"].params < 100
