"""Probe uploaded drive videos safely, and write small real test videos.

`probe_video` never lets FFmpeg parse untrusted bytes inside the calling (server) process: a
crafted file can hang a demuxer, exhaust memory or hit a decoder bug, so the PyAV work runs in a
short-lived child (`python -m ml.video`) under a wall-clock timeout and an address-space rlimit.
The parent only reads the first bytes itself (magic-number sniffing) and parses one JSON line.

Accepted video codecs: h264, hevc, vp9, av1 (all have software decoders in PyAV's FFmpeg).
Accepted containers: ISO BMFF (mp4/mov/3gp) and Matroska/WebM, recognised by magic bytes only.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import signal
import struct
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, Final, NamedTuple

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt
    from av.container import InputContainer
    from av.packet import Packet
    from av.video.frame import VideoFrame
    from av.video.stream import VideoStream

ACCEPTED_CODECS: Final = frozenset({"h264", "hevc", "vp9", "av1"})
VIDEO_ERROR_CODES: Final = (
    "not_a_video",
    "truncated",
    "undecodable",
    "unsupported_codec",
    "too_large",
    "too_long",
    "probe_timeout",
    "probe_failed",
)

# Enough for the ftyp box, or the EBML header plus the Segment size field (tens of bytes each).
_HEAD_BYTES: Final = 4096
_EBML_MAGIC: Final = b"\x1a\x45\xdf\xa3"
_EBML_DOCTYPE_ID: Final = b"\x42\x82"
_MKV_SEGMENT_ID: Final = b"\x18\x53\x80\x67"
# HEIF/AVIF photos are ISO BMFF too; they must not be mistaken for videos. (Image-sequence
# brands such as 'msf1' are left alone: FFmpeg reads them as video, and that is harmless.)
_STILL_IMAGE_BRANDS: Final = frozenset({b"heic", b"heix", b"heim", b"heis", b"mif1", b"avif"})
_DEMUXER_BY_KIND: Final = {"mp4": "mp4", "matroska": "matroska"}
_FORMAT_WHITELIST: Final = "mov,mp4,m4a,3gp,3g2,mj2,matroska,webm"
_URL_LIKE: Final = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*:")
# A top-level box walk costs one seek per box; beyond this many we stop judging the layout
# (a hostile file of tiny boxes) and leave the verdict to FFmpeg and the tail decode.
_MAX_TOP_LEVEL_BOXES: Final = 1_000_000
# Enough for any decoder delay (B-frame reordering, a few broken leading packets).
_MAX_PACKETS_FOR_ONE_FRAME: Final = 64
_TAIL_TOLERANCE_S: Final = 0.5
_STDERR_TAIL_CHARS: Final = 400

_FIX: Final = {
    "not_a_video": "Upload the original video file (MP4/MOV or MKV/WebM) from the phone or camera.",
    "truncated": (
        "The file is incomplete (upload cut off or recording not finalised). Upload the complete "
        "original file again; if the camera stopped abruptly, repair the clip on the camera first."
    ),
    "undecodable": "The video data is corrupt. Copy the original file from the device again.",
    "unsupported_codec": (
        "Re-encode the video to H.264 or HEVC, e.g. `ffmpeg -i in.mov -c:v libx264 out.mp4`."
    ),
    "probe_timeout": "Re-encode the video to a standard H.264 MP4 and upload it again.",
    "probe_failed": "Re-encode the video to a standard H.264 MP4 and upload it again.",
}


class VideoError(ValueError):
    """A problem with the uploaded file itself, explained so the client can fix it."""

    def __init__(self, code: str, detail: str, fix: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail
        self.fix = fix

    def __reduce__(self) -> tuple[type[VideoError], tuple[str, str, str]]:
        # The default pickling replays args=(message,), which this __init__ does not accept.
        return (type(self), (self.code, self.detail, self.fix))

    def to_json(self) -> dict[str, str]:
        return {"code": self.code, "detail": self.detail, "fix": self.fix}


def _error(code: str, detail: str, fix: str | None = None) -> VideoError:
    return VideoError(code, detail, fix if fix is not None else _FIX[code])


def _reason(exc: BaseException) -> str:
    # FFmpeg errors stringify with the server-side file path; the client only needs the cause.
    strerror = getattr(exc, "strerror", None)
    return strerror if isinstance(strerror, str) and strerror else type(exc).__name__


@dataclass(frozen=True)
class VideoLimits:
    max_width_px: int = 3840
    max_height_px: int = 2160
    max_duration_s: float = 3 * 3600
    timeout_s: float = 30.0
    max_memory_mb: int = 1024

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not value > 0:
                raise ValueError(f"VideoLimits.{name} must be > 0, got {value!r}")


@dataclass(frozen=True)
class VideoInfo:
    container: str
    codec: str
    width_px: int
    height_px: int
    fps: float
    duration_s: float
    frame_count: int
    frame_count_exact: bool
    creation_time: datetime | None
    has_data_stream: bool

    def to_json(self) -> dict[str, object]:
        data: dict[str, object] = asdict(self)
        data["creation_time"] = _format_utc(self.creation_time)
        return data

    @classmethod
    def from_json(cls, data: dict[str, object]) -> VideoInfo:
        created = data["creation_time"]
        return cls(
            container=str(data["container"]),
            codec=str(data["codec"]),
            width_px=_json_int(data["width_px"]),
            height_px=_json_int(data["height_px"]),
            fps=_json_float(data["fps"]),
            duration_s=_json_float(data["duration_s"]),
            frame_count=_json_int(data["frame_count"]),
            frame_count_exact=bool(data["frame_count_exact"]),
            creation_time=_parse_creation_time(created) if isinstance(created, str) else None,
            has_data_stream=bool(data["has_data_stream"]),
        )


def _json_int(value: object) -> int:
    if not isinstance(value, int):
        raise TypeError(f"expected an int, got {value!r}")
    return value


def _json_float(value: object) -> float:
    if not isinstance(value, int | float):
        raise TypeError(f"expected a number, got {value!r}")
    return float(value)


def _format_utc(moment: datetime | None) -> str | None:
    return None if moment is None else moment.astimezone(UTC).isoformat().replace("+00:00", "Z")


# ---------------------------------------------------------------------------------------------
# Magic-byte sniffing (safe in any process: pure Python over a few bytes)


def sniff_video_container(head: bytes) -> str | None:
    """'mp4' for ISO BMFF video (ftyp at offset 4), 'matroska' for EBML (also WebM), else None."""
    if len(head) >= 12 and head[4:8] == b"ftyp":
        box_size = int.from_bytes(head[0:4], "big")
        # ftyp = size + type + major brand + minor version, so anything shorter is not one.
        if box_size < 16 or head[8:12] in _STILL_IMAGE_BRANDS:
            return None
        return "mp4"
    if head.startswith(_EBML_MAGIC):
        return "matroska"
    return None


def _read_vint(buf: bytes, pos: int, *, keep_marker: bool) -> tuple[int, int] | None:
    """EBML variable-length integer at pos -> (value, byte length); None when malformed."""
    if pos >= len(buf) or buf[pos] == 0:
        return None
    length = 9 - buf[pos].bit_length()
    if pos + length > len(buf):
        return None
    value = int.from_bytes(buf[pos : pos + length], "big")
    if not keep_marker:
        value &= (1 << (7 * length)) - 1
    return value, length


class _EbmlElement(NamedTuple):
    element_id: bytes
    data_start: int
    data_size: int | None  # None: 'unknown size', written by live recorders


def _read_ebml_element(buf: bytes, pos: int) -> _EbmlElement | None:
    element_id = _read_vint(buf, pos, keep_marker=True)
    if element_id is None:
        return None
    id_len = element_id[1]
    size = _read_vint(buf, pos + id_len, keep_marker=False)
    if size is None:
        return None
    size_value, size_len = size
    unknown = size_value == (1 << (7 * size_len)) - 1
    return _EbmlElement(
        buf[pos : pos + id_len], pos + id_len + size_len, None if unknown else size_value
    )


def _ebml_doctype(head: bytes) -> str | None:
    header = _read_ebml_element(head, 0)
    if header is None or header.element_id != _EBML_MAGIC or header.data_size is None:
        return None
    pos, end = header.data_start, min(len(head), header.data_start + header.data_size)
    while pos < end:
        child = _read_ebml_element(head, pos)
        if child is None or child.data_size is None:
            return None
        child_end = child.data_start + child.data_size
        if child.element_id == _EBML_DOCTYPE_ID:
            return head[child.data_start : child_end].decode("ascii", "replace")
        pos = child_end
    return None


def _container_name(kind: str, head: bytes) -> str:
    if kind == "matroska" and _ebml_doctype(head) == "webm":
        return "webm"
    return kind


# ---------------------------------------------------------------------------------------------
# Parent side: validate the path, sniff, run the child, parse its one JSON line


def probe_video(path: str | os.PathLike[str], limits: VideoLimits = VideoLimits()) -> VideoInfo:
    """Inspect a local video file in a sandboxed child process.

    Raises VideoError (see VIDEO_ERROR_CODES) for anything wrong with the file, and
    FileNotFoundError when the path does not exist (a caller bug, not a client problem).
    """
    file_path = _local_file(path)
    head = _read_head(file_path)
    if not head:
        raise _error("not_a_video", "the file is empty")
    # Rejecting non-videos here saves a process spawn and keeps FFmpeg's format probing (which
    # would happily parse playlists or images) away from files that cannot be ours.
    if sniff_video_container(head) is None:
        raise _error("not_a_video", "the file is neither an MP4/MOV nor a Matroska/WebM video")
    return _run_probe_child(file_path, limits)


def _local_file(path: str | os.PathLike[str]) -> Path:
    text = os.fspath(path)
    # FFmpeg treats 'scheme:...' as a protocol; refuse before anything reaches it.
    if _URL_LIKE.match(text) or "://" in text:
        raise _error(
            "not_a_video",
            f"{text!r} looks like a URL; only local files are probed",
            "Upload the video file itself instead of a link.",
        )
    # strict=True raises FileNotFoundError; an absolute path also means FFmpeg sees 'file'.
    resolved = Path(text).resolve(strict=True)
    if not resolved.is_file():
        raise _error("not_a_video", f"{resolved.name!r} is not a regular file")
    return resolved


def _read_head(path: Path) -> bytes:
    with path.open("rb") as handle:
        return handle.read(_HEAD_BYTES)


def _child_command(path: Path, limits: VideoLimits) -> list[str]:
    limits_json = json.dumps(asdict(limits))
    return [sys.executable, "-m", "ml.video", "--limits", limits_json, "--", str(path)]


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    # glibc reserves 64 MiB of address space per malloc arena (one per thread); RLIMIT_AS counts
    # reservations, so without a cap a many-core host fails the limit before touching memory.
    env["MALLOC_ARENA_MAX"] = "2"
    return env


def _run_probe_child(path: Path, limits: VideoLimits) -> VideoInfo:
    # cwd = the directory holding the ml package, so `-m ml.video` resolves without an install.
    import_root = Path(__file__).resolve().parents[1]
    try:
        completed = subprocess.run(
            _child_command(path, limits),
            cwd=import_root,
            env=_child_env(),
            stdin=subprocess.DEVNULL,
            capture_output=True,
            timeout=limits.timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        # subprocess.run has already killed and reaped the child.
        raise _error(
            "probe_timeout", f"inspecting the file took longer than {limits.timeout_s:g} s"
        ) from None
    return _parse_child_reply(completed)


def _parse_child_reply(completed: subprocess.CompletedProcess[bytes]) -> VideoInfo:
    lines = completed.stdout.decode("utf-8", "replace").strip().splitlines()
    try:
        reply = json.loads(lines[-1])
    except (IndexError, ValueError):
        reply = None
    if not isinstance(reply, dict):
        raise _error("probe_failed", _child_crash_detail(completed))
    if reply.get("ok") is True:
        return VideoInfo.from_json(reply["info"])
    raise VideoError(str(reply["code"]), str(reply["detail"]), str(reply["fix"]))


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return str(number)


def _child_crash_detail(completed: subprocess.CompletedProcess[bytes]) -> str:
    code = completed.returncode
    how = f"was killed by signal {_signal_name(-code)}" if code < 0 else f"exited with {code}"
    stderr = completed.stderr.decode("utf-8", "replace").strip()[-_STDERR_TAIL_CHARS:]
    return f"the probe process {how} without a result" + (f": {stderr}" if stderr else "")


# ---------------------------------------------------------------------------------------------
# Child side: everything that makes FFmpeg touch the file


def _child_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m ml.video", description="probe one video")
    parser.add_argument("--limits", default="{}", help="VideoLimits fields as JSON")
    parser.add_argument("path")
    args = parser.parse_args(argv)
    reply: dict[str, object]
    try:
        limits = VideoLimits(**json.loads(args.limits))
        _limit_own_resources(limits.max_memory_mb)
        reply = {"ok": True, "info": _probe_here(Path(args.path), limits).to_json()}
    except VideoError as exc:
        reply = {"ok": False, **exc.to_json()}
    except MemoryError:
        detail = "inspecting the file needed more memory than the probe is allowed"
        reply = {"ok": False, **_error("probe_failed", detail).to_json()}
    except Exception as exc:  # the parent must get a JSON line whatever FFmpeg raises
        detail = f"{type(exc).__name__}: {exc}".replace(args.path, Path(args.path).name)
        reply = {"ok": False, **_error("probe_failed", detail).to_json()}
    print(json.dumps(reply), flush=True)
    return 0


def _limit_own_resources(max_memory_mb: int) -> None:
    limit_bytes = max_memory_mb * 1024 * 1024
    try:
        _, hard = resource.getrlimit(resource.RLIMIT_AS)
        if hard != resource.RLIM_INFINITY:
            limit_bytes = min(limit_bytes, hard)
        # soft == hard, so nothing later in this process can raise it again.
        resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))
        # A decoder crash on a hostile file must not dump up to max_memory_mb of core to disk.
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    except (ValueError, OSError) as exc:
        raise _error(
            "probe_failed", f"cannot limit the probe to {max_memory_mb} MiB: {exc}"
        ) from exc


@dataclass(frozen=True)
class _Timing:
    fps: float
    duration_s: float
    frame_count: int
    frame_count_exact: bool
    end_s: float  # start time + duration: where the last frame ends on the stream clock


def _probe_here(path: Path, limits: VideoLimits) -> VideoInfo:
    head = _read_head(path)
    kind = sniff_video_container(head)
    if kind is None:
        raise _error("not_a_video", "the file is neither an MP4/MOV nor a Matroska/WebM video")
    _check_layout(path, kind, head)
    with _open_container(path, kind) as container:
        stream = _pick_video_stream(container)
        codec = _check_codec(stream)
        width_px, height_px = stream.codec_context.width, stream.codec_context.height
        _check_frame_size(width_px, height_px, limits)
        # One thread: we decode two frames, and every extra thread costs address space.
        stream.codec_context.thread_count = 1
        timing = _check_content(container, stream, limits)
        return VideoInfo(
            container=_container_name(kind, head),
            codec=codec,
            width_px=width_px,
            height_px=height_px,
            fps=timing.fps,
            duration_s=timing.duration_s,
            frame_count=timing.frame_count,
            frame_count_exact=timing.frame_count_exact,
            creation_time=_creation_time(container, stream),
            has_data_stream=_has_telemetry_stream(container),
        )


def _check_layout(path: Path, kind: str, head: bytes) -> None:
    """Cheap truncation check from the container's own size fields, before FFmpeg runs."""
    file_size = path.stat().st_size
    if kind == "mp4":
        with path.open("rb") as handle:
            problem = _mp4_layout_problem(handle, file_size)
    else:
        problem = _mkv_layout_problem(head, file_size)
    if problem is not None:
        raise _error("truncated", problem)


def _mp4_layout_problem(handle: BinaryIO, file_size: int) -> str | None:
    # Every top-level box declares its size, so a cut file shows up as a box (usually mdat)
    # running past EOF, or as a missing moov when the index was to be written last.
    offset = 0
    seen: set[bytes] = set()
    for _ in range(_MAX_TOP_LEVEL_BOXES):
        if offset >= file_size:
            break
        handle.seek(offset)
        header = handle.read(16)
        box = _mp4_box_size(header, file_size - offset)
        if box is None and not any(header):
            break  # a few bytes of zero padding, which some writers leave, is not a cut
        if box is None:
            return f"the file ends inside an MP4 box header at byte {offset}"
        box_type, box_size = box
        if box_size < 8:
            return None  # malformed rather than cut; FFmpeg decides what it is
        if offset + box_size > file_size:
            name = box_type.decode("latin-1")
            return (
                f"MP4 box {name!r} at byte {offset} declares {box_size} bytes but only "
                f"{file_size - offset} remain: the file was cut off"
            )
        seen.add(box_type)
        offset += box_size
    else:
        return None
    if b"moov" not in seen:
        return "no 'moov' index box: the recording was not finalised or the file was cut off"
    return None


def _mp4_box_size(header: bytes, bytes_left: int) -> tuple[bytes, int] | None:
    if len(header) < 8:
        return None
    size32, box_type = struct.unpack(">I4s", header[:8])
    if size32 == 1:  # 64-bit 'largesize' follows the type
        if len(header) < 16:
            return None
        return box_type, int(struct.unpack(">Q", header[8:16])[0])
    if size32 == 0:  # box extends to the end of the file
        return box_type, bytes_left
    return box_type, int(size32)


def _mkv_layout_problem(head: bytes, file_size: int) -> str | None:
    header = _read_ebml_element(head, 0)
    if header is None or header.data_size is None:
        return None
    segment = _read_ebml_element(head, header.data_start + header.data_size)
    # Live writers (browser MediaRecorder) leave the size 'unknown'; nothing to compare then.
    if segment is None or segment.element_id != _MKV_SEGMENT_ID or segment.data_size is None:
        return None
    if segment.data_start + segment.data_size > file_size:
        return (
            f"the Matroska segment declares {segment.data_size} bytes but only "
            f"{file_size - segment.data_start} are present: the file was cut off"
        )
    return None


def _open_container(path: Path, kind: str) -> InputContainer:
    import av

    options = {
        "protocol_whitelist": "file",
        "format_whitelist": _FORMAT_WHITELIST,
    }
    if kind == "mp4":
        # Data references may point at other local files; FFmpeg ignores them by default, and
        # this pins that default.
        options["enable_drefs"] = "0"
    try:
        # Forcing the demuxer skips FFmpeg's format probing (playlists, concat scripts, images).
        return av.open(
            str(path), mode="r", format=_DEMUXER_BY_KIND[kind], container_options=options
        )
    except av.error.FFmpegError as exc:
        raise _error(
            "not_a_video", f"the {kind} container cannot be read: {_reason(exc)}"
        ) from None


def _pick_video_stream(container: InputContainer) -> VideoStream:
    from av.stream import Disposition

    for stream in container.streams.video:
        # Cover art is stored as a one-frame 'video' stream; it is not the recording.
        if not stream.disposition & Disposition.attached_pic:
            return stream
    raise _error("not_a_video", "the file has no video track")


def _check_codec(stream: VideoStream) -> str:
    context = getattr(stream, "codec_context", None)
    codec: str = context.codec.canonical_name if context is not None else (stream.name or "?")
    if codec not in ACCEPTED_CODECS:
        accepted = ", ".join(sorted(ACCEPTED_CODECS))
        raise _error(
            "unsupported_codec", f"video codec {codec!r} is not accepted (accepted: {accepted})"
        )
    return codec


def _check_frame_size(width_px: int, height_px: int, limits: VideoLimits) -> None:
    if width_px <= 0 or height_px <= 0:
        raise _error("undecodable", f"the video track declares a {width_px}x{height_px} frame")
    # Compared orientation-free: a portrait phone clip stored as 2160x3840 is still 4K.
    long_px, short_px = max(width_px, height_px), min(width_px, height_px)
    cap_long_px = max(limits.max_width_px, limits.max_height_px)
    cap_short_px = min(limits.max_width_px, limits.max_height_px)
    if long_px > cap_long_px or short_px > cap_short_px:
        cap = f"{limits.max_width_px}x{limits.max_height_px}"
        raise _error(
            "too_large",
            f"{width_px}x{height_px} exceeds {cap}",
            f"Record or re-encode the video at {cap} or smaller (either orientation).",
        )


def _check_duration(duration_s: float, limits: VideoLimits) -> None:
    if duration_s > limits.max_duration_s:
        raise _error(
            "too_long",
            f"duration {duration_s:.2f} s exceeds the {limits.max_duration_s:g} s limit",
            f"Split the drive into parts of at most {_human_duration(limits.max_duration_s)} each.",
        )


def _human_duration(duration_s: float) -> str:
    if duration_s >= 3600:
        return f"{duration_s / 3600:.3g} h"
    if duration_s >= 60:
        return f"{duration_s / 60:.3g} min"
    return f"{duration_s:.3g} s"


def _check_content(container: InputContainer, stream: VideoStream, limits: VideoLimits) -> _Timing:
    """Duration cap, first-frame decode and truncation checks; returns the track's timing."""
    fps = _frame_rate(stream)
    timing = _declared_timing(container, stream, fps)
    if timing is None:
        return _scan_timing(container, stream, fps, limits)
    _check_duration(timing.duration_s, limits)
    _check_first_frame(stream, container.demux(stream), limits)
    _check_tail(container, stream, timing.end_s, fps)
    return timing


def _frame_rate(stream: VideoStream) -> float:
    rate = stream.average_rate or stream.guessed_rate
    if not rate or rate <= 0:
        raise _error("undecodable", "the video track declares no frame rate")
    return float(rate)


def _time_base(stream: VideoStream) -> Fraction:
    if not stream.time_base:
        raise _error("undecodable", "the video track declares no time base")
    return stream.time_base


def _declared_timing(container: InputContainer, stream: VideoStream, fps: float) -> _Timing | None:
    time_base = _time_base(stream)
    start_s = float(stream.start_time * time_base) if stream.start_time else 0.0
    if stream.duration:
        duration_s = float(stream.duration * time_base)
    elif container.duration:
        duration_s = container.duration / 1_000_000  # AV_TIME_BASE
    else:
        return None
    end_s = start_s + duration_s
    if stream.frames > 0:
        return _Timing(fps, duration_s, stream.frames, True, end_s)
    return _Timing(fps, duration_s, round(duration_s * fps), False, end_s)


@dataclass
class _DemuxTally:
    """What passed through a demux iterator: packet count, corrupt ones, time span."""

    time_base: Fraction
    fps: float
    packets: int = 0
    corrupt: int = 0
    first_pts: int | None = None
    end_pts: int | None = None

    def watch(self, packets: Iterator[Packet[VideoStream]]) -> Iterator[Packet[VideoStream]]:
        for packet in packets:
            if packet.size:  # the empty packet at EOF only flushes the decoder
                self._count(packet)
            yield packet

    def _count(self, packet: Packet[VideoStream]) -> None:
        self.packets += 1
        self.corrupt += packet.is_corrupt
        if packet.pts is None:
            return
        # Matroska may omit block durations; one nominal frame is the best stand-in.
        duration_pts = packet.duration or max(1, round(1 / (self.fps * self.time_base)))
        end_pts = packet.pts + duration_pts
        self.first_pts = packet.pts if self.first_pts is None else min(self.first_pts, packet.pts)
        self.end_pts = end_pts if self.end_pts is None else max(self.end_pts, end_pts)

    @property
    def end_s(self) -> float | None:
        return None if self.end_pts is None else float(self.end_pts * self.time_base)

    @property
    def span_s(self) -> float | None:
        if self.first_pts is None or self.end_pts is None:
            return None
        return float((self.end_pts - self.first_pts) * self.time_base)


def _scan_timing(
    container: InputContainer, stream: VideoStream, fps: float, limits: VideoLimits
) -> _Timing:
    """Measure a track that declares no duration (live-written WebM/MKV) in one demux pass.

    The pass also decodes the first frame. Demuxing without decoding is I/O bound; the
    too_long cut-off and the parent's timeout bound it. Such files carry no declared length,
    so a cut one is indistinguishable from a shorter recording.
    """
    import av

    tally = _DemuxTally(_time_base(stream), fps)
    packets = tally.watch(container.demux(stream))
    _check_first_frame(stream, packets, limits)
    try:
        for _ in packets:
            _check_duration(tally.span_s or 0.0, limits)
    except av.error.FFmpegError as exc:
        raise _error("undecodable", f"reading the video track failed: {_reason(exc)}") from None
    if tally.corrupt:
        raise _error("truncated", f"{tally.corrupt} video packets are cut short")
    if tally.span_s is None or tally.end_s is None:
        raise _error("undecodable", "the video track holds no timed packets")
    return _Timing(fps, tally.span_s, tally.packets, True, tally.end_s)


def _first_frame(
    stream: VideoStream, packets: Iterator[Packet[VideoStream]]
) -> tuple[VideoFrame | None, str]:
    """Decode until one frame comes out; (frame, '') or (None, why not)."""
    import av

    why = "the video track ended before any frame"
    for index, packet in enumerate(packets):
        if index >= _MAX_PACKETS_FOR_ONE_FRAME:
            return None, f"no frame after {_MAX_PACKETS_FOR_ONE_FRAME} packets ({why})"
        try:
            frames = stream.decode(packet)
        except av.error.FFmpegError as exc:
            # Keep going: one damaged leading packet should not condemn the whole file.
            why = f"decoder error: {_reason(exc)}"
            continue
        if frames:
            return frames[0], ""
    return None, why


def _check_first_frame(
    stream: VideoStream, packets: Iterator[Packet[VideoStream]], limits: VideoLimits
) -> None:
    import av

    try:
        frame, why = _first_frame(stream, packets)
    except av.error.FFmpegError as exc:  # raised by the demuxer, not the decoder
        raise _error(
            "undecodable", f"reading the first video packets failed: {_reason(exc)}"
        ) from None
    if frame is None:
        raise _error("undecodable", f"the first video frame cannot be decoded: {why}")
    # The bitstream may claim a larger picture than the container header did.
    _check_frame_size(frame.width, frame.height, limits)


def _check_tail(
    container: InputContainer, stream: VideoStream, declared_end_s: float, fps: float
) -> None:
    """Decode one frame at the last keyframe and demux (not decode) to EOF from there.

    This costs one GOP of I/O and one decoded frame however long the video is, and catches
    data missing at the end that the container index still promises.
    """
    import av

    tally = _DemuxTally(_time_base(stream), fps)
    last_frame_pts = int(max(0.0, declared_end_s - 1.0 / fps) / tally.time_base)
    try:
        container.seek(last_frame_pts, stream=stream, backward=True)
        stream.codec_context.flush_buffers()
        packets = tally.watch(container.demux(stream))
        frame, why = _first_frame(stream, packets)
        for _ in packets:
            pass
    except av.error.FFmpegError as exc:
        raise _error("truncated", f"reading near the declared end failed: {_reason(exc)}") from None
    if frame is None:
        raise _error("truncated", f"no frame decodes near the declared end: {why}")
    _judge_tail(tally, declared_end_s, fps)


def _judge_tail(tally: _DemuxTally, declared_end_s: float, fps: float) -> None:
    if tally.corrupt:
        raise _error("truncated", f"{tally.corrupt} video packets near the end are cut short")
    data_end_s = tally.end_s
    if data_end_s is None:
        raise _error("truncated", "no video packets near the declared end")
    if data_end_s < declared_end_s - max(_TAIL_TOLERANCE_S, 2.0 / fps):
        raise _error(
            "truncated",
            f"video data ends at {data_end_s:.2f} s but the file declares {declared_end_s:.2f} s",
        )


def _creation_time(container: InputContainer, stream: VideoStream) -> datetime | None:
    # As declared by the file. Cameras differ: GoPro writes its local wall clock labelled UTC,
    # so GPS time (when present) is the trustworthy clock.
    text = container.metadata.get("creation_time") or stream.metadata.get("creation_time")
    return _parse_creation_time(text) if text else None


def _parse_creation_time(text: str) -> datetime | None:
    try:
        moment = datetime.fromisoformat(text.strip())
    except ValueError:
        return None
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=UTC)  # FFmpeg reports MP4/MKV creation times in UTC
    moment = moment.astimezone(UTC)
    # MP4 counts from 1904 and many writers store 0 or the Unix epoch for 'unknown'.
    return None if moment.year < 1971 else moment


def _has_telemetry_stream(container: InputContainer) -> bool:
    # FFmpeg maps GoPro's GPMF 'gpmd' track to the bin_data codec; timecode (tmcd) and other
    # data tracks have no codec and do not count.
    return any(stream.name == "bin_data" for stream in container.streams.data)


# ---------------------------------------------------------------------------------------------
# Test-video writer (tests, demo)

_TEST_ENCODERS: Final = {"h264": "libx264", "hevc": "libx265", "mpeg4": "mpeg4"}
_TEST_MUXERS: Final = {".mp4": "mp4", ".mov": "mov", ".mkv": "matroska"}


def write_test_video(
    path: str | os.PathLike[str],
    *,
    width_px: int = 320,
    height_px: int = 180,
    fps: float | Fraction = 30,
    duration_s: float = 2.0,
    seed: int = 0,
    codec: str = "h264",
    faststart: bool = False,
    creation_time: datetime | None = None,
) -> Path:
    """Write a small real video: a seeded, deterministic moving pattern.

    The container follows the suffix (.mp4/.mov/.mkv); codec is 'h264' (libx264), 'hevc'
    (libx265) or 'mpeg4' (for exercising unsupported_codec). faststart puts moov first.
    """
    import av

    out = Path(path)
    muxer = _test_muxer(out)
    encoder = _test_encoder(codec)
    _check_test_frame_size(width_px, height_px)
    rate = Fraction(fps).limit_denominator(1001)
    frame_count = max(1, round(duration_s * rate))
    options = {"movflags": "+faststart"} if faststart and muxer != "matroska" else {}
    with av.open(str(out), mode="w", format=muxer, options=options) as container:
        if creation_time is not None:
            container.metadata["creation_time"] = _format_utc(creation_time) or ""
        stream = container.add_stream(encoder, rate=rate, options=_test_encoder_options(codec))
        if not isinstance(stream, av.VideoStream):
            raise TypeError(f"{encoder} did not create a video stream")
        stream.width, stream.height, stream.pix_fmt = width_px, height_px, "yuv420p"
        # One keyframe per second, like phones, so the probe's tail seek lands mid-file.
        stream.codec_context.gop_size = max(1, round(rate))
        for index in range(frame_count):
            pixels = _test_pattern(width_px, height_px, index, seed)
            frame = av.VideoFrame.from_ndarray(pixels, format="rgb24")
            frame.pts = index
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return out


def _check_test_frame_size(width_px: int, height_px: int) -> None:
    if width_px <= 0 or height_px <= 0 or width_px % 2 or height_px % 2:
        raise ValueError(f"frame size must be positive and even (yuv420p): {width_px}x{height_px}")


def _test_muxer(out: Path) -> str:
    muxer = _TEST_MUXERS.get(out.suffix.lower())
    if muxer is None:
        raise ValueError(f"unsupported suffix {out.suffix!r}; use one of {sorted(_TEST_MUXERS)}")
    return muxer


def _test_encoder(codec: str) -> str:
    import av

    encoder = _TEST_ENCODERS.get(codec)
    if encoder is None:
        raise ValueError(f"unsupported codec {codec!r}; use one of {sorted(_TEST_ENCODERS)}")
    if encoder not in av.codecs_available:
        raise RuntimeError(f"PyAV's FFmpeg has no {encoder} encoder")
    return encoder


# Byte-identical MP4s run to run need one x264 thread and no macroblock tree: with mbtree on,
# this x264 build gave two different bitstreams for the same frames in the same process
# (measured: 2 variants in 5 encodes at 320x180; 1 in 10 with mbtree=0). One thread still
# encodes 320x180 at several hundred fps.
DETERMINISTIC_X264_OPTIONS: Final = {
    "preset": "veryfast",
    "threads": "1",
    "x264-params": "threads=1:lookahead-threads=1:sliced-threads=0:mbtree=0",
}


def _test_encoder_options(codec: str) -> dict[str, str]:
    if codec == "h264":
        return dict(DETERMINISTIC_X264_OPTIONS)
    if codec == "hevc":
        return {"preset": "veryfast", "x265-params": "log-level=error"}
    return {}


def _test_pattern(width_px: int, height_px: int, index: int, seed: int) -> npt.NDArray[np.uint8]:
    """Seeded gradient background plus a square bouncing at a seeded velocity."""
    import numpy as np

    rng = np.random.default_rng(seed)
    tint = rng.integers(0, 256, size=3).astype(np.uint8)
    velocity = rng.integers(2, 7, size=2)
    # uint8 arithmetic wraps mod 256, which is the scrolling we want, at an eighth of the
    # memory of int64 (a 4096x2304 frame stays ~28 MB).
    cols = (np.arange(width_px) * 255 // width_px).astype(np.uint8)[None, :, None]
    rows = (np.arange(height_px) * 255 // height_px).astype(np.uint8)[:, None, None]
    frame = cols + rows + tint + np.uint8(index % 256)
    side_px = max(2, min(width_px, height_px) // 6)
    x_px = _bounce(int(velocity[0]) * index, width_px - side_px)
    y_px = _bounce(int(velocity[1]) * index, height_px - side_px)
    frame[y_px : y_px + side_px, x_px : x_px + side_px] = 255 - tint
    return frame


def _bounce(distance_px: int, span_px: int) -> int:
    if span_px <= 0:
        return 0
    phase = distance_px % (2 * span_px)
    return phase if phase <= span_px else 2 * span_px - phase


if __name__ == "__main__":
    raise SystemExit(_child_main(sys.argv[1:]))
