"""DriveRecord and the manifest: round trips, relative paths, labels, no drive in two splits."""

import json
from pathlib import Path

import numpy as np
import pytest

from ml.data.record import DriveRecord, read_manifest, write_manifest
from tests.ml.data.conftest import write_labels


def _record(root: Path, drive_id: str, split: str, frames_dir: Path) -> DriveRecord:
    labels = write_labels(root / f"{drive_id}-labels.npz", n=30)
    return DriveRecord(drive_id, frames_dir, labels, 3, split, "ab" * 32)


def test_json_round_trip_absolute_and_relative(tmp_path: Path, frames_dir: Path) -> None:
    rec = _record(tmp_path, "d1", "train", frames_dir)
    assert DriveRecord.from_json(rec.to_json()) == rec
    rel = rec.to_json(relative_to=tmp_path)
    assert rel["labels_path"] == "d1-labels.npz"
    assert DriveRecord.from_json(rel, base_dir=tmp_path) == rec
    gps_only = DriveRecord("d2", frames_dir, rec.labels_path, None, "test", "cd" * 32)
    assert DriveRecord.from_json(json.loads(json.dumps(gps_only.to_json()))) == gps_only


def test_frames_and_labels_load(tmp_path: Path, frames_dir: Path) -> None:
    rec = _record(tmp_path, "d1", "train", frames_dir)
    store = rec.frames(rgb_size_px=(32, 18))
    assert len(store) == 30 and store[0][0].shape == (18, 32, 3)
    labels = rec.labels()
    assert labels["future_xy_m"].shape == (30, 7, 2)
    assert labels["future_steering_rad"].shape == (30, 7)
    assert labels["state_valid"].dtype == bool


def test_labels_missing_a_key_are_refused(tmp_path: Path, frames_dir: Path) -> None:
    rec = _record(tmp_path, "d1", "train", frames_dir)
    with np.load(rec.labels_path) as npz:
        arrays = {k: npz[k] for k in npz.files if k != "future_valid"}
    np.savez(rec.labels_path.with_suffix(".bad.npz"), **arrays)
    bad = DriveRecord("d1", frames_dir, rec.labels_path.with_suffix(".bad.npz"), 3, "train", "x")
    with pytest.raises(ValueError, match="future_valid"):
        bad.labels()


def test_invalid_records_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="split"):
        DriveRecord("d1", tmp_path, tmp_path / "l.npz", None, "val", "k")
    with pytest.raises(ValueError, match="map_version"):
        DriveRecord("d1", tmp_path, tmp_path / "l.npz", 0, "train", "k")
    with pytest.raises(ValueError, match="drive_id"):
        DriveRecord("", tmp_path, tmp_path / "l.npz", None, "train", "k")


def test_manifest_paths_are_relative_to_its_folder(tmp_path: Path, frames_dir: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    records = [
        _record(data, "d1", "train", frames_dir),
        _record(data, "d2", "test", frames_dir),
    ]
    manifest = write_manifest(records, data / "manifest.json")
    raw = json.loads(manifest.read_text())
    assert [r["drive_id"] for r in raw] == ["d1", "d2"]
    assert raw[0]["labels_path"] == "d1-labels.npz"
    assert not Path(raw[0]["frames_dir"]).is_absolute()
    # The folder moves with its manifest: the paths still resolve.
    moved = tmp_path / "moved"
    data.rename(moved)
    back = read_manifest(moved / "manifest.json")
    assert [r.labels_path for r in back] == [moved / "d1-labels.npz", moved / "d2-labels.npz"]
    assert back[1].labels()["t_s"].shape == (30,)
    assert [(r.split, r.map_version) for r in back] == [("train", 3), ("test", 3)]


def test_a_drive_in_two_splits_is_refused(tmp_path: Path, frames_dir: Path) -> None:
    records = [
        _record(tmp_path, "d1", "train", frames_dir),
        _record(tmp_path, "d1", "test", frames_dir),
    ]
    with pytest.raises(ValueError, match="more than one split"):
        write_manifest(records, tmp_path / "m.json")
    (tmp_path / "m.json").write_text(json.dumps([r.to_json() for r in records]))
    with pytest.raises(ValueError, match="more than one split"):
        read_manifest(tmp_path / "m.json")
