"""Localization metrics, paper § Learning to Localize, Experiments (Table 1).

Per method: the response (share of frames with an answer: a valid dot for the segmentation
nets, always for a regression), the mean and median position error in metres over the frames
that answered, and the same for orientation (its own response: frames with a heading; errors
in degrees, angle differences wrapped to [0, 180]). The paper reports errors over the answered
frames only, so a method that keeps quiet when unsure is not charged for it there; its
response says how often it answered, and ``pos_within_m`` (share of ALL frames within a
distance) puts both in one number.

Everything is computed per drive and pooled over the drives (pooled = over all frames, so a
longer drive weighs more), and for named subsets (a mask: the frames with a large vehicle in
view, from the world's truth).

Undefined figures (no frame answered) are None, so a JSON table can hold them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from ml.postprocess import Estimates

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

Metrics = dict[str, float | int | None]

# Shares of all frames within these distances, reported beside the paper's figures.
WITHIN_M = (5.0, 10.0, 25.0)


def position_errors_m(pred_xy_m: npt.ArrayLike, true_xy_m: npt.ArrayLike) -> FloatArray:
    """Euclidean errors (N,); NaN where the prediction is NaN."""
    p = np.asarray(pred_xy_m, dtype=np.float64).reshape(-1, 2)
    t = np.asarray(true_xy_m, dtype=np.float64).reshape(-1, 2)
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and true {t.shape} positions differ in shape")
    return np.asarray(np.hypot(p[:, 0] - t[:, 0], p[:, 1] - t[:, 1]), dtype=np.float64)


def heading_errors_deg(pred_rad: npt.ArrayLike, true_rad: npt.ArrayLike) -> FloatArray:
    """|pred - true| wrapped to [0, 180] degrees (N,); NaN where the prediction is NaN."""
    p = np.asarray(pred_rad, dtype=np.float64).ravel()
    t = np.asarray(true_rad, dtype=np.float64).ravel()
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and true {t.shape} headings differ in shape")
    diff = np.abs((p - t + np.pi) % (2.0 * np.pi) - np.pi)
    return np.asarray(np.degrees(diff), dtype=np.float64)


def _stat(values: FloatArray, fn: str) -> float | None:
    if values.size == 0:
        return None
    return float(np.mean(values) if fn == "mean" else np.median(values))


def localization_metrics(
    pred_xy_m: npt.ArrayLike,
    pred_heading_rad: npt.ArrayLike,
    valid: npt.ArrayLike,
    heading_valid: npt.ArrayLike,
    true_xy_m: npt.ArrayLike,
    true_heading_rad: npt.ArrayLike,
    mask: npt.ArrayLike | None = None,
) -> Metrics:
    """Table 1's figures over the frames (N,) selected by mask (default all).

    -> n_frames, response, pos_mean_m, pos_median_m, orient_response, orient_mean_deg,
    orient_median_deg, pos_p90_m, and pos_within_<d>m (share of the selected frames answered
    within d metres) for d in WITHIN_M. A frame with a non-finite prediction counts as no
    answer whatever its valid flag says.
    """
    pos_err = position_errors_m(pred_xy_m, true_xy_m)
    head_err = heading_errors_deg(pred_heading_rad, true_heading_rad)
    n = pos_err.size
    v = np.asarray(valid, dtype=bool).ravel()
    hv = np.asarray(heading_valid, dtype=bool).ravel()
    sel = np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).ravel()
    if not (v.shape == hv.shape == sel.shape == head_err.shape == (n,)):
        raise ValueError("valid, heading_valid, mask and the headings must all be (N,)")
    answered = sel & v & np.isfinite(pos_err)
    oriented = sel & hv & np.isfinite(head_err)
    n_sel = int(sel.sum())
    pe, he = pos_err[answered], head_err[oriented]
    out: Metrics = {
        "n_frames": n_sel,
        "response": float(answered.sum() / n_sel) if n_sel else None,
        "pos_mean_m": _stat(pe, "mean"),
        "pos_median_m": _stat(pe, "median"),
        "orient_response": float(oriented.sum() / n_sel) if n_sel else None,
        "orient_mean_deg": _stat(he, "mean"),
        "orient_median_deg": _stat(he, "median"),
        "pos_p90_m": float(np.percentile(pe, 90)) if pe.size else None,
    }
    for d in WITHIN_M:
        out[f"pos_within_{d:g}m"] = float(np.sum(pe <= d) / n_sel) if n_sel else None
    return out


def estimate_metrics(
    estimates: Estimates,
    true_xy_m: npt.ArrayLike,
    true_heading_rad: npt.ArrayLike,
    mask: npt.ArrayLike | None = None,
) -> Metrics:
    """localization_metrics of an ml.postprocess.Estimates."""
    return localization_metrics(
        estimates.xy_m,
        estimates.heading_rad,
        estimates.valid,
        estimates.heading_valid,
        true_xy_m,
        true_heading_rad,
        mask,
    )


def localization_report(
    drive_ids: npt.ArrayLike,
    pred_xy_m: npt.ArrayLike,
    pred_heading_rad: npt.ArrayLike,
    valid: npt.ArrayLike,
    heading_valid: npt.ArrayLike,
    true_xy_m: npt.ArrayLike,
    true_heading_rad: npt.ArrayLike,
    subsets: Mapping[str, npt.ArrayLike] | None = None,
) -> dict[str, object]:
    """Metrics pooled, per drive and per subset: drive_ids (N,) names each frame's drive.

    -> {"pooled": Metrics, "drives": {drive_id: Metrics},
        "subsets": {name: {"pooled": Metrics, "drives": {drive_id: Metrics}}}}
    """
    ids = np.asarray(drive_ids).ravel()
    args = (pred_xy_m, pred_heading_rad, valid, heading_valid, true_xy_m, true_heading_rad)
    drives = sorted({str(d) for d in ids})

    def block(mask: BoolArray) -> dict[str, object]:
        return {
            "pooled": localization_metrics(*args, mask=mask),
            "drives": {
                d: localization_metrics(*args, mask=mask & (ids.astype(str) == d)) for d in drives
            },
        }

    everything = block(np.ones(ids.size, dtype=bool))
    report: dict[str, object] = dict(everything)
    report["subsets"] = {
        name: block(np.asarray(m, dtype=bool).ravel()) for name, m in (subsets or {}).items()
    }
    return report
