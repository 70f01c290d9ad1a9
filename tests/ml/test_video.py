"""ml.video: probing real videos (PyAV-written and two GoPro files) and hostile input."""

from __future__ import annotations

import io
import json
import pickle
import random
import struct
import zlib
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import av
import numpy as np
import pytest

from ml.sim.synthetic_video import write_test_video
from ml.video import (
    ACCEPTED_CODECS,
    VIDEO_ERROR_CODES,
    VideoError,
    VideoInfo,
    VideoLimits,
    probe_video,
    sniff_video_container,
)
from tests.conftest import SHARED_DATA

if TYPE_CHECKING:
    from _typeshed import ReadableBuffer

GOPRO_DIR = SHARED_DATA / "gopro_gpmf_walk"


@pytest.fixture(scope="module")
def videos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The valid videos most tests start from, written once per module to keep the suite fast."""
    root = tmp_path_factory.mktemp("videos")
    stamp = datetime(2024, 5, 1, 12, 30, 5, tzinfo=UTC)
    write_test_video(root / "moov_end.mp4", creation_time=stamp)
    write_test_video(root / "faststart.mp4", faststart=True)
    write_test_video(root / "clip.mkv")
    return root


def _cut(src: Path, dst: Path, fraction: float) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def _probe_error(path: Path, limits: VideoLimits | None = None) -> VideoError:
    with pytest.raises(VideoError) as caught:
        probe_video(path, limits or VideoLimits())
    error = caught.value
    assert error.code in VIDEO_ERROR_CODES
    assert error.detail
    assert error.fix
    # Details go to the client, so they must not reveal where the server keeps files.
    assert str(path.resolve().parent) not in error.detail
    return error


def _png_bytes() -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(kind + body)
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\x00\x00"))
        + chunk(b"IEND", b"")
    )


class _Sink(io.RawIOBase):
    """A non-seekable output, so the Matroska muxer writes like a live recorder."""

    def __init__(self) -> None:
        super().__init__()
        self.data = bytearray()

    def writable(self) -> bool:
        return True

    def write(self, chunk: ReadableBuffer) -> int:
        self.data += bytes(chunk)
        return len(memoryview(chunk))


def _remux_as_live_matroska(src: Path, dst: Path) -> Path:
    sink = _Sink()
    with av.open(str(src)) as source, av.open(sink, mode="w", format="matroska") as live:
        video_in = source.streams.video[0]
        video_out = live.add_stream_from_template(video_in)
        for packet in source.demux(video_in):
            if packet.size:
                packet.stream = video_out
                live.mux(packet)
    dst.write_bytes(bytes(sink.data))
    return dst


_GPX = b'<?xml version="1.0"?>\n<gpx version="1.1" creator="t"><trk><trkseg/></trk></gpx>\n'


# --- valid videos ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "width_px", "height_px", "fps", "duration_s", "frame_count"),
    [
        ("a.mp4", 320, 180, 30, 2.0, 60),
        ("b.mp4", 256, 144, 25, 1.0, 25),
        ("c.mov", 320, 240, 30000 / 1001, 1.5, 45),
    ],
)
def test_probe_reports_what_was_written(
    tmp_path: Path,
    name: str,
    width_px: int,
    height_px: int,
    fps: float,
    duration_s: float,
    frame_count: int,
) -> None:
    path = write_test_video(
        tmp_path / name, width_px=width_px, height_px=height_px, fps=fps, duration_s=duration_s
    )
    info = probe_video(path)
    assert (info.container, info.codec) == ("mp4", "h264")
    assert (info.width_px, info.height_px) == (width_px, height_px)
    assert info.fps == pytest.approx(fps, rel=1e-6)
    assert (info.frame_count, info.frame_count_exact) == (frame_count, True)
    assert info.duration_s == pytest.approx(frame_count / fps, abs=1 / fps)
    assert info.creation_time is None
    assert info.has_data_stream is False


def test_probe_reads_creation_time_as_utc(videos: Path) -> None:
    info = probe_video(videos / "moov_end.mp4")
    assert info.creation_time == datetime(2024, 5, 1, 12, 30, 5, tzinfo=UTC)
    assert info.to_json()["creation_time"] == "2024-05-01T12:30:05Z"


def test_probe_faststart_mp4(videos: Path) -> None:
    info = probe_video(videos / "faststart.mp4")
    assert (info.container, info.codec, info.frame_count) == ("mp4", "h264", 60)


def test_probe_matroska_estimates_frame_count(videos: Path) -> None:
    info = probe_video(videos / "clip.mkv")
    assert (info.container, info.codec) == ("matroska", "h264")
    assert info.duration_s == pytest.approx(2.0, abs=1 / 30)
    # Matroska keeps no frame count, so it is derived from duration x fps.
    assert (info.frame_count, info.frame_count_exact) == (60, False)


@pytest.mark.skipif("libx265" not in av.codecs_available, reason="no libx265 in PyAV")
def test_probe_hevc(tmp_path: Path) -> None:
    info = probe_video(write_test_video(tmp_path / "h.mp4", codec="hevc", duration_s=1.0))
    assert (info.codec, info.frame_count) == ("hevc", 30)
    assert "hevc" in ACCEPTED_CODECS


def test_portrait_video_fits_landscape_cap(tmp_path: Path) -> None:
    path = write_test_video(tmp_path / "portrait.mp4", width_px=180, height_px=320, duration_s=0.5)
    info = probe_video(path, VideoLimits(max_width_px=320, max_height_px=180))
    assert (info.width_px, info.height_px) == (180, 320)


def test_live_matroska_without_duration_is_measured(videos: Path, tmp_path: Path) -> None:
    live = _remux_as_live_matroska(videos / "clip.mkv", tmp_path / "live.mkv")
    info = probe_video(live)
    assert info.duration_s == pytest.approx(2.0, abs=1 / 30)
    # Counted packet by packet, since nothing was declared.
    assert (info.frame_count, info.frame_count_exact) == (60, True)
    error = _probe_error(live, VideoLimits(max_duration_s=1.5))
    assert error.code == "too_long"


def test_zero_padding_after_the_last_box_is_accepted(videos: Path, tmp_path: Path) -> None:
    path = tmp_path / "padded.mp4"
    path.write_bytes((videos / "moov_end.mp4").read_bytes() + bytes(4))
    assert probe_video(path).frame_count == 60


def test_video_info_json_round_trip(videos: Path) -> None:
    info = probe_video(videos / "moov_end.mp4")
    data = json.loads(json.dumps(info.to_json()))
    assert VideoInfo.from_json(data) == info


@pytest.mark.parametrize(
    ("name", "frame_count", "duration_s", "created"),
    [
        ("gopro_hero7_walk.mp4", 352, 11.745, datetime(2019, 5, 6, 11, 13, 28, tzinfo=UTC)),
        ("gopro_max_heromode_walk.mp4", 315, 10.51, datetime(2019, 11, 18, 15, 45, 32, tzinfo=UTC)),
    ],
)
def test_probe_real_gopro_file(
    name: str, frame_count: int, duration_s: float, created: datetime
) -> None:
    if not GOPRO_DIR.is_dir():
        pytest.skip(f"shared data not present at {GOPRO_DIR}")
    info = probe_video(GOPRO_DIR / name)
    assert (info.container, info.codec) == ("mp4", "h264")
    assert (info.width_px, info.height_px) == (848, 480)
    assert info.fps == pytest.approx(30000 / 1001)
    assert (info.frame_count, info.frame_count_exact) == (frame_count, True)
    assert info.duration_s == pytest.approx(duration_s, abs=1 / info.fps)
    # GoPro writes its local clock labelled UTC; the probe reports what the file declares.
    assert info.creation_time == created
    assert info.has_data_stream is True


# --- hostile and out-of-limits input ---------------------------------------------------------


def test_empty_file_is_not_a_video(tmp_path: Path) -> None:
    path = tmp_path / "empty.mp4"
    path.write_bytes(b"")
    assert _probe_error(path).code == "not_a_video"


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("random.mp4", random.Random(0).randbytes(50_000)),
        ("image.mp4", _png_bytes()),
        ("track.mp4", _GPX),
    ],
)
def test_non_video_bytes_are_not_a_video(tmp_path: Path, name: str, content: bytes) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    assert _probe_error(path).code == "not_a_video"


def test_audio_only_mp4_is_not_a_video(tmp_path: Path) -> None:
    path = tmp_path / "audio.mp4"
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("aac", rate=48_000)
        frame = av.AudioFrame.from_ndarray(
            np.zeros((1, 1024), np.float32), format="fltp", layout="mono"
        )
        frame.sample_rate, frame.pts = 48_000, 0
        container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    error = _probe_error(path)
    assert (error.code, error.detail) == ("not_a_video", "the file has no video track")


@pytest.mark.parametrize("name", ["moov_end.mp4", "faststart.mp4", "clip.mkv"])
def test_file_cut_in_half_is_truncated(videos: Path, tmp_path: Path, name: str) -> None:
    path = _cut(videos / name, tmp_path / name, 0.5)
    error = _probe_error(path)
    assert error.code == "truncated"
    assert "cut off" in error.detail


@pytest.mark.parametrize("fraction", [0.5, 0.9])
def test_data_missing_behind_an_open_ended_mdat_is_truncated(
    videos: Path, tmp_path: Path, fraction: float
) -> None:
    # mdat size 0 means 'to end of file', so the box walk cannot see the cut; the tail decode
    # must notice that the index promises frames the file no longer holds.
    data = bytearray((videos / "faststart.mp4").read_bytes())
    mdat = data.index(b"mdat")
    data[mdat - 4 : mdat] = bytes(4)
    path = tmp_path / "open_mdat.mp4"
    path.write_bytes(bytes(data[: int(len(data) * fraction)]))
    assert _probe_error(path).code == "truncated"


@pytest.mark.parametrize("name", ["moov_end.mp4", "faststart.mp4"])
def test_garbage_mdat_payload_is_undecodable(videos: Path, tmp_path: Path, name: str) -> None:
    data = bytearray((videos / name).read_bytes())
    start = data.index(b"mdat") + 4
    size = struct.unpack(">I", data[start - 8 : start - 4])[0] - 8
    data[start : start + size] = random.Random(1).randbytes(size)
    path = tmp_path / name
    path.write_bytes(bytes(data))
    assert _probe_error(path).code == "undecodable"


def test_mpeg4_part2_is_unsupported_codec(tmp_path: Path) -> None:
    path = write_test_video(tmp_path / "old.mp4", codec="mpeg4", duration_s=0.5)
    error = _probe_error(path)
    assert error.code == "unsupported_codec"
    assert "'mpeg4'" in error.detail


def test_wider_than_4k_is_too_large(tmp_path: Path) -> None:
    path = write_test_video(tmp_path / "big.mp4", width_px=4096, height_px=2304, duration_s=1 / 30)
    error = _probe_error(path)
    assert (error.code, error.detail) == ("too_large", "4096x2304 exceeds 3840x2160")


def test_lowered_size_cap_is_too_large(videos: Path) -> None:
    error = _probe_error(videos / "moov_end.mp4", VideoLimits(max_width_px=160, max_height_px=90))
    assert (error.code, error.detail) == ("too_large", "320x180 exceeds 160x90")


def test_lowered_duration_cap_is_too_long(videos: Path) -> None:
    error = _probe_error(videos / "faststart.mp4", VideoLimits(max_duration_s=1.5))
    assert error.code == "too_long"
    assert "1.5 s" in error.detail


def test_slow_probe_times_out(videos: Path) -> None:
    error = _probe_error(videos / "moov_end.mp4", VideoLimits(timeout_s=0.001))
    assert error.code == "probe_timeout"


def test_memory_cap_too_small_fails_the_probe(videos: Path) -> None:
    # 64 MiB of address space cannot even map FFmpeg's libraries: the child must report it.
    error = _probe_error(videos / "moov_end.mp4", VideoLimits(max_memory_mb=64))
    assert error.code == "probe_failed"


@pytest.mark.parametrize("url", ["http://example.com/a.mp4", "file:///etc/passwd", "concat:a|b"])
def test_url_like_paths_are_refused(url: str) -> None:
    with pytest.raises(VideoError) as caught:
        probe_video(url)
    assert caught.value.code == "not_a_video"


def test_missing_file_is_a_caller_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        probe_video(tmp_path / "absent.mp4")


def test_directory_is_not_a_video(tmp_path: Path) -> None:
    assert _probe_error(tmp_path).code == "not_a_video"


# --- sniffing, errors, limits, writer --------------------------------------------------------


def test_sniff_recognises_containers_by_magic_bytes(videos: Path, tmp_path: Path) -> None:
    mov = write_test_video(tmp_path / "q.mov", duration_s=0.2)
    assert sniff_video_container((videos / "moov_end.mp4").read_bytes()[:64]) == "mp4"
    assert sniff_video_container(mov.read_bytes()[:64]) == "mp4"
    assert sniff_video_container((videos / "clip.mkv").read_bytes()[:64]) == "matroska"
    assert sniff_video_container(_png_bytes()) is None
    assert sniff_video_container(_GPX) is None
    assert sniff_video_container(b"") is None


def test_sniff_refuses_heif_photos() -> None:
    heic = b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00mif1heic"
    assert sniff_video_container(heic) is None


def test_video_error_pickles_and_serialises() -> None:
    error = VideoError("too_long", "4.0 h exceeds 3 h", "Split it.")
    clone = pickle.loads(pickle.dumps(error))
    assert (clone.code, clone.detail, clone.fix) == ("too_long", "4.0 h exceeds 3 h", "Split it.")
    assert isinstance(clone, ValueError)
    assert json.loads(json.dumps(error.to_json()))["code"] == "too_long"


def test_limits_must_be_positive() -> None:
    with pytest.raises(ValueError, match="timeout_s"):
        VideoLimits(timeout_s=0)


def _decoded_frame(path: Path, index: int) -> np.ndarray:
    with av.open(str(path)) as container:
        for number, frame in enumerate(container.decode(video=0)):
            if number == index:
                return frame.to_ndarray(format="rgb24").astype(np.int16)
    raise AssertionError(f"{path} has no frame {index}")


def test_writer_pattern_is_deterministic_per_seed(tmp_path: Path) -> None:
    # libx264's bytes are not bit-exact run to run in this build, so compare pixels.
    first = _decoded_frame(write_test_video(tmp_path / "1.mp4", duration_s=0.5, seed=3), 10)
    again = _decoded_frame(write_test_video(tmp_path / "2.mp4", duration_s=0.5, seed=3), 10)
    other = _decoded_frame(write_test_video(tmp_path / "3.mp4", duration_s=0.5, seed=4), 10)
    assert np.abs(first - again).mean() < 2.0
    assert np.abs(first - other).mean() > 20.0
