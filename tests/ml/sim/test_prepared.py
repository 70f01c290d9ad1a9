"""ml.sim.prepared: a simulated world annotated, mapped and refined as the product's jobs would.

Uses the session's `tiny_world` (tests/ml/conftest.py): four 90 s drives on the grid town,
one held out.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ml.data.record import read_manifest
from ml.roadmap.mapjson import road_map_from_json
from ml.sim.prepared import MANIFEST, MAP, prepare_world


def test_the_manifest_splits_by_drive(tiny_world: Path) -> None:
    records = read_manifest(tiny_world / MANIFEST)
    splits = [r.split for r in records]
    assert len(records) == 4
    assert splits.count("test") == 1 and splits.count("train") == 3
    assert len({r.drive_id for r in records}) == 4
    for record in records:
        assert record.frames().t_s.size > 0


def test_labels_are_in_the_area_frame_near_the_truth(tiny_world: Path) -> None:
    # Labels come from phone GPS (never the truth), refined on the map: a few metres off.
    for record in read_manifest(tiny_world / MANIFEST):
        labels = record.labels()
        with np.load(tiny_world / "truth" / f"{record.drive_id}.npz") as npz:
            truth = {k: npz[k] for k in npz.files}
        true_xy = np.stack((truth["true_x_m"], truth["true_y_m"]), axis=1)
        valid = np.asarray(labels["state_valid"], bool)
        assert valid.mean() > 0.8
        xy = np.stack((labels["x_m"], labels["y_m"]), axis=1)
        assert xy.shape == true_xy.shape
        err_m = np.linalg.norm(xy[valid] - true_xy[valid], axis=1)
        assert float(np.median(err_m)) < 5.0, record.drive_id
        dh = np.angle(
            np.exp(1j * (labels["heading_rad"][valid] - truth["true_heading_rad"][valid]))
        )
        moving = truth["true_speed_mps"][valid] > 2.0
        assert float(np.median(np.abs(dh[moving]))) < math.radians(10)


def test_the_map_loads_and_covers_the_drives(tiny_world: Path) -> None:
    doc = json.loads((tiny_world / MAP).read_text())
    road_map, _frame = road_map_from_json(doc)
    assert len(road_map.segments) > 4
    samples = np.concatenate([road_map.samples(seg_id)[1] for seg_id in road_map.segments])
    for record in read_manifest(tiny_world / MANIFEST):
        labels = record.labels()
        xy = np.stack((labels["x_m"], labels["y_m"]), axis=1)[np.asarray(labels["state_valid"])]
        d = np.min(np.linalg.norm(xy[::25, None, :] - samples[None], axis=2), axis=1)
        assert float(np.median(d)) < 5.0


def test_truth_flags_occlusion_per_frame(tiny_world: Path) -> None:
    for record in read_manifest(tiny_world / MANIFEST):
        with np.load(tiny_world / "truth" / f"{record.drive_id}.npz") as truth:
            assert truth["occluded"].dtype == np.bool_
            assert truth["occluded"].size == record.frames().t_s.size


def test_a_rerun_reuses_everything(tiny_world: Path) -> None:
    stamps = {p: p.stat().st_mtime_ns for p in tiny_world.rglob("*.npz")}
    said: list[str] = []
    prepare_world(tiny_world.parent / "world", tiny_world, say=said.append)
    assert not any("building the map" in m for m in said)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
