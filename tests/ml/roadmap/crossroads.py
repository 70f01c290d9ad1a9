"""A synthetic crossroads: centre C and four arms 200 m out, driven with lane offsets and noise.

Built from geometry directly (no simulator), so the whole roadmap suite runs in seconds.
"""

from __future__ import annotations

import itertools

import numpy as np

from ml.roadmap.graph import Intersection

ARM_M = 200.0
LANE_M = 1.5  # drive on the right: each direction 1.5 m right of the road axis
ENDS = {"N": (0.0, ARM_M), "E": (ARM_M, 0.0), "S": (0.0, -ARM_M), "W": (-ARM_M, 0.0)}


def nodes() -> list[Intersection]:
    out = [Intersection("C", 0.0, 0.0, 12.0)]
    out += [Intersection(k, x, y, 10.0) for k, (x, y) in ENDS.items()]
    return out


def _offset(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Right-hand lane offset of the direction a -> b."""
    d = (b - a) / np.linalg.norm(b - a)
    return LANE_M * np.array([d[1], -d[0]])


def drive(route: str, rng: np.random.Generator, noise_m: float = 0.3) -> np.ndarray:
    """Dense (0.5 m) track along node letters, e.g. "WCN", right lane, rounded corners."""
    pts = [np.array(ENDS[c] if c != "C" else (0.0, 0.0)) for c in route]
    legs = []
    for a, b in itertools.pairwise(pts):
        off = _offset(a, b)
        n = int(np.linalg.norm(b - a) / 0.5)
        f = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
        legs.append(a + off + f * (b - a))
    xy = np.concatenate([*legs, pts[-1][None, :] + _offset(pts[-2], pts[-1])])
    # A Gaussian of 4 m rounds the corners like a car's turn; it leaves straight legs exact.
    k = np.exp(-0.5 * (np.arange(-24, 25) / 8.0) ** 2)
    k /= k.sum()
    pad = np.pad(xy, ((24, 24), (0, 0)), mode="edge")
    smooth = np.stack([np.convolve(pad[:, c], k, mode="valid") for c in range(2)], axis=1)
    return smooth + rng.normal(0.0, noise_m, smooth.shape)


ROUTES = ["WCE", "WCN", "WCS", "ECW", "NCS", "SCW", "ECE"] * 3
