"""The retrieval baseline: place recognition by nearest training frames (issue 15).

What a visual-place-recognition user would try first: describe every training frame by a
global image descriptor, and answer a query frame with the pose of the training frame whose
descriptor is the most similar. The descriptor is a trained segmentation net's encoder
features, average-pooled to a coarse grid and L2-normalised (`Localizer.descriptor`): features
learnt on these very places, so the baseline is not handicapped by an ImageNet backbone that
never saw the town.

The answer is the best match's pose (position and heading): averaging the k best would put a
place between two look-alike streets, off any road. Always a response (as a regression).

Shapes: descriptors (M, D) float32 L2-normalised; poses (M, 3) = (x_m, y_m, heading_rad).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from ml.nets.localizer import Localizer

FloatArray = npt.NDArray[np.float64]
F32Array = npt.NDArray[np.float32]


@torch.no_grad()
def describe(model: Localizer, images: Iterable[torch.Tensor]) -> F32Array:
    """(B, 3, H, W) normalised frames, batch after batch -> (M, D) descriptors."""
    model.eval()
    device = next(model.parameters()).device
    out = [model.descriptor(x.to(device)).cpu() for x in images]
    if not out:
        raise ValueError("describe needs at least one batch of frames")
    return torch.cat(out).numpy().astype(np.float32)


@dataclass(frozen=True, eq=False)
class RetrievalIndex:
    """Training frames' descriptors and poses; `query` answers with the nearest one's pose."""

    descriptors: F32Array  # (M, D), rows of unit length
    pose: FloatArray  # (M, 3): x_m, y_m, heading_rad

    def __post_init__(self) -> None:
        m = self.descriptors.shape[0]
        if self.descriptors.ndim != 2 or m == 0:
            raise ValueError("RetrievalIndex.descriptors must be (M, D) with M >= 1")
        if self.pose.shape != (m, 3):
            raise ValueError("RetrievalIndex.pose must be (M, 3) like the descriptors")

    def nearest(self, query: npt.ArrayLike, chunk: int = 1024) -> npt.NDArray[np.int64]:
        """(N, D) query descriptors -> (N,) index of the most similar training frame
        (cosine similarity: the rows are unit vectors)."""
        q = np.asarray(query, dtype=np.float32)
        if q.ndim != 2 or q.shape[1] != self.descriptors.shape[1]:
            raise ValueError(f"query must be (N, {self.descriptors.shape[1]})")
        best = [
            np.argmax(q[i : i + chunk] @ self.descriptors.T, axis=1)
            for i in range(0, len(q), chunk)
        ]
        return np.concatenate(best).astype(np.int64) if best else np.zeros(0, np.int64)

    def query(self, query: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(N, D) descriptors -> (xy_m (N, 2), heading_rad (N,)) of the nearest frames."""
        idx = self.nearest(query)
        return self.pose[idx, :2].copy(), self.pose[idx, 2].copy()
