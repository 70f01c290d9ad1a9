"""The probe's child process: everything that makes FFmpeg touch an untrusted video.

`ml.video.probe_video` runs ``python -m ml.video_probe --limits JSON -- PATH`` under a
wall-clock timeout; this module caps its own address space (RLIMIT_AS) and core size, checks
the container layout for truncation from its size fields, opens the file with a forced demuxer
and protocol/format whitelists, decodes the first frame and one frame near the declared end,
and prints one JSON line: ``{"ok": true, "info": VideoInfo}`` or ``{"ok": false, code, detail,
fix}``. Nothing here runs in the server's process.
"""

from __future__ import annotations

import argparse
import json
import resource
import struct
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, Final

from ml.video import (
    ACCEPTED_CODECS,
    MKV_SEGMENT_ID,
    VideoError,
    VideoInfo,
    VideoLimits,
    container_name,
    ffmpeg_reason,
    parse_creation_time,
    read_ebml_element,
    read_head,
    sniff_video_container,
    video_error,
)

if TYPE_CHECKING:
    from av.container import InputContainer
    from av.packet import Packet
    from av.video.frame import VideoFrame
    from av.video.stream import VideoStream

_DEMUXER_BY_KIND: Final = {"mp4": "mp4", "matroska": "matroska"}
_FORMAT_WHITELIST: Final = "mov,mp4,m4a,3gp,3g2,mj2,matroska,webm"
# A top-level box walk costs one seek per box; beyond this many we stop judging the layout
# (a hostile file of tiny boxes) and leave the verdict to FFmpeg and the tail decode.
_MAX_TOP_LEVEL_BOXES: Final = 1_000_000
# Enough for any decoder delay (B-frame reordering, a few broken leading packets).
_MAX_PACKETS_FOR_ONE_FRAME: Final = 64
_TAIL_TOLERANCE_S: Final = 0.5


def _child_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m ml.video_probe", description="probe one video")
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
        reply = {"ok": False, **video_error("probe_failed", detail).to_json()}
    except Exception as exc:  # the parent must get a JSON line whatever FFmpeg raises
        detail = f"{type(exc).__name__}: {exc}".replace(args.path, Path(args.path).name)
        reply = {"ok": False, **video_error("probe_failed", detail).to_json()}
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
        raise video_error(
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
    head = read_head(path)
    kind = sniff_video_container(head)
    if kind is None:
        raise video_error("not_a_video", "the file is neither an MP4/MOV nor a Matroska/WebM video")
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
            container=container_name(kind, head),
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
        raise video_error("truncated", problem)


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
    header = read_ebml_element(head, 0)
    if header is None or header.data_size is None:
        return None
    segment = read_ebml_element(head, header.data_start + header.data_size)
    # Live writers (browser MediaRecorder) leave the size 'unknown'; nothing to compare then.
    if segment is None or segment.element_id != MKV_SEGMENT_ID or segment.data_size is None:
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
        raise video_error(
            "not_a_video", f"the {kind} container cannot be read: {ffmpeg_reason(exc)}"
        ) from None


def _pick_video_stream(container: InputContainer) -> VideoStream:
    from av.stream import Disposition

    for stream in container.streams.video:
        # Cover art is stored as a one-frame 'video' stream; it is not the recording.
        if not stream.disposition & Disposition.attached_pic:
            return stream
    raise video_error("not_a_video", "the file has no video track")


def _check_codec(stream: VideoStream) -> str:
    context = getattr(stream, "codec_context", None)
    codec: str = context.codec.canonical_name if context is not None else (stream.name or "?")
    if codec not in ACCEPTED_CODECS:
        accepted = ", ".join(sorted(ACCEPTED_CODECS))
        raise video_error(
            "unsupported_codec", f"video codec {codec!r} is not accepted (accepted: {accepted})"
        )
    return codec


def _check_frame_size(width_px: int, height_px: int, limits: VideoLimits) -> None:
    if width_px <= 0 or height_px <= 0:
        raise video_error("undecodable", f"the video track declares a {width_px}x{height_px} frame")
    # Compared orientation-free: a portrait phone clip stored as 2160x3840 is still 4K.
    long_px, short_px = max(width_px, height_px), min(width_px, height_px)
    cap_long_px = max(limits.max_width_px, limits.max_height_px)
    cap_short_px = min(limits.max_width_px, limits.max_height_px)
    if long_px > cap_long_px or short_px > cap_short_px:
        cap = f"{limits.max_width_px}x{limits.max_height_px}"
        raise video_error(
            "too_large",
            f"{width_px}x{height_px} exceeds {cap}",
            f"Record or re-encode the video at {cap} or smaller (either orientation).",
        )


def _check_duration(duration_s: float, limits: VideoLimits) -> None:
    if duration_s > limits.max_duration_s:
        raise video_error(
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
        raise video_error("undecodable", "the video track declares no frame rate")
    return float(rate)


def _time_base(stream: VideoStream) -> Fraction:
    if not stream.time_base:
        raise video_error("undecodable", "the video track declares no time base")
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
        raise video_error(
            "undecodable", f"reading the video track failed: {ffmpeg_reason(exc)}"
        ) from None
    if tally.corrupt:
        raise video_error("truncated", f"{tally.corrupt} video packets are cut short")
    if tally.span_s is None or tally.end_s is None:
        raise video_error("undecodable", "the video track holds no timed packets")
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
            why = f"decoder error: {ffmpeg_reason(exc)}"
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
        raise video_error(
            "undecodable", f"reading the first video packets failed: {ffmpeg_reason(exc)}"
        ) from None
    if frame is None:
        raise video_error("undecodable", f"the first video frame cannot be decoded: {why}")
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
        raise video_error(
            "truncated", f"reading near the declared end failed: {ffmpeg_reason(exc)}"
        ) from None
    if frame is None:
        raise video_error("truncated", f"no frame decodes near the declared end: {why}")
    _judge_tail(tally, declared_end_s, fps)


def _judge_tail(tally: _DemuxTally, declared_end_s: float, fps: float) -> None:
    if tally.corrupt:
        raise video_error("truncated", f"{tally.corrupt} video packets near the end are cut short")
    data_end_s = tally.end_s
    if data_end_s is None:
        raise video_error("truncated", "no video packets near the declared end")
    if data_end_s < declared_end_s - max(_TAIL_TOLERANCE_S, 2.0 / fps):
        raise video_error(
            "truncated",
            f"video data ends at {data_end_s:.2f} s but the file declares {declared_end_s:.2f} s",
        )


def _creation_time(container: InputContainer, stream: VideoStream) -> datetime | None:
    # As declared by the file. Cameras differ: GoPro writes its local wall clock labelled UTC,
    # so GPS time (when present) is the trustworthy clock.
    text = container.metadata.get("creation_time") or stream.metadata.get("creation_time")
    return parse_creation_time(text) if text else None


def _has_telemetry_stream(container: InputContainer) -> bool:
    # FFmpeg maps GoPro's GPMF 'gpmd' track to the bin_data codec; timecode (tmcd) and other
    # data tracks have no codec and do not count.
    return any(stream.name == "bin_data" for stream in container.streams.data)


if __name__ == "__main__":
    raise SystemExit(_child_main(sys.argv[1:]))
