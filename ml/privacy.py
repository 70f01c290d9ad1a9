"""Faces and number plates found and blurred in camera frames before they are kept (issue 19.6).

Detector: OpenCV's Haar cascades (frontal face `alt2`, profile face, run on the frame and on
its mirror image for the other profile, and the number-plate cascade), evaluated here.
Why not `cv2.CascadeClassifier`: OpenCV 5 dropped the legacy cascade classifier and its
`cv2.data.haarcascades` files, and the YuNet face detector it kept needs an ONNX model that
no installed package ships (nothing may be downloaded at run time). The cascades' XML files
come from the opencv-python-headless 4.10.0.84 wheel (`cv2/data/`, Intel License Agreement,
BSD-style, its text kept inside each file) and ship gzipped in `ml/privacy_data/`. The
evaluation is numba-compiled and follows OpenCV's own (integral images, window variance
normalised over the window less a 1 px border, boosted trees, stage thresholds, the
first-stage skip, `groupRectangles`; checked against OpenCV 4.10's CascadeClassifier on the
same photos, boxes within 1 px), so the cascades' trained thresholds keep their meaning.
It runs a row of windows at a time, tree by tree, vectorised (see _cascade_windows): ~2.4x
less CPU than evaluating window by window, with the same windows to the bit (pinned in
tests/data/privacy/pinned_boxes.json). Most of the cost is intrinsic: on a dashcam frame
most windows pass the first stages (the profile cascade's first stage keeps 92 %), so the
average window runs ~25 (frontal) to ~58 (profile) trees. Deterministic: no threads, no
randomness.

Dashcam frames: faces and plates are small and far. Detection runs on the decoded frame
before it is scaled down to the training sizes (capped at `max_width_px` for its cost, see
PrivacyConfig), where a 30 px face would shrink to 5 px and no detector could find it.

Blurring: each box, grown by a margin, is pixelated into cells of about a fifth of its short
side and then smoothed, so neither identity nor plate text survives; the boxes are applied at
every stored resolution (the caller scales them). A frame without detections is returned
unchanged, bit for bit.
"""

from __future__ import annotations

import dataclasses
import functools
import gzip
import itertools
import math
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Final, Literal, cast

import cv2
import numba
import numpy as np
import numpy.typing as npt

U8Array = npt.NDArray[np.uint8]
F64Array = npt.NDArray[np.float64]
I64Array = npt.NDArray[np.int64]
IntArray = npt.NDArray[np.int32] | npt.NDArray[np.int64]

Kind = Literal["face", "plate"]
_DATA: Final = Path(__file__).with_name("privacy_data")
_CASCADES: Final[dict[str, tuple[Kind, str]]] = {
    "frontal": ("face", "haarcascade_frontalface_alt2.xml.gz"),
    "profile": ("face", "haarcascade_profileface.xml.gz"),
    "plate": ("plate", "haarcascade_russian_plate_number.xml.gz"),
}
# OpenCV's groupRectangles similarity: corners within eps x the mean short size.
_GROUP_EPS: Final = 0.2


@dataclass(frozen=True)
class PrivacyConfig:
    """What to look for and how hard. Saved with the frames (it changes their bytes)."""

    # Pyramid step between detection scales: 1.2 costs ~0.7x of OpenCV's default 1.1-1.15
    # (fewer levels), at the price of some faces between two scales (bench/privacy.py).
    scale_factor: float = 1.2
    # Overlapping raw detections a box needs; 2 rather than OpenCV's 3: a far face has few.
    min_neighbors_face: int = 2
    min_neighbors_plate: int = 2
    # Smallest box searched, in px of the (capped) detection image: the cascades' windows.
    min_face_px: int = 20
    min_plate_w_px: int = 60
    # Frames wider than this are scaled down to it before detection. Cost grows with the
    # pixels: ~0.23 s of (loaded) CPU per frame at 640 px, ~1.2 s per 1280x720 frame
    # uncapped (bench/privacy.py); at 640 px a face needs >= 60 px in a 1920 px frame.
    max_width_px: int = 640
    faces: bool = True
    plates: bool = True
    margin_frac: float = 0.15  # of the box's size, on each side
    cells_per_side: int = 5  # pixelation cells across the box's short side

    def __post_init__(self) -> None:
        if not 1.01 <= self.scale_factor <= 2.0:
            raise ValueError(f"scale_factor must be in [1.01, 2], got {self.scale_factor}")
        if min(self.min_neighbors_face, self.min_neighbors_plate) < 0:
            raise ValueError("min_neighbors must be >= 0")
        if self.min_face_px < 20 or self.min_plate_w_px < 60:
            raise ValueError("min_face_px >= 20 and min_plate_w_px >= 60 (the cascades' windows)")
        if self.max_width_px < 160:
            raise ValueError(f"max_width_px must be >= 160, got {self.max_width_px}")
        if not 0 <= self.margin_frac <= 1 or self.cells_per_side < 1:
            raise ValueError("margin_frac must be in [0, 1] and cells_per_side >= 1")

    def to_json(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class Box:
    """A detection in pixels of the frame it was found in; x1, y1 exclusive."""

    kind: Kind
    x0: int
    y0: int
    x1: int
    y1: int
    neighbors: int

    @property
    def area_px(self) -> int:
        return max(0, self.x1 - self.x0) * max(0, self.y1 - self.y0)


# --------------------------------------------------------------------------- cascades


@dataclass(frozen=True)
class _Cascade:
    """One cascade flattened into arrays for the compiled evaluator.

    stage_trees (S+1): stage s owns trees stage_trees[s]:stage_trees[s+1]; tree_nodes and
    tree_leaves (T+1) likewise give each tree's nodes and leaf values. A node's children
    <= 0 are leaves (-child, within its tree); > 0 index nodes within its tree. A feature is
    up to 3 rects (x, y, w, h) with weights (0: unused), upright or tilted 45 deg.
    """

    kind: Kind
    win_w: int
    win_h: int
    stage_trees: I64Array
    stage_thresholds: F64Array
    tree_nodes: I64Array
    tree_leaves: I64Array
    node_children: I64Array  # (N, 2)
    node_features: I64Array  # (N,)
    node_thresholds: F64Array  # (N,)
    leaf_values: F64Array  # (L,)
    feature_rects: I64Array  # (F, 3, 4)
    feature_weights: F64Array  # (F, 3)
    feature_tilted: npt.NDArray[np.bool_]  # (F,)
    # Derived for the evaluator (see _node_arrays): per node, its feature's weights.
    node_weights: F64Array  # (N, 3)
    node_successors: I64Array  # (N, 2)
    tree_roots: I64Array  # (T,)
    tree_sizes: I64Array  # (T,) nodes per tree
    tail_max: F64Array  # (T,) the largest leaf sum the trees after t in its stage can add
    has_tilted: bool


def _numbers(text: str | None) -> list[float]:
    return [float(v) for v in (text or "").split()]


def _tail_max(stage_trees: list[int], tree_leaves: list[int], leaves: list[float]) -> F64Array:
    """Per tree t, the sum of the largest leaf of each tree after t in t's stage."""
    best = [max(leaves[a:b]) for a, b in itertools.pairwise(tree_leaves)]
    out = np.zeros(len(best), dtype=np.float64)
    for first, end in itertools.pairwise(stage_trees):
        for t in range(first, end):
            out[t] = sum(best[t + 1 : end])
    return out


@functools.cache
def _cascade(name: str) -> _Cascade:
    kind, filename = _CASCADES[name]
    # A file shipped with this package, not user input: the stdlib parser is safe here.
    root = ET.fromstring(gzip.decompress((_DATA / filename).read_bytes()))
    node = root.find("cascade")
    assert node is not None
    stage_trees, stage_thresholds = [0], []
    tree_nodes, tree_leaves = [0], [0]
    children: list[tuple[int, int]] = []
    features_of: list[int] = []
    thresholds: list[float] = []
    leaves: list[float] = []
    for stage in node.iterfind("stages/_"):
        for weak in stage.iterfind("weakClassifiers/_"):
            internal = _numbers(weak.findtext("internalNodes"))
            for i in range(0, len(internal), 4):
                left, right, feature_idx, threshold = internal[i : i + 4]
                children.append((int(left), int(right)))
                features_of.append(int(feature_idx))
                thresholds.append(threshold)
            leaves.extend(_numbers(weak.findtext("leafValues")))
            tree_nodes.append(len(children))
            tree_leaves.append(len(leaves))
        stage_trees.append(len(tree_nodes) - 1)
        stage_thresholds.append(float(stage.findtext("stageThreshold") or 0.0))
    features = list(node.iterfind("features/_"))
    rects = np.zeros((len(features), 3, 4), dtype=np.int64)
    weights = np.zeros((len(features), 3), dtype=np.float64)
    tilted = np.zeros(len(features), dtype=bool)
    for f, feature in enumerate(features):
        tilted[f] = (feature.findtext("tilted") or "0").strip() == "1"
        for r, rect in enumerate(feature.iterfind("rects/_")):
            values = _numbers(rect.text)
            rects[f, r] = [int(v) for v in values[:4]]
            weights[f, r] = values[4]
            # A tilted rect reaches x - h: inside the window, or the cascade is broken.
            assert not tilted[f] or rects[f, r, 0] >= rects[f, r, 3]
    partial = _Cascade(
        kind=kind,
        win_w=int(node.findtext("width") or 0),
        win_h=int(node.findtext("height") or 0),
        stage_trees=np.asarray(stage_trees, dtype=np.int64),
        stage_thresholds=np.asarray(stage_thresholds, dtype=np.float64),
        tree_nodes=np.asarray(tree_nodes, dtype=np.int64),
        tree_leaves=np.asarray(tree_leaves, dtype=np.int64),
        node_children=np.asarray(children, dtype=np.int64).reshape(-1, 2),
        node_features=np.asarray(features_of, dtype=np.int64),
        node_thresholds=np.asarray(thresholds, dtype=np.float64),
        leaf_values=np.asarray(leaves, dtype=np.float64),
        feature_rects=rects,
        feature_weights=weights,
        feature_tilted=tilted,
        node_weights=np.zeros((0, 3)),
        node_successors=np.zeros((0, 2), dtype=np.int64),
        tree_roots=np.zeros(0, dtype=np.int64),
        tree_sizes=np.asarray(np.diff(tree_nodes), dtype=np.int64),
        tail_max=_tail_max(stage_trees, tree_leaves, leaves),
        has_tilted=bool(tilted.any()),
    )
    successors, roots = _node_arrays(partial)
    # The row-wide evaluator's two-node trees: the root leads to node root + 1 on one side
    # and to a leaf on the other, and that node to two leaves.
    for root in roots[partial.tree_sizes == 2]:
        assert sorted(successors[root] >= 0) == [False, True] and root + 1 in successors[root]
        assert (successors[root + 1] < 0).all()
    return dataclasses.replace(
        partial,
        node_weights=np.ascontiguousarray(weights[partial.node_features]),
        node_successors=successors,
        tree_roots=roots,
    )


def _node_arrays(c: _Cascade) -> tuple[I64Array, I64Array]:
    """Each node's absolute successors (N, 2) and each tree's root node (T,), so the
    evaluator walks nodes without the per-tree bookkeeping: a successor >= 0 is a node,
    < 0 is leaf -(s + 1) of leaf_values (XML: child <= 0 is leaf -child of its tree)."""
    n_trees = c.tree_nodes.size - 1
    tree_of_node = np.repeat(np.arange(n_trees), np.diff(c.tree_nodes))
    first_node = c.tree_nodes[tree_of_node][:, None]
    first_leaf = c.tree_leaves[tree_of_node][:, None]
    children = c.node_children
    successors: I64Array = np.where(
        children > 0, first_node + children, -(first_leaf - children) - 1
    ).astype(np.int64)
    roots: I64Array = c.tree_nodes[:-1].astype(np.int64)
    return successors, roots


def _phased(table: npt.NDArray[np.generic], step_px: int) -> npt.NDArray[np.generic]:
    """(step, H, ceil(W / step)) copy of a (H, W) table, column c at [c % step, :, c // step]:
    the windows of one row, `step_px` apart, then read consecutive addresses (SIMD loads)."""
    h, w = table.shape
    out = np.zeros((step_px, h, -(-w // step_px)), dtype=table.dtype)
    for phase in range(step_px):
        cols = table[:, phase::step_px]
        out[phase, :, : cols.shape[1]] = cols
    return out


def _corner_offsets(dx: I64Array, dy: I64Array, step_px: int, rows: int, row_len: int) -> I64Array:
    """Flat offsets in a _phased table of the points (dx, dy) from a window's origin."""
    return (dx % step_px) * rows * row_len + dy * row_len + dx // step_px


def _level_offsets(
    cascade: _Cascade, step_px: int, rows: int, row_len: int
) -> npt.NDArray[np.uint64]:
    """(N, 12) flat offsets of each node's 3 feature rects' corners from a window's origin
    in the _phased table of the upright integral image followed by the tilted one
    (OpenCV's CV_SUM_OFFSETS / CV_TILTED_OFFSETS: rect sum = t[p0] - t[p1] - t[p2] + t[p3])."""
    rects = cascade.feature_rects[cascade.node_features]
    x, y, w, h = (rects[..., k] for k in range(4))
    tilted_at = step_px * rows * row_len

    def at(dx: I64Array, dy: I64Array) -> I64Array:
        return _corner_offsets(dx, dy, step_px, rows, row_len)

    upright = np.stack([at(x, y), at(x + w, y), at(x, y + h), at(x + w, y + h)], axis=-1)
    slanted = tilted_at + np.stack(
        [at(x, y), at(x - h, y + h), at(x + w, y + w), at(x + w - h, y + w + h)], axis=-1
    )
    tilted = cascade.feature_tilted[cascade.node_features]
    offsets = np.where(tilted[:, None, None], slanted, upright)
    return np.ascontiguousarray(offsets.reshape(len(rects), 12), dtype=np.uint64)


# In the compiled loops below every array index is unsigned (np.uint64): numba then skips
# the negative-index wraparound test on each load, which also lets LLVM vectorise the
# row-wide loops (~3x on this evaluator).
U64Array = npt.NDArray[np.uint64]


@numba.njit(cache=True, nogil=True, inline="always")
def _node_value(
    table: IntArray, origin: np.uint64, node: int, node_offsets: U64Array, w: F64Array
) -> float:  # pragma: no cover - compiled; its callers are tested
    """A node's feature at one window: its rects' weighted sums, in the rects' order (a rect
    of weight 0 adds exactly 0.0 to the sum, so it changes nothing)."""
    o = node_offsets
    value = 0.0
    for r in range(3):
        if w[node, r] != 0.0:
            k = 4 * r
            rect = (
                np.int64(table[origin + o[node, k]])
                - table[origin + o[node, k + 1]]
                - table[origin + o[node, k + 2]]
                + table[origin + o[node, k + 3]]
            )
            value += w[node, r] * float(rect)
    return value


@numba.njit(cache=True, nogil=True, inline="always")
def _row_values(
    table: IntArray,
    row: np.uint64,
    n_x: np.uint64,
    node: int,
    node_offsets: U64Array,
    w: F64Array,
    out: F64Array,
) -> None:  # pragma: no cover - compiled; its callers are tested
    """A node's feature at every window of a row (consecutive origins): the same sums as
    _node_value, in a loop the compiler vectorises."""
    o = node_offsets
    a0, a1, a2, a3 = o[node, 0], o[node, 1], o[node, 2], o[node, 3]
    b0, b1, b2, b3 = o[node, 4], o[node, 5], o[node, 6], o[node, 7]
    w0, w1, w2 = w[node, 0], w[node, 1], w[node, 2]
    if w2 == 0.0:
        for i in range(n_x):
            p = row + i
            r0 = np.int64(table[p + a0]) - table[p + a1] - table[p + a2] + table[p + a3]
            r1 = np.int64(table[p + b0]) - table[p + b1] - table[p + b2] + table[p + b3]
            out[i] = w0 * float(r0) + w1 * float(r1)
    else:
        c0, c1, c2, c3 = o[node, 8], o[node, 9], o[node, 10], o[node, 11]
        for i in range(n_x):
            p = row + i
            r0 = np.int64(table[p + a0]) - table[p + a1] - table[p + a2] + table[p + a3]
            r1 = np.int64(table[p + b0]) - table[p + b1] - table[p + b2] + table[p + b3]
            r2 = np.int64(table[p + c0]) - table[p + c1] - table[p + c2] + table[p + c3]
            out[i] = w0 * float(r0) + w1 * float(r1) + w2 * float(r2)


@numba.njit(cache=True, nogil=True, inline="always")
def _list_values(
    table: IntArray,
    row: np.uint64,
    at: U64Array,
    n: np.uint64,
    node: int,
    node_offsets: U64Array,
    w: F64Array,
    out: F64Array,
) -> None:  # pragma: no cover - compiled; its callers are tested
    """As _row_values, at the windows at[:n] of the row only (out[j] for window at[j])."""
    o = node_offsets
    a0, a1, a2, a3 = o[node, 0], o[node, 1], o[node, 2], o[node, 3]
    b0, b1, b2, b3 = o[node, 4], o[node, 5], o[node, 6], o[node, 7]
    w0, w1, w2 = w[node, 0], w[node, 1], w[node, 2]
    if w2 == 0.0:
        for j in range(n):
            p = row + at[j]
            r0 = np.int64(table[p + a0]) - table[p + a1] - table[p + a2] + table[p + a3]
            r1 = np.int64(table[p + b0]) - table[p + b1] - table[p + b2] + table[p + b3]
            out[j] = w0 * float(r0) + w1 * float(r1)
    else:
        c0, c1, c2, c3 = o[node, 8], o[node, 9], o[node, 10], o[node, 11]
        for j in range(n):
            p = row + at[j]
            r0 = np.int64(table[p + a0]) - table[p + a1] - table[p + a2] + table[p + a3]
            r1 = np.int64(table[p + b0]) - table[p + b1] - table[p + b2] + table[p + b3]
            r2 = np.int64(table[p + c0]) - table[p + c1] - table[p + c2] + table[p + c3]
            out[j] = w0 * float(r0) + w1 * float(r1) + w2 * float(r2)


@numba.njit(cache=True, nogil=True, inline="always")
def _two_node_tree(
    table: IntArray,
    row: np.uint64,
    at: U64Array,
    n: np.uint64,
    root: int,
    node_offsets: U64Array,
    node_weights: F64Array,
    node_thresholds: F64Array,
    node_successors: I64Array,
    leaf_values: F64Array,
    dev: F64Array,
    v0: F64Array,
    v1: F64Array,
    totals: F64Array,
) -> None:  # pragma: no cover - compiled; its callers are tested
    """totals[j] += the leaf a two-node tree gives window at[j] (root, then node root + 1
    on one side): both nodes computed for every window, then selected without branches."""
    _list_values(table, row, at, n, root, node_offsets, node_weights, v0)
    _list_values(table, row, at, n, root + 1, node_offsets, node_weights, v1)
    _add_two_node_leaves(
        root, node_thresholds, node_successors, leaf_values, dev, v0, v1, n, totals
    )


@numba.njit(cache=True, nogil=True, inline="always")
def _add_two_node_leaves(
    root: int,
    node_thresholds: F64Array,
    node_successors: I64Array,
    leaf_values: F64Array,
    scale: F64Array,
    v0: F64Array,
    v1: F64Array,
    n: np.uint64,
    totals: F64Array,
) -> None:  # pragma: no cover - compiled; its callers are tested
    """totals[j] += the leaf of a two-node tree (root, then node root + 1 on one side) for
    window j < n, its nodes' feature values v0[j], v1[j] and its normalization scale[j]."""
    inner = root + 1
    left, right = node_successors[root, 0], node_successors[root, 1]
    thr0, thr1 = node_thresholds[root], node_thresholds[inner]
    in_l = leaf_values[-node_successors[inner, 0] - 1]
    in_r = leaf_values[-node_successors[inner, 1] - 1]
    if left == inner:
        leaf_r = leaf_values[-right - 1]
        for j in range(n):
            deep = in_l if v1[j] < thr1 * scale[j] else in_r
            totals[j] += deep if v0[j] < thr0 * scale[j] else leaf_r
    else:
        leaf_l = leaf_values[-left - 1]
        for j in range(n):
            deep = in_l if v1[j] < thr1 * scale[j] else in_r
            totals[j] += leaf_l if v0[j] < thr0 * scale[j] else deep


@numba.njit(cache=True, nogil=True, inline="always")
def _tree_leaf(
    table: IntArray,
    origin: np.uint64,
    norm: float,
    node: int,
    node_offsets: U64Array,
    node_weights: F64Array,
    node_thresholds: F64Array,
    node_successors: I64Array,
    leaf_values: F64Array,
) -> float:  # pragma: no cover - compiled; its callers are tested
    """The leaf value one tree gives one window: at each node, its feature against the
    node's threshold x the window's deviation."""
    while True:
        value = _node_value(table, origin, node, node_offsets, node_weights)
        if value < node_thresholds[node] * norm:
            node = node_successors[node, 0]
        else:
            node = node_successors[node, 1]
        if node < 0:
            return float(leaf_values[-node - 1])


# Below this share of a row's windows still alive, the rest of the cascade runs window by
# window on the survivors; above it, each tree on the whole row (vectorised) is cheaper.
_DENSE_MIN_ALIVE: Final = 0.9


@numba.njit(cache=True, nogil=True)
def _cascade_windows(
    table: IntArray,
    sqsums: F64Array,
    width_px: int,
    height_px: int,
    win_w: int,
    win_h: int,
    step_px: int,
    row_len: int,
    norm_offsets: U64Array,
    node_offsets: U64Array,
    node_weights: F64Array,
    node_thresholds: F64Array,
    node_successors: I64Array,
    tree_roots: I64Array,
    tree_sizes: I64Array,
    stage_trees: I64Array,
    stage_thresholds: F64Array,
    leaf_values: F64Array,
    tail_max: F64Array,
) -> I64Array:  # pragma: no cover - compiled; its callers are tested
    """(K, 2) origins (x, y) of the windows passing every stage, as OpenCV evaluates them:
    features on integral images, compared with threshold x the window's standard deviation
    (over the window less a 1 px border), stage sums of the trees' leaves against the stage
    threshold; a window the first stage rejects skips its right neighbour (OpenCV's step).

    Why not window by window as OpenCV does: most windows of a dashcam row pass the first
    stages, so those run one tree at a time over the whole row, from tables laid out so
    that the row's windows read consecutive addresses (see _phased), which the compiler
    vectorises; once few windows are left, the rest runs window by window on them. Each
    window's sums are taken in the same order as OpenCV's, and the skip depends on the
    first stage alone, so the windows are the same to the bit as evaluating one by one."""
    nw, nh = win_w - 2, win_h - 2
    area = float(nw * nh)
    n_stages = stage_thresholds.size
    n_x = np.uint64((width_px - win_w) // step_px + 1)
    dense_min = _DENSE_MIN_ALIVE * float(n_x)
    q0, q1, q2, q3 = norm_offsets[0], norm_offsets[1], norm_offsets[2], norm_offsets[3]
    norms = np.empty(n_x, dtype=np.float64)
    totals = np.empty(n_x, dtype=np.float64)
    v0 = np.empty(n_x, dtype=np.float64)
    v1 = np.empty(n_x, dtype=np.float64)
    alive = np.zeros(n_x, dtype=np.bool_)
    alive_at = np.empty(n_x, dtype=np.uint64)
    dev = np.empty(n_x, dtype=np.float64)
    found = np.empty((16, 2), dtype=np.int64)
    n_found = 0
    for y in range(0, height_px - win_h + 1, step_px):
        row = np.uint64(y) * np.uint64(row_len)
        for i in range(n_x):
            p = row + i
            s = float(table[p + q0] - table[p + q1] - table[p + q2] + table[p + q3])
            sq = sqsums[p + q0] - sqsums[p + q1] - sqsums[p + q2] + sqsums[p + q3]
            nf = area * sq - s * s
            norms[i] = np.sqrt(nf) if nf > 0 else 1.0
        n_alive = n_x
        st = 0
        # Dense: every tree of a stage over the whole row; windows already rejected are
        # computed too (cheaper than skipping them) and ignored.
        while st < n_stages and n_alive >= dense_min:
            for i in range(n_x):
                totals[i] = 0.0
            for t in range(stage_trees[st], stage_trees[st + 1]):
                root = tree_roots[t]
                if tree_sizes[t] > 2:
                    for i in range(n_x):
                        totals[i] += _tree_leaf(
                            table,
                            row + i,
                            norms[i],
                            root,
                            node_offsets,
                            node_weights,
                            node_thresholds,
                            node_successors,
                            leaf_values,
                        )
                    continue
                _row_values(table, row, n_x, root, node_offsets, node_weights, v0)
                left, right = node_successors[root, 0], node_successors[root, 1]
                thr0 = node_thresholds[root]
                if tree_sizes[t] == 1:
                    leaf_l, leaf_r = leaf_values[-left - 1], leaf_values[-right - 1]
                    for i in range(n_x):
                        totals[i] += leaf_l if v0[i] < thr0 * norms[i] else leaf_r
                    continue
                _row_values(table, row, n_x, root + 1, node_offsets, node_weights, v1)
                _add_two_node_leaves(
                    root,
                    node_thresholds,
                    node_successors,
                    leaf_values,
                    norms,
                    v0,
                    v1,
                    np.uint64(n_x),
                    totals,
                )
            n_alive = np.uint64(0)
            if st == 0:
                # OpenCV's walk along the row: a window rejected by the first stage makes
                # it skip the next window, which is then never a detection.
                walk = np.uint64(0)
                while walk < n_x:
                    alive[walk] = totals[walk] >= stage_thresholds[0]
                    if alive[walk]:
                        n_alive += np.uint64(1)
                        walk += np.uint64(1)
                    else:
                        if walk + np.uint64(1) < n_x:
                            alive[walk + np.uint64(1)] = False
                        walk += np.uint64(2)
            else:
                threshold = stage_thresholds[st]
                for i in range(n_x):
                    alive[i] = alive[i] and totals[i] >= threshold
                    n_alive += np.uint64(alive[i])
            st += 1
        n_left = np.uint64(0)
        for i in range(n_x):
            if alive[i]:
                alive_at[n_left] = i
                n_left += np.uint64(1)
        # Sparse: the remaining stages on the survivors only, one tree at a time over them.
        while st < n_stages and n_left > 0:
            for j in range(n_left):
                totals[j] = 0.0
                dev[j] = norms[alive_at[j]]
            for t in range(stage_trees[st], stage_trees[st + 1]):
                root = tree_roots[t]
                if tree_sizes[t] > 2:
                    for j in range(n_left):
                        totals[j] += _tree_leaf(
                            table,
                            row + alive_at[j],
                            dev[j],
                            root,
                            node_offsets,
                            node_weights,
                            node_thresholds,
                            node_successors,
                            leaf_values,
                        )
                elif tree_sizes[t] == 1:
                    _list_values(table, row, alive_at, n_left, root, node_offsets, node_weights, v0)
                    thr0 = node_thresholds[root]
                    leaf_l = leaf_values[-node_successors[root, 0] - 1]
                    leaf_r = leaf_values[-node_successors[root, 1] - 1]
                    for j in range(n_left):
                        totals[j] += leaf_l if v0[j] < thr0 * dev[j] else leaf_r
                else:
                    _two_node_tree(
                        table,
                        row,
                        alive_at,
                        n_left,
                        root,
                        node_offsets,
                        node_weights,
                        node_thresholds,
                        node_successors,
                        leaf_values,
                        dev,
                        v0,
                        v1,
                        totals,
                    )
                if (t - stage_trees[st]) % 8 == 7:
                    # A window that cannot reach the threshold even with the largest leaf
                    # of every tree left is out now (the margin is far above the rounding
                    # of the sums, so no window the full stage keeps is dropped).
                    bound = stage_thresholds[st] - tail_max[t] - 1e-6
                    kept = np.uint64(0)
                    for j in range(n_left):
                        if totals[j] >= bound:
                            alive_at[kept] = alive_at[j]
                            totals[kept] = totals[j]
                            dev[kept] = dev[j]
                            kept += np.uint64(1)
                    n_left = kept
            kept = np.uint64(0)
            threshold = stage_thresholds[st]
            for j in range(n_left):
                if totals[j] >= threshold:
                    alive_at[kept] = alive_at[j]
                    kept += np.uint64(1)
            n_left = kept
            st += 1
        for j in range(n_left):
            if n_found == found.shape[0]:
                grown = np.empty((2 * n_found, 2), dtype=np.int64)
                grown[:n_found] = found
                found = grown
            found[n_found, 0] = np.int64(alive_at[j]) * step_px
            found[n_found, 1] = y
            n_found += 1
    return found[:n_found].copy()


@dataclass(frozen=True)
class _Level:
    """One pyramid level's tables, shared by every cascade run on it: the upright then the
    tilted integral image, and the squared one, each _phased by the level's window step."""

    width_px: int
    height_px: int
    step_px: int
    table: IntArray
    sqsums: F64Array
    row_len: int


def _level(gray: U8Array, step_px: int) -> _Level:
    h, w = gray.shape
    # int32 sums (half the memory traffic of int64) whenever they cannot overflow: up to
    # 8.4 Mpx, more than any capped detection frame; a larger one gets int64, same results.
    exact32 = gray.size * 255 < 2**31
    sums, sqsums, tilted = cv2.integral3(
        gray, sdepth=cv2.CV_32S if exact32 else cv2.CV_64F, sqdepth=cv2.CV_64F
    )
    int_type = np.int32 if exact32 else np.int64
    upright = _phased(sums.astype(int_type), step_px)
    table = np.concatenate([upright.ravel(), _phased(tilted.astype(int_type), step_px).ravel()])
    sq = _phased(np.asarray(sqsums, dtype=np.float64), step_px).ravel()
    return _Level(w, h, step_px, cast(IntArray, table), cast(F64Array, sq), upright.shape[2])


@functools.lru_cache(maxsize=256)
def _offsets_at(
    name: str, step_px: int, rows: int, row_len: int
) -> tuple[U64Array, npt.NDArray[np.uint64]]:
    """(the window-deviation corners, the nodes' corners) for a level's layout; cached, as
    a video's frames all have the same levels."""
    c = _cascade(name)
    nw, nh = c.win_w - 2, c.win_h - 2
    norm_offsets = _corner_offsets(
        np.array([1, 1 + nw, 1, 1 + nw]), np.array([1, 1, 1 + nh, 1 + nh]), step_px, rows, row_len
    ).astype(np.uint64)
    return norm_offsets, _level_offsets(c, step_px, rows, row_len)


def _run_level(name: str, level: _Level) -> I64Array:
    """(N, 2) top-left corners (x, y) of the level's windows that pass every stage."""
    c = _cascade(name)
    if level.width_px < c.win_w or level.height_px < c.win_h:
        return np.zeros((0, 2), dtype=np.int64)
    norm_offsets, node_offsets = _offsets_at(
        name, level.step_px, level.height_px + 1, level.row_len
    )
    result: I64Array = _cascade_windows(
        level.table,
        level.sqsums,
        level.width_px,
        level.height_px,
        c.win_w,
        c.win_h,
        level.step_px,
        level.row_len,
        norm_offsets,
        node_offsets,
        c.node_weights,
        c.node_thresholds,
        c.node_successors,
        c.tree_roots,
        c.tree_sizes,
        c.stage_trees,
        c.stage_thresholds,
        c.leaf_values,
        c.tail_max,
    )
    return result


def _run_cascade(name: str, gray: U8Array, step_px: int) -> I64Array:
    """(N, 2) top-left corners (x, y) of the windows of `gray` that pass every stage."""
    return _run_level(name, _level(gray, step_px))


def _group(rects: I64Array, min_neighbors: int) -> list[tuple[I64Array, int]]:
    """OpenCV's groupRectangles(eps=0.2): clusters of similar windows, averaged, kept when
    more than min_neighbors windows agree, minus boxes inside a better-supported one."""
    if len(rects) == 0:
        return []
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    r = rects.astype(np.float64)
    x0, y0, w, h = r[:, 0], r[:, 1], r[:, 2], r[:, 3]
    delta = _GROUP_EPS * (np.minimum.outer(w, w) + np.minimum.outer(h, h)) * 0.5
    similar = (
        (np.abs(x0[:, None] - x0[None, :]) <= delta)
        & (np.abs(y0[:, None] - y0[None, :]) <= delta)
        & (np.abs((x0 + w)[:, None] - (x0 + w)[None, :]) <= delta)
        & (np.abs((y0 + h)[:, None] - (y0 + h)[None, :]) <= delta)
    )
    n_groups, labels = connected_components(csr_matrix(similar), directed=False)
    groups: list[tuple[I64Array, int]] = []
    for g in range(n_groups):
        members = r[labels == g]
        count = len(members)
        if count <= min_neighbors:
            continue
        groups.append((np.rint(members.mean(axis=0)).astype(np.int64), count))
    kept = []
    for i, (r1, n1) in enumerate(groups):
        inside = False
        for j, (r2, n2) in enumerate(groups):
            if i == j:
                continue
            dx, dy = round(r2[2] * _GROUP_EPS), round(r2[3] * _GROUP_EPS)
            if (
                r1[0] >= r2[0] - dx
                and r1[1] >= r2[1] - dy
                and r1[0] + r1[2] <= r2[0] + r2[2] + dx
                and r1[1] + r1[3] <= r2[1] + r2[3] + dy
                and (n2 > max(3, n1) or n1 < 3)
            ):
                inside = True
                break
        if not inside:
            kept.append((r1, n1))
    return kept


def detect_multiscale(
    name: str,
    gray: U8Array,
    scale_factor: float,
    min_w_px: int,
    min_neighbors: int,
    levels: dict[float, _Level] | None = None,
) -> list[tuple[I64Array, int]]:
    """One cascade over an image pyramid: (x, y, w, h) boxes in px of `gray`, with support.
    `levels`: the pyramid's tables by scale factor, filled here and reused by the next
    cascade run on the same image (they all start at factor 1 with the default config)."""
    cascade = _cascade(name)
    levels = {} if levels is None else levels
    h, w = gray.shape
    raw: list[I64Array] = []
    # Start at the scale where the window is min_w_px wide; OpenCV steps windows by 2 px
    # below a pyramid factor of 2 and by 1 px above it.
    factor = max(1.0, min_w_px / cascade.win_w)
    while True:
        sw, sh = round(w / factor), round(h / factor)
        if sw < cascade.win_w or sh < cascade.win_h:
            break
        level = levels.get(factor)
        if level is None:
            scaled = gray if (sw, sh) == (w, h) else _resized(gray, (sw, sh), cv2.INTER_LINEAR)
            level = levels[factor] = _level(scaled, 1 if factor > 2 else 2)
        corners = _run_level(name, level)
        if len(corners):
            size = np.array(
                [round(cascade.win_w * factor), round(cascade.win_h * factor)], dtype=np.int64
            )
            xy = np.rint(corners * factor).astype(np.int64)
            raw.append(np.hstack([xy, np.broadcast_to(size, xy.shape)]))
        factor *= scale_factor
    return _group(np.vstack(raw) if raw else np.zeros((0, 4), dtype=np.int64), min_neighbors)


def _resized(
    gray: U8Array, size_px: tuple[int, int], interpolation: int = cv2.INTER_AREA
) -> U8Array:
    return np.asarray(cv2.resize(gray, size_px, interpolation=interpolation), dtype=np.uint8)


def detect(rgb: U8Array, config: PrivacyConfig) -> list[Box]:
    """Faces and plates in an RGB frame (H, W, 3) uint8; boxes in px of that frame."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB frame, got {rgb.shape} {rgb.dtype}")
    return detect_gray(np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), dtype=np.uint8), config)


def detect_gray(gray: U8Array, config: PrivacyConfig) -> list[Box]:
    """As detect, on the frame's luma (H, W) uint8 (the video decoder gives it for free)."""
    h, w = gray.shape
    scale = min(1.0, config.max_width_px / w)
    small = gray if scale == 1.0 else _resized(gray, (round(w * scale), round(h * scale)))
    # Histogram equalisation, as OpenCV's samples do: dashcam frames are often dim or hazy.
    small = np.asarray(cv2.equalizeHist(small), dtype=np.uint8)
    sw = small.shape[1]
    found: list[tuple[Kind, I64Array, int]] = []
    # Pyramid levels shared by the cascades run on the same image (and on its mirror).
    levels: dict[float, _Level] = {}
    mirror_levels: dict[float, _Level] = {}
    if config.faces:
        for r, n in detect_multiscale(
            "frontal",
            small,
            config.scale_factor,
            config.min_face_px,
            config.min_neighbors_face,
            levels,
        ):
            found.append(("face", r, n))
        for mirrored in (False, True):
            img = np.ascontiguousarray(small[:, ::-1]) if mirrored else small
            for r, n in detect_multiscale(
                "profile",
                img,
                config.scale_factor,
                config.min_face_px,
                config.min_neighbors_face,
                mirror_levels if mirrored else levels,
            ):
                if mirrored:
                    r = np.array([sw - r[0] - r[2], r[1], r[2], r[3]], dtype=np.int64)
                found.append(("face", r, n))
    if config.plates:
        for r, n in detect_multiscale(
            "plate",
            small,
            config.scale_factor,
            config.min_plate_w_px,
            config.min_neighbors_plate,
            levels,
        ):
            found.append(("plate", r, n))
    boxes = [
        Box(
            kind,
            max(0, math.floor(r[0] / scale)),
            max(0, math.floor(r[1] / scale)),
            min(w, math.ceil((r[0] + r[2]) / scale)),
            min(h, math.ceil((r[1] + r[3]) / scale)),
            n,
        )
        for kind, r, n in found
    ]
    return sorted(boxes, key=lambda b: (b.kind, b.y0, b.x0, b.x1, b.y1))


# --------------------------------------------------------------------------- blurring


def grown_box(
    box: Box, config: PrivacyConfig, scale_xy: tuple[float, float], size_px: tuple[int, int]
) -> tuple[int, int, int, int]:
    """The area blurred for a box: grown by the margin, scaled to an image of size_px
    (width, height), clipped to it; (x0, y0, x1, y1), empty when x1 <= x0 or y1 <= y0."""
    sx, sy = scale_xy
    w, h = size_px
    mx = config.margin_frac * (box.x1 - box.x0)
    my = config.margin_frac * (box.y1 - box.y0)
    x0, x1 = max(0, math.floor((box.x0 - mx) * sx)), min(w, math.ceil((box.x1 + mx) * sx))
    y0, y1 = max(0, math.floor((box.y0 - my) * sy)), min(h, math.ceil((box.y1 + my) * sy))
    return x0, y0, x1, y1


def blur_boxes(
    image: U8Array,
    boxes: list[Box],
    config: PrivacyConfig,
    scale_xy: tuple[float, float] = (1.0, 1.0),
) -> U8Array:
    """A copy of image (H, W) or (H, W, C) with each box (in px of the detection frame,
    scaled by scale_xy to this image) grown by the margin, pixelated and smoothed; the
    image itself when there are no boxes."""
    if not boxes:
        return image
    out = image.copy()
    h, w = image.shape[:2]
    for box in boxes:
        x0, y0, x1, y1 = grown_box(box, config, scale_xy, (w, h))
        if x1 > x0 and y1 > y0:
            out[y0:y1, x0:x1] = _obscure(out[y0:y1, x0:x1], config.cells_per_side)
    return out


def _obscure(region: U8Array, cells_per_side: int) -> U8Array:
    """Pixelate into cells of ~short side / cells_per_side, then smooth the cell edges (a
    plain mosaic's sharp edges still outline a face)."""
    rh, rw = region.shape[:2]
    cell_px = max(1.0, min(rh, rw) / cells_per_side)
    small = cv2.resize(
        region,
        (max(1, round(rw / cell_px)), max(1, round(rh / cell_px))),
        interpolation=cv2.INTER_AREA,
    )
    mosaic = cv2.resize(small, (rw, rh), interpolation=cv2.INTER_NEAREST)
    k = max(3, int(cell_px) | 1)
    return np.asarray(cv2.GaussianBlur(mosaic, (k, k), 0), dtype=np.uint8).reshape(region.shape)


def blur_private(rgb: U8Array, config: PrivacyConfig) -> tuple[U8Array, list[Box]]:
    """Detect and blur in one call: (the blurred frame, the boxes)."""
    boxes = detect(rgb, config)
    return blur_boxes(rgb, boxes, config), boxes
