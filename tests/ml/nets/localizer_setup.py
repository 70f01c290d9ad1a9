"""Sizes for the localization tests: small enough to train for seconds on 2 shared cores."""

from __future__ import annotations

from typing import Final

# 64 x 36 frames (resized from the stored 160 x 90), a 32 x 32 output grid with a 3 px dot.
TINY_SIZES: Final[dict[str, int | float]] = {
    "rgb_width_px": 64,
    "rgb_height_px": 36,
    "out_width_px": 32,
    "out_height_px": 32,
    "dot_radius_px": 3.0,
    "width": 8,
    "posenet_width": 10,
    "posenet_hidden": 384,
}
