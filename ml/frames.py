"""Writing a drive's training frames in one streaming decode pass (issue 5, item 6).

One pass over the video (PyAV, packet by packet, so memory stays bounded whatever the length):

- frame times are the container's timestamps, t_s = drive start + pts * time_base;
- frames are sampled on a grid of `sample_fps` (e.g. 10 of 30 fps), robust to variable rate;
- each sampled frame is stored as RGB at every training resolution (e.g. localizer 320x180);
- every decoded frame goes through a small grayscale ring covering the last ~2 s, so each
  sampled frame can point at the 3 grayscale frames nearest in time to t - past_offsets_s
  (the navigation net's motion branch, paper § navigation); only those are stored;
- the same grayscale frames feed `ml.sync.MotionEstimator`, so sync needs no second decode.

Storage: raw uint8 arrays in fixed-size shards, read back with np.memmap, plus an index.
Why not JPEG: a training epoch reads every frame many times, and raw memmaps cost no decode
at all (page cache + zero-copy into torch), while a 320x180 JPEG costs ~1 ms per image and
per epoch on the loader's CPUs, and encoding them here would eat into the single pass's time
budget (issue 5: <= 1.5x pure decode). The price is disk: 173 KB per 320x180 RGB frame,
~1 GB per 10-minute drive at 10 fps. Shards keep each file a bounded size for object storage.

The reader (`FrameStore`) and the format's names live in `ml.data.frames`, apart from this
writer, so reading frames for training imports neither PyAV nor OpenCV (issue 14).

The output directory appears atomically (built under a temp name, then renamed) and is reused
when it already holds the result for the same video bytes, start time and config.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from ml.data.frames import FORMAT_VERSION, INDEX, META, MOTION, DecodeStats, shard_name, size_dir
from ml.motion import MotionConfig, MotionEstimator, MotionSeries
from ml.privacy import Box, PrivacyConfig, blur_boxes, detect_gray

if TYPE_CHECKING:
    from av.video.frame import VideoFrame
    from av.video.reformatter import VideoReformatter

U8Array = npt.NDArray[np.uint8]
FloatArray = npt.NDArray[np.float64]

_FINGERPRINT_BYTES: Final = 1 << 20
_PROGRESS_FRAMES: Final = 300
# A ring longer than the largest past offset by this much still holds the nearest frame.
_RING_MARGIN_S: Final = 0.5


@dataclass(frozen=True)
class FramesConfig:
    sample_fps: float = 10.0
    rgb_sizes_px: tuple[tuple[int, int], ...] = ((320, 180),)  # (width, height) per net
    gray_size_px: tuple[int, int] = (160, 90)
    # 3 frames over the previous 2 s, on the 10 fps grid so they are sampled frames too.
    past_offsets_s: tuple[float, ...] = (0.7, 1.3, 2.0)
    shard_frames: int = 1024
    decode_threads: int = 0  # 0: FFmpeg picks (all cores)
    motion: MotionConfig = field(default_factory=MotionConfig)
    # Faces and plates blurred in every stored frame (issue 19.6); None: frames kept as shot
    # (the fleet's choice, or simulated drives, which show nobody).
    privacy: PrivacyConfig | None = None

    def __post_init__(self) -> None:
        if not 0 < self.sample_fps <= 240:
            raise ValueError(f"sample_fps must be in (0, 240], got {self.sample_fps}")
        if not self.rgb_sizes_px or len(set(self.rgb_sizes_px)) != len(self.rgb_sizes_px):
            raise ValueError("rgb_sizes_px must list at least one size, each once")
        for w, h in (*self.rgb_sizes_px, self.gray_size_px):
            if not (8 <= w <= 4096 and 8 <= h <= 4096):
                raise ValueError(f"frame size {w}x{h} out of range [8, 4096]")
        if not self.past_offsets_s or any(not 0 < o <= 10 for o in self.past_offsets_s):
            raise ValueError(f"past_offsets_s must be in (0, 10] s, got {self.past_offsets_s}")
        if self.shard_frames < 1 or self.decode_threads < 0:
            raise ValueError("shard_frames must be >= 1 and decode_threads >= 0")

    def to_json(self) -> dict[str, object]:
        data = asdict(self)
        data["rgb_sizes_px"] = [list(s) for s in self.rgb_sizes_px]
        # Absent rather than null when off: the keys of frames written before the option
        # existed (and the caches built on them) stay valid.
        if self.privacy is None:
            del data["privacy"]
        return data


class FramesError(ValueError):
    """A video this pipeline cannot turn into training frames; code names the cause."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail


# --------------------------------------------------------------------------- writing


class _ShardWriter:
    """Appends equally shaped uint8 arrays to shard files of at most shard_frames each."""

    def __init__(self, folder: Path, shape: tuple[int, ...], shard_frames: int) -> None:
        folder.mkdir(parents=True)
        self.folder, self.shape, self.shard_frames = folder, shape, shard_frames
        self.count = 0
        self._fh: IO[bytes] | None = None

    def append(self, arr: U8Array) -> int:
        if arr.shape != self.shape:
            raise ValueError(f"expected shape {self.shape}, got {arr.shape}")
        if self.count % self.shard_frames == 0:
            self.close()
            self._fh = (self.folder / shard_name(self.count // self.shard_frames)).open("wb")
        assert self._fh is not None
        self._fh.write(np.ascontiguousarray(arr).tobytes())
        self.count += 1
        return self.count - 1

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


@dataclass
class _RingEntry:
    t_s: float
    frame_no: int
    gray: U8Array
    stored: int = -1  # index in the gray store, once some sampled frame needed it
    # Private boxes found in this frame, in px of a detection image of det_size_px; None
    # when this frame was not sampled (so not searched).
    boxes: list[Box] | None = None
    det_size_px: tuple[int, int] = (0, 0)


@dataclass
class _PrivacyStats:
    faces: int = 0
    plates: int = 0
    frames_with_boxes: int = 0
    frames_searched: int = 0
    detect_s: float = 0.0

    def to_json(self, config: PrivacyConfig) -> dict[str, object]:
        per_frame_ms = 1000 * self.detect_s / self.frames_searched if self.frames_searched else 0
        return {**asdict(self), "detect_ms_per_frame": per_frame_ms, "config": config.to_json()}


@dataclass
class _Pass:
    """State of the one decode pass; memory: a ~2.5 s grayscale ring and the index lists."""

    config: FramesConfig
    start_s: float
    tmp: Path
    rgb: list[_ShardWriter] = field(default_factory=list)
    gray: _ShardWriter | None = None
    ring: deque[_RingEntry] = field(default_factory=deque)
    motion: MotionEstimator | None = None
    grid_s: float = -math.inf  # the sampling grid time last used
    upside_down: bool | None = None  # from the first frame's display matrix
    rotation_deg: int = 0
    last_pts_s: float = -math.inf
    first_pts_s: float = math.nan
    max_gap_s: float = 0.0
    frames: int = 0
    no_pts: int = 0
    out_of_order: int = 0
    corrupt: int = 0
    sample_frame_no: list[int] = field(default_factory=list)
    sample_t_s: list[float] = field(default_factory=list)
    past_idx: list[list[int]] = field(default_factory=list)
    past_dt_s: list[list[float]] = field(default_factory=list)
    gray_t_s: list[float] = field(default_factory=list)
    gray_frame_no: list[int] = field(default_factory=list)
    privacy: _PrivacyStats = field(default_factory=_PrivacyStats)
    # One reformatter per output: a fresh one per frame rebuilds the swscale context, which
    # cost 8 ms of a 720p frame's 9 ms (measured with PyAV 18).
    scalers: dict[tuple[int, int, str], VideoReformatter] = field(default_factory=dict)

    def _check_rotation(self, frame: VideoFrame) -> bool:
        """True when the phone was mounted upside down (display rotation 180)."""
        self.rotation_deg = round(float(frame.rotation or 0))
        quarter = round(self.rotation_deg / 90) % 4
        if quarter in (1, 3):
            raise FramesError(
                "portrait_video",
                f"the video is shown rotated by {self.rotation_deg} deg (portrait); the nets "
                "take landscape frames: record with the phone held sideways",
            )
        return quarter == 2

    def scaled(self, frame: VideoFrame, size_px: tuple[int, int], fmt: str) -> U8Array:
        key = (*size_px, fmt)
        scaler = self.scalers.get(key)
        if scaler is None:
            from av.video.reformatter import VideoReformatter

            scaler = self.scalers[key] = VideoReformatter()
        out = scaler.reformat(
            frame, width=size_px[0], height=size_px[1], format=fmt, interpolation="AREA"
        )
        arr = np.asarray(out.to_ndarray(), dtype=np.uint8)
        # Upside down also flips the optical flow, i.e. the sign of the yaw proxy.
        return np.ascontiguousarray(arr[::-1, ::-1]) if self.upside_down else arr

    def open(self) -> None:
        c = self.config
        self.rgb = [
            _ShardWriter(self.tmp / size_dir("rgb", s), (s[1], s[0], 3), c.shard_frames)
            for s in c.rgb_sizes_px
        ]
        gw, gh = c.gray_size_px
        self.gray = _ShardWriter(
            self.tmp / size_dir("gray", c.gray_size_px), (gh, gw), c.shard_frames
        )
        self.motion = MotionEstimator(c.motion)

    def close(self) -> None:
        for w in (*self.rgb, self.gray):
            if w is not None:
                w.close()

    def add(self, frame: VideoFrame) -> None:
        if frame.pts is None or frame.time_base is None:
            self.no_pts += 1
            return
        pts_s = float(frame.pts * frame.time_base)
        if pts_s <= self.last_pts_s:
            self.out_of_order += 1
            return
        if self.frames:
            self.max_gap_s = max(self.max_gap_s, pts_s - self.last_pts_s)
        else:
            self.first_pts_s = pts_s
        self.last_pts_s = pts_s
        frame_no, t_s = self.frames, self.start_s + pts_s
        self.frames += 1
        if self.upside_down is None:
            self.upside_down = self._check_rotation(frame)
        gray = self.scaled(frame, self.config.gray_size_px, "gray")
        assert self.motion is not None
        self.motion.push(gray, t_s)
        self._remember(_RingEntry(t_s, frame_no, gray))
        period_s = 1.0 / self.config.sample_fps
        # Frames a little early still take a grid slot (29.97 fps, jittery phone pts).
        if pts_s >= self.grid_s + 0.75 * period_s:
            # After a gap the grid restarts at this frame rather than bursting to catch up.
            self.grid_s = self.grid_s + period_s if pts_s < self.grid_s + 1.5 * period_s else pts_s
            self._sample(frame, frame_no, t_s)

    def _remember(self, entry: _RingEntry) -> None:
        self.ring.append(entry)
        horizon_s = max(self.config.past_offsets_s) + _RING_MARGIN_S
        while self.ring[0].t_s < entry.t_s - horizon_s:
            self.ring.popleft()

    def _detect(self, frame: VideoFrame) -> tuple[list[Box], tuple[int, int]]:
        """Private boxes of the full-resolution frame (issue 19.6), before any downscaling;
        the luma comes from the decoder at detection size, upright like the stored frames."""
        privacy = self.config.privacy
        assert privacy is not None
        scale = min(1.0, privacy.max_width_px / frame.width)
        det_size = (max(8, round(frame.width * scale)), max(8, round(frame.height * scale)))
        began = time.perf_counter()
        boxes = detect_gray(self.scaled(frame, det_size, "gray"), privacy)
        stats = self.privacy
        stats.detect_s += time.perf_counter() - began
        stats.frames_searched += 1
        stats.faces += sum(b.kind == "face" for b in boxes)
        stats.plates += sum(b.kind == "plate" for b in boxes)
        stats.frames_with_boxes += bool(boxes)
        return boxes, det_size

    def _blurred(self, image: U8Array, boxes: list[Box], det_size: tuple[int, int]) -> U8Array:
        privacy = self.config.privacy
        if privacy is None or not boxes:
            return image
        h, w = image.shape[:2]
        return blur_boxes(image, boxes, privacy, (w / det_size[0], h / det_size[1]))

    def _sample(self, frame: VideoFrame, frame_no: int, t_s: float) -> None:
        boxes: list[Box] = []
        det_size = (frame.width, frame.height)
        if self.config.privacy is not None:
            boxes, det_size = self._detect(frame)
            # The ring's newest entry is this frame (remembered just before sampling).
            self.ring[-1].boxes, self.ring[-1].det_size_px = boxes, det_size
        for writer, size_px in zip(self.rgb, self.config.rgb_sizes_px, strict=True):
            writer.append(self._blurred(self.scaled(frame, size_px, "rgb24"), boxes, det_size))
        idx, dts = zip(*(self._past(t_s - o) for o in self.config.past_offsets_s), strict=True)
        self.sample_frame_no.append(frame_no)
        self.sample_t_s.append(t_s)
        self.past_idx.append(list(idx))
        self.past_dt_s.append(list(dts))

    def _past(self, target_s: float) -> tuple[int, float]:
        """(gray store index, t - target) of the ring frame nearest target; -1 before start."""
        entry = min(self.ring, key=lambda e: abs(e.t_s - target_s))
        tolerance_s = 0.5 / self.config.sample_fps
        if target_s < self.ring[0].t_s - tolerance_s and self.ring[0].frame_no == 0:
            return -1, math.nan  # the video had not started yet
        if entry.stored < 0:
            assert self.gray is not None
            entry.stored = self.gray.append(self._private_gray(entry))
            self.gray_t_s.append(entry.t_s)
            self.gray_frame_no.append(entry.frame_no)
        return entry.stored, entry.t_s - target_s

    def _private_gray(self, entry: _RingEntry) -> U8Array:
        """The past frame as stored: blurred with its own boxes when it was sampled, else
        with those of the sampled frames within one grid period of it (past offsets lie on
        the sampling grid, so this is the rare frame next to a gap or jitter)."""
        if self.config.privacy is None:
            return entry.gray
        if entry.boxes is not None:
            return self._blurred(entry.gray, entry.boxes, entry.det_size_px)
        period_s = 1.0 / self.config.sample_fps
        out = entry.gray
        for other in self.ring:
            if other.boxes and abs(other.t_s - entry.t_s) <= period_s:
                out = self._blurred(out, other.boxes, other.det_size_px)
        return out


ProgressCallback = Callable[[int, float], None]


def extract_frames(
    config: FramesConfig,
    video_path: str | os.PathLike[str],
    start_s: float,
    out_dir: Path,
    on_progress: ProgressCallback | None = None,
) -> Path:
    """Decode the video once into out_dir (see the module doc); skip when already done.

    start_s: the drive's start time (Unix s UTC) that pts 0 corresponds to; the stored times
    are on this (video) clock; `ml.sync` estimates the offset to the GPS clock.
    on_progress(frames_decoded, pts_s) is called every _PROGRESS_FRAMES frames (for a job's
    progress: divide pts_s by the probed duration).
    """
    video = Path(video_path)
    out_dir = Path(out_dir)
    key = _input_key(config, video, start_s)
    if _existing_key(out_dir) == key:
        return out_dir
    if out_dir.is_dir() and not (out_dir / META).exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir} holds something other than extracted frames")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        stats, motion, privacy = _decode(config, video, start_s, tmp, on_progress)
        _write_meta(tmp, config, key, start_s, stats, privacy)
        motion.save(tmp / MOTION)
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _decode(
    config: FramesConfig,
    video: Path,
    start_s: float,
    tmp: Path,
    on_progress: ProgressCallback | None,
) -> tuple[DecodeStats, MotionSeries, dict[str, object] | None]:
    import av

    began = time.perf_counter()
    state = _Pass(config, start_s, tmp)
    state.open()
    try:
        with av.open(str(video)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            stream.thread_count = config.decode_threads
            for packet in container.demux(stream):
                try:
                    decoded = packet.decode()
                except av.error.InvalidDataError:
                    state.corrupt += 1
                    continue
                for frame in decoded:
                    state.add(frame)
                    if on_progress is not None and state.frames % _PROGRESS_FRAMES == 0:
                        on_progress(state.frames, state.last_pts_s)
            width, height, codec = stream.width, stream.height, stream.codec_context.name
    finally:
        state.close()
    _write_index(state)
    span_s = state.last_pts_s - state.first_pts_s if state.frames > 1 else 0.0
    stats = DecodeStats(
        width_px=width,
        height_px=height,
        codec=codec,
        rotation_deg=state.rotation_deg,
        frames_decoded=state.frames,
        frames_sampled=len(state.sample_t_s),
        gray_frames_stored=len(state.gray_t_s),
        corrupt_packets=state.corrupt,
        frames_without_pts=state.no_pts,
        frames_out_of_order=state.out_of_order,
        first_pts_s=state.first_pts_s,
        last_pts_s=state.last_pts_s if state.frames else math.nan,
        mean_fps=(state.frames - 1) / span_s if span_s > 0 else math.nan,
        max_frame_gap_s=state.max_gap_s,
        wall_s=time.perf_counter() - began,
    )
    assert state.motion is not None
    privacy = None if config.privacy is None else state.privacy.to_json(config.privacy)
    return stats, state.motion.series(), privacy


def _write_index(state: _Pass) -> None:
    n = len(state.sample_t_s)
    k = len(state.config.past_offsets_s)
    with (state.tmp / INDEX).open("wb") as fh:
        np.savez(
            fh,
            frame_no=np.asarray(state.sample_frame_no, dtype=np.int64),
            t_s=np.asarray(state.sample_t_s, dtype=np.float64),
            past_idx=np.asarray(state.past_idx, dtype=np.int64).reshape(n, k),
            past_dt_s=np.asarray(state.past_dt_s, dtype=np.float64).reshape(n, k),
            gray_t_s=np.asarray(state.gray_t_s, dtype=np.float64),
            gray_frame_no=np.asarray(state.gray_frame_no, dtype=np.int64),
        )


def _write_meta(
    tmp: Path,
    config: FramesConfig,
    key: str,
    start_s: float,
    stats: DecodeStats,
    privacy: dict[str, object] | None = None,
) -> None:
    meta: dict[str, object] = {
        "format_version": FORMAT_VERSION,
        "key": key,
        "start_s": start_s,
        "config": config.to_json(),
        "stats": asdict(stats),
    }
    if privacy is not None:
        meta["privacy"] = privacy  # boxes blurred: what the drive's report shows
    # meta.json is written last inside the temp dir: a directory with it is complete.
    (tmp / META).write_text(json.dumps(meta, indent=1, allow_nan=True))


def _input_key(config: FramesConfig, video: Path, start_s: float) -> str:
    """Video size + hashes of its first and last MiB (a full hash of a multi-GB upload would
    cost a second read; uploads are immutable blobs, so this identifies them), start, config."""
    h = hashlib.sha256()
    size = video.stat().st_size
    h.update(str(size).encode())
    with video.open("rb") as fh:
        h.update(fh.read(_FINGERPRINT_BYTES))
        fh.seek(max(0, size - _FINGERPRINT_BYTES))
        h.update(fh.read(_FINGERPRINT_BYTES))
    h.update(json.dumps([FORMAT_VERSION, repr(start_s), config.to_json()], sort_keys=True).encode())
    return h.hexdigest()


def _existing_key(out_dir: Path) -> str | None:
    try:
        meta = json.loads((out_dir / META).read_text())
    except (OSError, ValueError):
        return None
    key = meta.get("key") if isinstance(meta, dict) else None
    return key if isinstance(key, str) else None


def _replace_dir(tmp: Path, out_dir: Path) -> None:
    """Rename tmp to out_dir; an older result (other inputs) is moved aside first."""
    old = out_dir.parent / f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}"
    with contextlib.suppress(FileNotFoundError):
        out_dir.rename(old)
    tmp.rename(out_dir)
    shutil.rmtree(old, ignore_errors=True)
