"""DriveRecord: one annotated drive as training sees it, and the manifest that lists them.

A record names local paths (the frames folder and the labels file), the map version whose
refinement made the labels, the split and the annotation version, so a config + seed +
manifest pins the data a model was trained on (DESIGN.md, convention 14).
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from ml.data.frames import FrameStore
from ml.data.splits import SPLITS, check_drive_splits

# Per frame (N rows) in every labels.npz of `ml.drive_annotation` (GPS-only or map-refined).
LABEL_KEYS: Final = (
    "t_s",
    "x_m",
    "y_m",
    "lat_deg",
    "lon_deg",
    "heading_rad",
    "speed_mps",
    "accel_mps2",
    "yaw_rate_radps",
    "segment",
    "state_valid",
    "future_valid",
    "future_xy_m",  # (N, 7, 2) ego frame, one point per future second
    "future_speed_mps",  # (N, 7)
    "future_steering_rad",  # (N, 7)
)
MANIFEST_VERSION: Final = 1


@dataclass(frozen=True)
class DriveRecord:
    drive_id: str
    frames_dir: Path
    labels_path: Path
    map_version: int | None  # the map version whose refinement made these labels; None: GPS
    split: str  # "train" | "test"
    annotation_version: str  # the annotate step's input key (sha256 hex)

    def __post_init__(self) -> None:
        if not self.drive_id:
            raise ValueError("drive_id must not be empty")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        if self.map_version is not None and self.map_version < 1:
            raise ValueError(f"map_version must be >= 1 or None, got {self.map_version}")
        if not self.annotation_version:
            raise ValueError("annotation_version must not be empty")
        object.__setattr__(self, "frames_dir", Path(self.frames_dir))
        object.__setattr__(self, "labels_path", Path(self.labels_path))

    def frames(self, rgb_size_px: tuple[int, int] | None = None) -> FrameStore:
        return FrameStore(self.frames_dir, rgb_size_px)

    def labels(self) -> dict[str, npt.NDArray[np.generic]]:
        """Every array of the labels file (LABEL_KEYS at least, one row per frame)."""
        with np.load(self.labels_path) as npz:
            out = {k: npz[k] for k in npz.files}
        missing = [k for k in LABEL_KEYS if k not in out]
        if missing:
            raise ValueError(f"{self.labels_path}: labels lack {missing}")
        n = out["t_s"].shape[0]
        ragged = [k for k in LABEL_KEYS if out[k].shape[0] != n]
        if ragged:
            raise ValueError(f"{self.labels_path}: {ragged} do not have one row per frame ({n})")
        return out

    def to_json(self, relative_to: Path | None = None) -> dict[str, object]:
        """JSON-ready; paths relative to relative_to when given (a manifest's folder)."""

        def path(p: Path) -> str:
            return Path(os.path.relpath(p, relative_to)).as_posix() if relative_to else str(p)

        return {
            "drive_id": self.drive_id,
            "frames_dir": path(self.frames_dir),
            "labels_path": path(self.labels_path),
            "map_version": self.map_version,
            "split": self.split,
            "annotation_version": self.annotation_version,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, object], base_dir: Path | None = None) -> DriveRecord:
        """Inverse of to_json; relative paths are resolved against base_dir."""
        base = Path(base_dir) if base_dir is not None else Path()
        map_version = data["map_version"]
        if map_version is not None and not isinstance(map_version, int):
            raise ValueError(f"map_version must be an integer or null, got {map_version!r}")
        return cls(
            drive_id=str(data["drive_id"]),
            frames_dir=_joined(base, str(data["frames_dir"])),
            labels_path=_joined(base, str(data["labels_path"])),
            map_version=map_version,
            split=str(data["split"]),
            annotation_version=str(data["annotation_version"]),
        )


def _joined(base: Path, path: str) -> Path:
    # normpath, not resolve: "../frames" from a manifest's folder reads as the folder next to
    # it, without following symlinks (a cache's links must stay links).
    return Path(os.path.normpath(base / path))


def write_manifest(records: Iterable[DriveRecord], path: Path) -> Path:
    """Write the records as a JSON list, paths relative to the manifest's folder, atomically."""
    path = Path(path)
    items = list(records)
    check_drive_splits(items)
    path.parent.mkdir(parents=True, exist_ok=True)
    base = path.parent.resolve()
    data = [r.to_json(relative_to=base) for r in _absolute(items)]
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)
    return path


def read_manifest(path: Path) -> list[DriveRecord]:
    path = Path(path)
    data = json.loads(path.read_text())
    if not isinstance(data, list):
        raise ValueError(f"{path}: a manifest is a JSON list of drive records")
    records = [DriveRecord.from_json(item, base_dir=path.parent) for item in data]
    check_drive_splits(records)
    return records


def _absolute(records: list[DriveRecord]) -> list[DriveRecord]:
    # relpath of a relative path would be taken from the current directory: anchor it first.
    return [
        DriveRecord(
            r.drive_id,
            r.frames_dir.resolve(),
            r.labels_path.resolve(),
            r.map_version,
            r.split,
            r.annotation_version,
        )
        for r in records
    ]
