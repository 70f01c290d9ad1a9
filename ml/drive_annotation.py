"""One drive's automatic annotation, as one pipeline step (DESIGN.md convention 2).

video + normalized GPS track -> training frames, video-GPS clock offset, per-frame labels,
a JSON report and a PNG, all under out_dir, written to a temp name and renamed.
"""

import dataclasses
import hashlib
import json
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ml.annotate import AnnotateConfig, annotation_report, label_frames, smooth_track
from ml.data.frames import FrameStore
from ml.frames import FramesConfig, extract_frames
from ml.motion import MotionConfig, MotionSeries
from ml.plots import annotation_figure
from ml.sync import SyncConfig, apply_offset, estimate_offset
from ml.track import Track, write_track_csv

REPORT = "report.json"
LABELS = "labels.npz"
FIGURE = "annotation.png"
FRAMES = "frames"

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class DriveAnnotationConfig:
    frames: FramesConfig = field(default_factory=FramesConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    annotate: AnnotateConfig = field(default_factory=AnnotateConfig)

    def with_camera(self, hfov_deg: float) -> "DriveAnnotationConfig":
        """The flow's yaw proxy scales with the camera's field of view."""
        motion = dataclasses.replace(self.frames.motion, hfov_deg=hfov_deg)
        return dataclasses.replace(self, frames=dataclasses.replace(self.frames, motion=motion))

    def to_json(self) -> dict[str, Any]:
        return {
            "frames": self.frames.to_json(),
            "sync": dataclasses.asdict(self.sync),
            "annotate": self.annotate.to_dict(),
        }


def _input_key(config: DriveAnnotationConfig, video: Path, track: Track, start_s: float) -> str:
    digest = hashlib.sha256()
    digest.update(json.dumps(config.to_json(), sort_keys=True, default=str).encode())
    digest.update(write_track_csv(track))
    digest.update(f"{start_s!r}:{video.stat().st_size}".encode())
    with video.open("rb") as f:
        digest.update(f.read(1 << 20))
    return digest.hexdigest()


def annotate_drive(
    config: DriveAnnotationConfig,
    video_path: Path,
    track: Track,
    start_s: float,
    out_dir: Path,
    progress: Progress | None = None,
) -> Path:
    """Annotate one drive into out_dir; returns out_dir. Skips work already done for the
    same inputs and config."""
    report_path = out_dir / REPORT
    key = _input_key(config, video_path, track, start_s)
    if report_path.is_file() and json.loads(report_path.read_text()).get("input_key") == key:
        return out_dir
    say = progress or (lambda fraction, message: None)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        say(0.05, "decoding frames")
        frames_dir = extract_frames(config.frames, video_path, start_s, tmp / FRAMES)
        store = FrameStore(frames_dir)
        say(0.7, "estimating the video-GPS clock offset")
        sync = estimate_offset(MotionSeries.load(frames_dir / "motion.npz"), track, config.sync)
        say(0.8, "labelling frames")
        drive = smooth_track(track, config.annotate)
        labels = label_frames(drive, apply_offset(store.t_s, sync), config.annotate)
        report = annotation_report(drive, labels, config.annotate)
        report |= {
            "input_key": key,
            "sync": sync.to_json(),
            "frames": dataclasses.asdict(store.stats),
            "config": config.to_json(),
        }
        arrays: dict[str, Any] = {"frame_index": np.arange(len(store)), **labels}
        np.savez_compressed(tmp / LABELS, **arrays)
        say(0.9, "plotting")
        (tmp / FIGURE).write_bytes(annotation_figure(drive, labels, sync))
        (tmp / REPORT).write_text(json.dumps(report, indent=2, default=_json_default))
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    say(1.0, "done")
    return out_dir


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON: {type(value).__name__}")


__all__ = ["DriveAnnotationConfig", "MotionConfig", "annotate_drive"]
