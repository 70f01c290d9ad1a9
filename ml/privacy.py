"""Faces and number plates found and blurred in camera frames before they are kept (issue 19.6).

Detector: OpenCV's Haar cascades (frontal face `alt2`, profile face, run on the frame and on
its mirror image for the other profile, and the number-plate cascade), evaluated here.
Why not `cv2.CascadeClassifier`: OpenCV 5 dropped the legacy cascade classifier and its
`cv2.data.haarcascades` files, and the YuNet face detector it kept needs an ONNX model that
no installed package ships (nothing may be downloaded at run time). The cascades' XML files
come from the opencv-python-headless 4.10.0.84 wheel (`cv2/data/`, Intel License Agreement,
BSD-style, its text kept inside each file) and ship gzipped in `ml/privacy_data/`. The
evaluation is a numba-compiled loop over the windows (numpy whole-array passes were ~5x
slower: the later stages touch few windows but many features). It follows OpenCV's own
(integral images, window variance normalised over the window less a 1 px border, boosted
trees, stage thresholds, the first-stage skip, `groupRectangles`; checked against
OpenCV 4.10's CascadeClassifier on the same photos, boxes within 1 px), so the cascades'
trained thresholds keep their meaning; it is deterministic (no threads, no randomness).

Dashcam frames: faces and plates are small and far. Detection runs on the decoded frame
before it is scaled down to the training sizes (capped at `max_width_px` for its cost, see
PrivacyConfig), where a 30 px face would shrink to 5 px and no detector could find it.

Blurring: each box, grown by a margin, is pixelated into cells of about a fifth of its short
side and then smoothed, so neither identity nor plate text survives; the boxes are applied at
every stored resolution (the caller scales them). A frame without detections is returned
unchanged, bit for bit.
"""

from __future__ import annotations

import functools
import gzip
import math
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Final, Literal

import cv2
import numba
import numpy as np
import numpy.typing as npt

U8Array = npt.NDArray[np.uint8]
F64Array = npt.NDArray[np.float64]
I64Array = npt.NDArray[np.int64]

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
    # pixels: ~2 s of (loaded) CPU per 848x480 frame uncapped, ~0.7 s at 640 px
    # (bench/privacy.py); at 640 px a face needs >= 60 px in a 1920 px frame.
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


def _numbers(text: str | None) -> list[float]:
    return [float(v) for v in (text or "").split()]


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
    return _Cascade(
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
    )


def _level_offsets(cascade: _Cascade, stride: int, tilted_at: int) -> I64Array:
    """(F, 3, 4) flat offsets of each feature rect's corners from a window's origin in one
    table holding the upright integral image, then the tilted one from `tilted_at` (OpenCV's
    CV_SUM_OFFSETS / CV_TILTED_OFFSETS: rect sum = t[p0] - t[p1] - t[p2] + t[p3])."""
    x, y, w, h = (cascade.feature_rects[..., k] for k in range(4))
    upright = np.stack(
        [x + y * stride, x + w + y * stride, x + (y + h) * stride, x + w + (y + h) * stride],
        axis=-1,
    )
    slanted = tilted_at + np.stack(
        [
            x + y * stride,
            x - h + (y + h) * stride,
            x + w + (y + w) * stride,
            x + w - h + (y + w + h) * stride,
        ],
        axis=-1,
    )
    offsets: I64Array = np.where(cascade.feature_tilted[:, None, None], slanted, upright)
    return offsets


@numba.njit(cache=True, nogil=True)
def _cascade_windows(
    table: I64Array,
    sqsums: F64Array,
    width_px: int,
    height_px: int,
    win_w: int,
    win_h: int,
    step_px: int,
    offsets: I64Array,
    feature_weights: F64Array,
    stage_trees: I64Array,
    stage_thresholds: F64Array,
    tree_nodes: I64Array,
    tree_leaves: I64Array,
    node_children: I64Array,
    node_features: I64Array,
    node_thresholds: F64Array,
    leaf_values: F64Array,
) -> I64Array:  # pragma: no cover - compiled; its callers are tested
    """(K, 2) origins (x, y) of the windows passing every stage, as OpenCV evaluates them:
    features on integral images, compared with threshold x the window's standard deviation
    (over the window less a 1 px border), stage sums of the trees' leaves against the stage
    threshold; a window the first stage rejects skips its right neighbour (OpenCV's step)."""
    stride = width_px + 1
    nw, nh = win_w - 2, win_h - 2
    area = float(nw * nh)
    xs = []
    ys = []
    for y in range(0, height_px - win_h + 1, step_px):
        x = 0
        while x <= width_px - win_w:
            base = y * stride + x
            p0 = base + stride + 1
            p3 = p0 + nh * stride + nw
            s = float(table[p0] - table[p0 + nw] - table[p3 - nw] + table[p3])
            sq = sqsums[p0] - sqsums[p0 + nw] - sqsums[p3 - nw] + sqsums[p3]
            nf = area * sq - s * s
            norm = np.sqrt(nf) if nf > 0 else 1.0
            rejected_at = -1
            for st in range(stage_thresholds.size):
                total = 0.0
                for t in range(stage_trees[st], stage_trees[st + 1]):
                    n = 0
                    while True:
                        node = tree_nodes[t] + n
                        f = node_features[node]
                        value = 0.0
                        for r in range(3):
                            weight = feature_weights[f, r]
                            if weight != 0.0:
                                rect = (
                                    table[base + offsets[f, r, 0]]
                                    - table[base + offsets[f, r, 1]]
                                    - table[base + offsets[f, r, 2]]
                                    + table[base + offsets[f, r, 3]]
                                )
                                value += weight * float(rect)
                        if value < node_thresholds[node] * norm:
                            child = node_children[node, 0]
                        else:
                            child = node_children[node, 1]
                        if child <= 0:
                            total += leaf_values[tree_leaves[t] - child]
                            break
                        n = child
                if total < stage_thresholds[st]:
                    rejected_at = st
                    break
            if rejected_at < 0:
                xs.append(x)
                ys.append(y)
            x += 2 * step_px if rejected_at == 0 else step_px
    out = np.empty((len(xs), 2), dtype=np.int64)
    for i in range(len(xs)):
        out[i, 0] = xs[i]
        out[i, 1] = ys[i]
    return out


def _run_cascade(cascade: _Cascade, gray: U8Array, step_px: int) -> I64Array:
    """(N, 2) top-left corners (x, y) of the windows of `gray` that pass every stage."""
    h, w = gray.shape
    if w < cascade.win_w or h < cascade.win_h:
        return np.zeros((0, 2), dtype=np.int64)
    sums, sqsums, tilted = cv2.integral3(gray, sdepth=cv2.CV_32S, sqdepth=cv2.CV_64F)
    table = np.concatenate([sums.ravel(), tilted.ravel()]).astype(np.int64)
    c = cascade
    result: I64Array = _cascade_windows(
        table,
        np.ascontiguousarray(sqsums, dtype=np.float64).ravel(),
        w,
        h,
        c.win_w,
        c.win_h,
        step_px,
        _level_offsets(c, w + 1, sums.size),
        c.feature_weights,
        c.stage_trees,
        c.stage_thresholds,
        c.tree_nodes,
        c.tree_leaves,
        c.node_children,
        c.node_features,
        c.node_thresholds,
        c.leaf_values,
    )
    return result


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
    name: str, gray: U8Array, scale_factor: float, min_w_px: int, min_neighbors: int
) -> list[tuple[I64Array, int]]:
    """One cascade over an image pyramid: (x, y, w, h) boxes in px of `gray`, with support."""
    cascade = _cascade(name)
    h, w = gray.shape
    raw: list[I64Array] = []
    # Start at the scale where the window is min_w_px wide; OpenCV steps windows by 2 px
    # below a pyramid factor of 2 and by 1 px above it.
    factor = max(1.0, min_w_px / cascade.win_w)
    while True:
        sw, sh = round(w / factor), round(h / factor)
        if sw < cascade.win_w or sh < cascade.win_h:
            break
        scaled = gray if (sw, sh) == (w, h) else _resized(gray, (sw, sh), cv2.INTER_LINEAR)
        corners = _run_cascade(cascade, scaled, 1 if factor > 2 else 2)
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
    if config.faces:
        for r, n in detect_multiscale(
            "frontal", small, config.scale_factor, config.min_face_px, config.min_neighbors_face
        ):
            found.append(("face", r, n))
        for mirrored in (False, True):
            img = np.ascontiguousarray(small[:, ::-1]) if mirrored else small
            for r, n in detect_multiscale(
                "profile", img, config.scale_factor, config.min_face_px, config.min_neighbors_face
            ):
                if mirrored:
                    r = np.array([sw - r[0] - r[2], r[1], r[2], r[3]], dtype=np.int64)
                found.append(("face", r, n))
    if config.plates:
        for r, n in detect_multiscale(
            "plate", small, config.scale_factor, config.min_plate_w_px, config.min_neighbors_plate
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
