"""Probe uploaded drive videos safely: the caller's side (errors, limits, result, sniffing).

`probe_video` never lets FFmpeg parse untrusted bytes inside the calling (server) process: a
crafted file can hang a demuxer, exhaust memory or hit a decoder bug, so the PyAV work runs in a
short-lived child (`python -m ml.video_probe`) under a wall-clock timeout and an address-space
rlimit. The parent only reads the first bytes itself (magic-number sniffing) and parses one JSON
line. Small real test videos are written by `ml.sim.synthetic_video.write_test_video`.

Accepted video codecs: h264, hevc, vp9, av1 (all have software decoders in PyAV's FFmpeg).
Accepted containers: ISO BMFF (mp4/mov/3gp) and Matroska/WebM, recognised by magic bytes only.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Final, NamedTuple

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
MKV_SEGMENT_ID: Final = b"\x18\x53\x80\x67"
# HEIF/AVIF photos are ISO BMFF too; they must not be mistaken for videos. (Image-sequence
# brands such as 'msf1' are left alone: FFmpeg reads them as video, and that is harmless.)
_STILL_IMAGE_BRANDS: Final = frozenset({b"heic", b"heix", b"heim", b"heis", b"mif1", b"avif"})
_URL_LIKE: Final = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*:")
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


def video_error(code: str, detail: str, fix: str | None = None) -> VideoError:
    return VideoError(code, detail, fix if fix is not None else _FIX[code])


def ffmpeg_reason(exc: BaseException) -> str:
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
        data["creation_time"] = format_utc(self.creation_time)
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
            creation_time=parse_creation_time(created) if isinstance(created, str) else None,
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


def format_utc(moment: datetime | None) -> str | None:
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


class EbmlElement(NamedTuple):
    element_id: bytes
    data_start: int
    data_size: int | None  # None: 'unknown size', written by live recorders


def read_ebml_element(buf: bytes, pos: int) -> EbmlElement | None:
    element_id = _read_vint(buf, pos, keep_marker=True)
    if element_id is None:
        return None
    id_len = element_id[1]
    size = _read_vint(buf, pos + id_len, keep_marker=False)
    if size is None:
        return None
    size_value, size_len = size
    unknown = size_value == (1 << (7 * size_len)) - 1
    return EbmlElement(
        buf[pos : pos + id_len], pos + id_len + size_len, None if unknown else size_value
    )


def _ebml_doctype(head: bytes) -> str | None:
    header = read_ebml_element(head, 0)
    if header is None or header.element_id != _EBML_MAGIC or header.data_size is None:
        return None
    pos, end = header.data_start, min(len(head), header.data_start + header.data_size)
    while pos < end:
        child = read_ebml_element(head, pos)
        if child is None or child.data_size is None:
            return None
        child_end = child.data_start + child.data_size
        if child.element_id == _EBML_DOCTYPE_ID:
            return head[child.data_start : child_end].decode("ascii", "replace")
        pos = child_end
    return None


def container_name(kind: str, head: bytes) -> str:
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
    head = read_head(file_path)
    if not head:
        raise video_error("not_a_video", "the file is empty")
    # Rejecting non-videos here saves a process spawn and keeps FFmpeg's format probing (which
    # would happily parse playlists or images) away from files that cannot be ours.
    if sniff_video_container(head) is None:
        raise video_error("not_a_video", "the file is neither an MP4/MOV nor a Matroska/WebM video")
    return _run_probe_child(file_path, limits)


def _local_file(path: str | os.PathLike[str]) -> Path:
    text = os.fspath(path)
    # FFmpeg treats 'scheme:...' as a protocol; refuse before anything reaches it.
    if _URL_LIKE.match(text) or "://" in text:
        raise video_error(
            "not_a_video",
            f"{text!r} looks like a URL; only local files are probed",
            "Upload the video file itself instead of a link.",
        )
    # strict=True raises FileNotFoundError; an absolute path also means FFmpeg sees 'file'.
    resolved = Path(text).resolve(strict=True)
    if not resolved.is_file():
        raise video_error("not_a_video", f"{resolved.name!r} is not a regular file")
    return resolved


def read_head(path: Path) -> bytes:
    with path.open("rb") as handle:
        return handle.read(_HEAD_BYTES)


# The probe runs below the CPU priority of the server that spawns it: on a busy machine the
# server's requests get the CPU first, and a probe (~0.3 CPU-s of Python and FFmpeg start-up)
# takes what is left. Under 20 uploading phones, GETs waited seconds behind probes otherwise
# (bench/load.py).
CHILD_NICE = ["nice", "-n", "10"] if shutil.which("nice") else []


def _child_command(path: Path, limits: VideoLimits) -> list[str]:
    limits_json = json.dumps(asdict(limits))
    probe = [sys.executable, "-m", "ml.video_probe", "--limits", limits_json, "--", str(path)]
    return [*CHILD_NICE, *probe]


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    # glibc reserves 64 MiB of address space per malloc arena (one per thread); RLIMIT_AS counts
    # reservations, so without a cap a many-core host fails the limit before touching memory.
    env["MALLOC_ARENA_MAX"] = "2"
    return env


def _run_probe_child(path: Path, limits: VideoLimits) -> VideoInfo:
    # cwd = the directory holding the ml package, so `-m ml.video_probe` resolves without an
    # install.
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
        raise video_error(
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
        raise video_error("probe_failed", _child_crash_detail(completed))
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


def parse_creation_time(text: str) -> datetime | None:
    try:
        moment = datetime.fromisoformat(text.strip())
    except ValueError:
        return None
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=UTC)  # FFmpeg reports MP4/MKV creation times in UTC
    moment = moment.astimezone(UTC)
    # MP4 counts from 1904 and many writers store 0 or the Unix epoch for 'unknown'.
    return None if moment.year < 1971 else moment
