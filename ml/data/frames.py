"""Reading a drive's training frames, as written by `ml.frames.extract_frames` (issue 5, item 6).

The reader lives apart from the writer so that a DataLoader worker imports only numpy, json
and pathlib: not PyAV, not OpenCV, not the optical flow of `ml.sync` (issue 14). The on-disk
format (constants and names below) is defined here, and the writer imports it.

Layout of a frames folder:
- meta.json: format version, input key, start time, the FramesConfig and the DecodeStats;
  written last, so a folder with it is complete;
- index.npz: per sampled frame its decoded frame number, time and past-gray indices/offsets;
- rgb_<W>x<H>/NNNNN.u8 and gray_<W>x<H>/NNNNN.u8: raw uint8 shards of shard_frames frames;
- motion.npz: the optical-flow MotionSeries for clock sync (read by `FrameStore.motion`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from ml.motion import MotionSeries

U8Array = npt.NDArray[np.uint8]

FORMAT_VERSION: Final = 1
META: Final = "meta.json"
INDEX: Final = "index.npz"
MOTION: Final = "motion.npz"


@dataclass(frozen=True)
class DecodeStats:
    width_px: int
    height_px: int
    codec: str
    rotation_deg: int  # display rotation (counter-clockwise); 180 is undone in stored frames
    frames_decoded: int
    frames_sampled: int
    gray_frames_stored: int
    corrupt_packets: int  # skipped; the decoder resynchronises at the next keyframe
    frames_without_pts: int  # dropped: their time is unknown
    frames_out_of_order: int  # pts not after the previous frame's: dropped
    first_pts_s: float
    last_pts_s: float
    mean_fps: float
    max_frame_gap_s: float  # longest pts step: dropped frames or a pause in recording
    wall_s: float


def shard_name(i: int) -> str:
    return f"{i:05d}.u8"


def size_dir(prefix: str, size_px: tuple[int, int]) -> str:
    """Folder of one stored resolution, e.g. rgb_320x180 (size_px is width, height)."""
    return f"{prefix}_{size_px[0]}x{size_px[1]}"


class FrameStore:
    """Random access to a drive's training frames written by `extract_frames`.

    store[i] -> (rgb HxWx3 uint8, gray_past KxH'xW' uint8, t_s) where K = len(past_offsets_s),
    oldest last (the order of past_offsets_s). A past frame with no decoded frame within half
    a sample period of its time (before the video's start, or across a recording gap) is all
    zeros and False in `past_valid`. The RGB array is a read-only memmap view.
    """

    def __init__(self, root: Path, rgb_size_px: tuple[int, int] | None = None) -> None:
        self.root = Path(root)
        meta = json.loads((self.root / META).read_text())
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{root}: unsupported frames format {meta.get('format_version')!r}")
        self.start_s = float(meta["start_s"])
        self.config_json: dict[str, object] = meta["config"]
        self.stats = DecodeStats(**meta["stats"])
        sizes = [tuple(s) for s in meta["config"]["rgb_sizes_px"]]
        size = rgb_size_px or sizes[0]
        if size not in sizes:
            raise KeyError(f"no RGB frames at {size}; stored sizes: {sizes}")
        gray_size = tuple(meta["config"]["gray_size_px"])
        shard_frames = int(meta["config"]["shard_frames"])
        with np.load(self.root / INDEX) as index:
            self.frame_no = index["frame_no"]
            self.t_s = index["t_s"]
            self.past_idx = index["past_idx"]
            self.past_dt_s = index["past_dt_s"]
            self.gray_t_s = index["gray_t_s"]
        # Before the video's start, or across a gap in the recording: no frame near the time.
        tolerance_s = 0.5 / float(meta["config"]["sample_fps"])
        with np.errstate(invalid="ignore"):
            self.past_valid = (self.past_idx >= 0) & (np.abs(self.past_dt_s) <= tolerance_s)
        w, h = size
        gw, gh = gray_size
        self._rgb = _ShardReader(self.root / size_dir("rgb", (w, h)), (h, w, 3), shard_frames)
        self._gray = _ShardReader(self.root / size_dir("gray", (gw, gh)), (gh, gw), shard_frames)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def __getitem__(self, i: int) -> tuple[U8Array, U8Array, float]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        i %= len(self)
        past = np.stack(
            [
                self._gray[int(j)] if ok else np.zeros(self._gray.shape, dtype=np.uint8)
                for j, ok in zip(self.past_idx[i], self.past_valid[i], strict=True)
            ]
        )
        return self._rgb[i], past, float(self.t_s[i])

    def gray(self, j: int) -> U8Array:
        """Stored grayscale frame j (taken at gray_t_s[j])."""
        return self._gray[j]

    def motion(self) -> MotionSeries:
        """The optical-flow series of the decode pass (for clock sync, not for training)."""
        # Imported here: ml.sync pulls in OpenCV, which a training reader must not load.
        from ml.motion import MotionSeries

        return MotionSeries.load(self.root / MOTION)


class _ShardReader:
    """Frame i of equally shaped uint8 frames stored shard_frames per file, via np.memmap."""

    def __init__(self, folder: Path, shape: tuple[int, ...], shard_frames: int) -> None:
        self.folder, self.shape, self.shard_frames = folder, shape, shard_frames
        self._maps: dict[int, np.memmap[tuple[int, ...], np.dtype[np.uint8]]] = {}
        self._frame_bytes = math.prod(shape)

    def __getitem__(self, i: int) -> U8Array:
        shard, local = divmod(i, self.shard_frames)
        mm = self._maps.get(shard)
        if mm is None:
            path = self.folder / shard_name(shard)
            count = path.stat().st_size // self._frame_bytes
            mm = np.memmap(path, dtype=np.uint8, mode="r", shape=(count, *self.shape))
            self._maps[shard] = mm
        out: U8Array = mm[local]
        return out


def read_decode_stats(root: Path) -> DecodeStats:
    return DecodeStats(**json.loads((Path(root) / META).read_text())["stats"])
