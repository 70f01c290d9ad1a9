"""Frame labels refined against the fleet's map: each drive's slow GPS error taken off.

A phone's GPS error is slow (tens of seconds, metres): one drive's smoother cannot tell it
from the road, so GPS-only labels keep most of it (issue 5: position RMS ~0.7 x the raw
fixes'). The map build sees every drive at once: align_passes (ml.roadmap.align)
estimates each pass's slow error as the part of its lateral residuals that all the segments
it crosses share, where many other drives pin the road. Taking that estimate off the labels
is the multi-drive consensus a single drive lacks (the drive world, 20 drives of 10 min,
seeds 2026 / 7 / 11: label position RMS 0.66 / 0.61 / 0.65 x the raw fixes' -> 0.51 / 0.46 /
0.46 on proposed nodes, 0.55 / 0.52 / 0.46 on the true nodes; bench/annotate_refine.py).

The estimate is a time series per drive, on the GPS clock, in the area's frame: err(t), with
truth = smoothed - err. Labels keep their own frame (the drive's); positions move through
WGS84, so the two frames never need to agree. Only the frame's own position moves: its
heading, its 7 s future (ego frame), speeds and steering stay as the GPS gave them. Moving
each future point by err at its own time measured worse (ADE 1.38 -> 1.58 m, 7 s speed MAE
0.21 -> 0.24 m/s on the same world): over 7 s the slow error barely changes, while its
estimate, linear between knots 2 s apart, carries noise of its own.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter1d

from ml.annotate import AnnotateConfig, smooth_track
from ml.geo import LocalFrame
from ml.track import Track

FloatArray = npt.NDArray[np.float64]

# A label further than this from every estimate of its drive's error is left as it was: the
# error is only known where the drive was inside the area, and it decorrelates in ~30 s.
MAX_EXTRAPOLATION_S = 5.0
# The estimate is linear between knots 2 s apart and follows some of the pass's white noise
# too; the error itself decorrelates in ~30 s. Smoothing it over 10 s (Gaussian sigma) measured
# better on the drive world (seed 2026 / 7, label RMS on the true nodes 3.93 / 3.78 m -> 3.55 /
# 3.49 m, on proposed nodes 3.39 / 3.20 -> 3.32 / 3.17 m) and on the tests' block.
SMOOTH_S = 10.0


@dataclass(frozen=True)
class DriveCorrection:
    """One drive's estimated slow GPS error: err_m (M, 2) at t_s (M,), area frame, metres."""

    t_s: FloatArray
    err_m: FloatArray

    def at(self, t_s: npt.ArrayLike) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """err (N, 2) at t_s (N,), and where it is known (within MAX_EXTRAPOLATION_S)."""
        t = np.asarray(t_s, dtype=np.float64).ravel()
        err = np.zeros((t.size, 2))
        if self.t_s.size == 0:
            return err, np.zeros(t.size, dtype=bool)
        after = np.searchsorted(self.t_s, t)
        last = self.t_s.size - 1
        gap = np.minimum(
            np.abs(t - self.t_s[np.clip(after - 1, 0, last)]),
            np.abs(t - self.t_s[np.clip(after, 0, last)]),
        )
        known = np.isfinite(t) & (gap <= MAX_EXTRAPOLATION_S)
        for axis in range(2):
            err[:, axis] = np.interp(t, self.t_s, self.err_m[:, axis])
        err[~known] = 0.0
        return err, known


def drive_corrections(
    owners: Sequence[str],
    times_s: Sequence[FloatArray],
    tracks_xy_m: Sequence[FloatArray],
    aligned_xy_m: Sequence[FloatArray],
    smooth_s: float = SMOOTH_S,
) -> dict[str, DriveCorrection]:
    """Per drive, its pieces' (track - aligned), each Gaussian-smoothed over smooth_s, joined
    in time order.

    owners[i], times_s[i] (K_i,): the drive and GPS-clock times (uniform) of track piece i;
    tracks_xy_m[i], aligned_xy_m[i] (K_i, 2): the piece before and after align_passes.
    """
    pieces: dict[str, list[tuple[FloatArray, FloatArray]]] = {}
    for owner, t, raw, fixed in zip(owners, times_s, tracks_xy_m, aligned_xy_m, strict=True):
        t = np.asarray(t, dtype=np.float64)
        err = np.asarray(raw, dtype=np.float64) - fixed
        if smooth_s > 0 and t.size > 1:
            dt = float(np.median(np.diff(t)))
            err = gaussian_filter1d(err, smooth_s / dt, axis=0, mode="nearest")
        pieces.setdefault(owner, []).append((t, err))
    out = {}
    for owner, parts in pieces.items():
        t = np.concatenate([p[0] for p in parts])
        err = np.concatenate([p[1] for p in parts])
        order = np.argsort(t, kind="stable")
        out[owner] = DriveCorrection(t[order], err[order])
    return out


def corrections_npz(corrections: dict[str, DriveCorrection], frame: LocalFrame) -> bytes:
    """One .npz: `<drive>/t_s`, `<drive>/err_m` per drive, and the frame's origin."""
    arrays: dict[str, Any] = {
        "frame_origin_deg": np.array([frame.origin_lat_deg, frame.origin_lon_deg])
    }
    for owner, corr in sorted(corrections.items()):
        arrays[f"{owner}/t_s"] = corr.t_s
        arrays[f"{owner}/err_m"] = corr.err_m.astype(np.float32)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def load_corrections(data: bytes) -> tuple[dict[str, DriveCorrection], LocalFrame]:
    with np.load(io.BytesIO(data)) as npz:
        lat, lon = (float(v) for v in npz["frame_origin_deg"])
        owners = sorted({k.rsplit("/", 1)[0] for k in npz.files if "/" in k})
        out = {
            o: DriveCorrection(npz[f"{o}/t_s"], npz[f"{o}/err_m"].astype(np.float64))
            for o in owners
        }
    return out, LocalFrame(lat, lon)


def _corrected_local(
    x_m: FloatArray,
    y_m: FloatArray,
    err_m: FloatArray,
    label_frame: LocalFrame,
    area_frame: LocalFrame,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(x, y) in the label frame minus err (area frame) -> new x, y, lat, lon."""
    lat, lon = label_frame.to_wgs84(x_m, y_m)
    ax, ay = area_frame.to_local(lat, lon)
    lat2, lon2 = area_frame.to_wgs84(ax - err_m[:, 0], ay - err_m[:, 1])
    x2, y2 = label_frame.to_local(lat2, lon2)
    return x2, y2, lat2, lon2


def refine_labels(
    labels: dict[str, np.ndarray],
    label_frame: LocalFrame,
    correction: DriveCorrection,
    area_frame: LocalFrame,
) -> dict[str, np.ndarray]:
    """A copy of a drive's labels (ml.annotate.label_frames) with its slow error taken off.

    Adds `map_refined` (N,) bool: the frame's position was corrected (its state was valid
    and the error was known at its time). Futures, speeds and steering are kept: they are
    relative to the frame's pose, which moves as a whole (see the module comment).
    """
    out = {k: np.array(v, copy=True) for k, v in labels.items()}
    t = np.asarray(labels["t_s"], dtype=np.float64)
    err, known = correction.at(t)
    rows = np.flatnonzero(known & labels["state_valid"].astype(bool))
    out["map_refined"] = np.zeros(t.size, dtype=bool)
    out["map_refined"][rows] = True
    if rows.size == 0:
        return out
    x, y, lat, lon = _corrected_local(
        labels["x_m"][rows], labels["y_m"][rows], err[rows], label_frame, area_frame
    )
    out["x_m"][rows], out["y_m"][rows] = x, y
    out["lat_deg"][rows], out["lon_deg"][rows] = lat, lon
    return out


def sampled_passes(
    track: Track, frame: LocalFrame, dt_s: float, config: AnnotateConfig | None = None
) -> list[tuple[FloatArray, FloatArray]]:
    """A track cleaned, smoothed and sampled every dt_s in `frame`: (t_s (K,), xy_m (K, 2))
    per unbroken segment, finite samples only; the map build's input."""
    drive = smooth_track(track, config or AnnotateConfig(), frame)
    out = []
    for seg in drive.segments:
        t = np.arange(seg.t_start_s, seg.t_end_s, dt_s)
        xy = seg.position_at(t)
        ok = np.isfinite(xy).all(axis=1)
        if ok.sum() >= 2:
            out.append((t[ok], xy[ok]))
    return out


def clip_passes(
    passes: Sequence[tuple[FloatArray, FloatArray]], box_m: tuple[float, float, float, float]
) -> list[tuple[FloatArray, FloatArray]]:
    """The runs of each pass inside box_m (x_min, y_min, x_max, y_max): a drive that leaves
    the area and comes back gives two pieces; runs of fewer than 2 samples are dropped."""
    x0, y0, x1, y1 = box_m
    out = []
    for t, xy in passes:
        inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
        edges = np.flatnonzero(np.diff(np.concatenate(([0], inside.astype(np.int8), [0]))))
        out += [
            (t[a:b], xy[a:b]) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= 2
        ]
    return out
