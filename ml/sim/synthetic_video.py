"""Real test videos: a seeded moving pattern, and films of a synthetic drive's camera motion.

`write_test_video` writes small deterministic MP4/MOV/MKV files (tests of probing, uploads,
frame extraction); `render_synthetic_video` films an `ml.sim.synthetic.SyntheticMotion` from a
pinhole camera over a textured ground plane, so optical flow and sync can be checked against
the known motion. `DETERMINISTIC_X264_OPTIONS` makes x264 byte-reproducible (also used by the
drive world, `ml.sim.drive`).
"""

from __future__ import annotations

import math
import os
from datetime import datetime
from fractions import Fraction
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from ml.sim.synthetic import SyntheticMotion
from ml.video import format_utc

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]


# --------------------------------------------------------------------------- test pattern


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
            container.metadata["creation_time"] = format_utc(creation_time) or ""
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


# --------------------------------------------------------------------------- synthetic drive film


class WorldRenderer:
    """Pinhole camera 1.4 m above a textured ground plane, with a textured panorama at
    infinity above the horizon; band-limited textures and distance fog avoid aliasing."""

    def __init__(self, width_px: int, height_px: int, hfov_deg: float, seed: int) -> None:
        rng = np.random.default_rng(seed + 20_011)
        self._ground = _smooth_noise(rng, (512, 512), sigma_cells=4.0)  # 0.25 m cells
        self._sky = _smooth_noise(rng, (256, 2048), sigma_cells=5.0)
        f = width_px / 2 / math.tan(math.radians(hfov_deg) / 2)
        xc = np.arange(width_px) + 0.5 - width_px / 2
        yc = np.arange(height_px) + 0.5 - height_px / 2
        below = yc > 0.5
        fwd = 1.4 * f / yc[below]  # ground distance of each lower row
        self._rows_below = below
        self._fwd_m = fwd[:, None] * np.ones((1, width_px))
        self._left_m = -xc[None, :] * fwd[:, None] / f
        self._fog = np.exp(-self._fwd_m / 25.0)
        self._sky_az = np.arctan2(-xc, f)[None, :] * np.ones((int((~below).sum()), 1))
        el = np.arctan2(-yc[~below][:, None], np.hypot(f, xc)[None, :])
        self._sky_row = np.clip(el / math.radians(45) * 255, 0, 255)
        self._shape = (height_px, width_px)

    def render(self, x_m: float, y_m: float, heading_rad: float) -> U8Array:
        """HxWx3 uint8 RGB seen from (x_m, y_m) looking along heading_rad."""
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        gx = x_m + self._fwd_m * c - self._left_m * s
        gy = y_m + self._fwd_m * s + self._left_m * c
        ground = _bilinear(self._ground, gy / 0.25, gx / 0.25)
        ground = ground * self._fog + 0.5 * (1 - self._fog)
        az = (heading_rad + self._sky_az) % (2 * math.pi) / (2 * math.pi) * 2048
        sky = _bilinear(self._sky, self._sky_row, az)
        gray = np.empty(self._shape)
        gray[self._rows_below] = ground
        gray[~self._rows_below] = sky
        tint = np.where(self._rows_below[:, None, None], [[[0.9, 0.85, 0.7]]], [[[0.7, 0.85, 1.0]]])
        return np.clip(gray[..., None] * tint * 255, 0, 255).astype(np.uint8)


def _smooth_noise(
    rng: np.random.Generator, shape: tuple[int, int], sigma_cells: float
) -> FloatArray:
    """Periodic Gaussian-filtered white noise scaled to [0, 1]."""
    noise = rng.normal(size=shape)
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.fftfreq(shape[1])[None, :]
    kernel = np.exp(-2 * (math.pi * sigma_cells) ** 2 * (kx**2 + ky**2))
    field_ = np.real(np.fft.ifft2(np.fft.fft2(noise) * kernel))
    field_ = (field_ - field_.mean()) / (4 * field_.std()) + 0.5
    out: FloatArray = np.clip(field_, 0.0, 1.0)
    return out


def _bilinear(tex: FloatArray, row: FloatArray, col: FloatArray) -> FloatArray:
    """Periodic bilinear lookup."""
    h, w = tex.shape
    r0, c0 = np.floor(row), np.floor(col)
    fr, fc = row - r0, col - c0
    r0i, c0i = r0.astype(np.int64) % h, c0.astype(np.int64) % w
    r1i, c1i = (r0i + 1) % h, (c0i + 1) % w
    top = tex[r0i, c0i] * (1 - fc) + tex[r0i, c1i] * fc
    bottom = tex[r1i, c0i] * (1 - fc) + tex[r1i, c1i] * fc
    out: FloatArray = top * (1 - fr) + bottom * fr
    return out


def render_synthetic_video(
    path: str | os.PathLike[str],
    motion: SyntheticMotion,
    *,
    width_px: int = 160,
    height_px: int = 90,
    fps: int = 30,
    hfov_deg: float = 65.0,
    seed: int = 0,
    render_scale: int = 1,
    noise_levels: int = 0,
    preset: str = "veryfast",
) -> Path:
    """Real H.264 MP4 of the motion's video span (pts = frame index at 1/fps).

    render_scale > 1 renders at 1/render_scale of the size and upscales, and noise_levels adds
    +-noise_levels of sensor-like noise: for big files that must cost what a camera's video
    costs to decode (an upscaled render alone compresses to a fraction of a phone's bitrate).
    """
    import av
    import cv2

    out = Path(path)
    renderer = WorldRenderer(width_px // render_scale, height_px // render_scale, hfov_deg, seed)
    n = round(motion.video_s * fps) + 1
    rng = np.random.default_rng(seed + 30_011)
    shape = (height_px, width_px, 3)
    noise = [
        rng.integers(-noise_levels, noise_levels + 1, size=shape, dtype=np.int16) for _ in range(7)
    ]
    with av.open(str(out), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps), options={"preset": preset})
        stream.width, stream.height, stream.pix_fmt = width_px, height_px, "yuv420p"
        stream.codec_context.gop_size = fps  # one keyframe per second, like phones
        for i in range(n):
            rgb = renderer.render(*motion.at(i / fps))
            if render_scale > 1:
                big = cv2.resize(rgb, (width_px, height_px), interpolation=cv2.INTER_LINEAR)
                rgb = np.asarray(big, dtype=np.uint8)
            if noise_levels:
                rgb = np.clip(rgb + noise[i % len(noise)], 0, 255).astype(np.uint8)
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return out
