"""Bench for issue 5 items 4 and 6: the single frames + sync pass against pure decoding.

1. Speed: a synthetic 720p 30 fps H.264 drive (rendered at 320x180, upscaled, with sensor-like
   noise so it costs what camera video costs to decode). In one run: pure decode, then
   `ml.frames.extract_frames` (decode + 10 fps RGB 320x180 + past-gray ring + optical-flow
   motion), then pure decode again; each in a fresh child process so its peak RSS is its own.
   Prints wall(extract) / mean wall(decode) (issue target <= 1.5) and the peak RSS of each.
2. Accuracy: N seeded drives at 160x90 with a known injected clock offset, GPS at 1 Hz with
   sigma = 4 m Gauss-Markov noise; bearing/speed either from the noisy positions or
   Doppler-like (3 deg, 0.3 m/s white noise, as phones report). Prints per-seed errors and
   the share within 0.1 s (issue target: >= 90 %).

    python bench/annotate_video.py                      # 2-minute 720p file, 5 seeds x 2 min
    python bench/annotate_video.py --minutes 10 --sync-minutes 5 --seeds 10

Generated videos are cached in --cache-dir (writing 720p is slower than real time on 2 cores).
Figures are printed, never asserted.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ml.data.frames import FrameStore
from ml.frames import FramesConfig, extract_frames
from ml.sim.synthetic import synthetic_motion, synthetic_track
from ml.sim.synthetic_video import render_synthetic_video
from ml.sync import SyncConfig, estimate_offset
from ml.track import Track

_START_S = 1_700_000_000.0


def _cached_video(cache: Path, name: str, make: Callable[[Path], object]) -> Path:
    path = cache / name
    if not path.exists():
        tmp = path.with_suffix(".tmp.mp4")
        make(tmp)
        tmp.rename(path)
    return path


def _child(mode: str, video: Path, out: Path) -> None:
    """Runs in a fresh process: one decode or one extraction, then prints JSON."""
    import av

    began = time.perf_counter()
    frames = 0
    if mode == "decode":
        with av.open(str(video)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for packet in container.demux(stream):
                frames += len(packet.decode())
    else:
        extract_frames(FramesConfig(), video, _START_S, out)
        frames = FrameStore(out).stats.frames_decoded
    wall_s = time.perf_counter() - began
    usage = resource.getrusage(resource.RUSAGE_SELF)
    # CPU seconds as well: on a shared machine the wall-clock ratio moves with other load.
    cpu_s = usage.ru_utime + usage.ru_stime
    print(
        json.dumps(
            {"wall_s": wall_s, "cpu_s": cpu_s, "frames": frames, "peak_rss_mb": _peak_rss_mb()}
        )
    )


def _peak_rss_mb() -> float:
    """This process's own peak RSS. VmHWM, because Linux carries ru_maxrss across fork + exec
    (a child would report its parent's peak when that is bigger)."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _run_child(mode: str, video: Path, out: Path) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--child", mode, str(video), str(out)]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    result: dict[str, float] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def bench_speed(minutes: float, cache: Path) -> None:
    motion = synthetic_motion(0, video_s=minutes * 60, margin_s=1.0)
    print(f"== speed: {minutes:g} min 720p 30 fps synthetic drive (cache {cache})", flush=True)
    began = time.perf_counter()

    def make(path: Path) -> Path:
        return render_synthetic_video(
            path,
            motion,
            width_px=1280,
            height_px=720,
            render_scale=4,
            noise_levels=6,
            preset="superfast",
        )

    video = _cached_video(cache, f"drive720_{minutes:g}min.mp4", make)
    print(
        f"video ready in {time.perf_counter() - began:.0f} s: {video.stat().st_size / 1e6:.0f} MB"
    )
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        out = Path(tmp) / "frames"
        first = _run_child("decode", video, out)
        extract = _run_child("extract", video, out)
        second = _run_child("decode", video, out)
        size_mb = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6
        store = FrameStore(out)
        stats = store.stats
    decode_s = (first["wall_s"] + second["wall_s"]) / 2
    print(
        f"pure decode: {first['wall_s']:.1f} s, {second['wall_s']:.1f} s "
        f"({first['frames'] / decode_s:.0f} fps), peak RSS {first['peak_rss_mb']:.0f} MB"
    )
    print(
        f"frames+sync: {extract['wall_s']:.1f} s, peak RSS {extract['peak_rss_mb']:.0f} MB, "
        f"{stats.frames_decoded} decoded, {stats.frames_sampled} sampled, "
        f"{stats.gray_frames_stored} gray stored, output {size_mb:.0f} MB"
    )
    decode_cpu_s = (first["cpu_s"] + second["cpu_s"]) / 2
    print(
        f"RATIO frames+sync / decode = {extract['wall_s'] / decode_s:.2f} wall (target <= 1.5), "
        f"{extract['cpu_s'] / decode_cpu_s:.2f} CPU "
        f"({extract['cpu_s']:.0f} / {decode_cpu_s:.0f} s); "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )


def _doppler_like(
    track: Track,
    motion_t_s: np.ndarray,
    heading_rad: np.ndarray,
    speed_mps: np.ndarray,
    offset_s: float,
    seed: int,
) -> Track:
    """Same fixes, with bearing/speed as a phone's GNSS chip reports them (Doppler)."""
    rng = np.random.default_rng(seed + 77)
    t_true = track.t_s - _START_S - offset_s
    heading = np.interp(t_true, motion_t_s, heading_rad)
    speed = np.interp(t_true, motion_t_s, speed_mps)
    bearing = (90.0 - np.degrees(heading) + rng.normal(0, 3.0, t_true.size)) % 360.0
    return Track(
        t_s=track.t_s,
        lat_deg=track.lat_deg,
        lon_deg=track.lon_deg,
        alt_m=track.alt_m,
        speed_mps=np.maximum(speed + rng.normal(0, 0.3, t_true.size), 0.0),
        bearing_deg=bearing,
        accuracy_m=track.accuracy_m,
        source_format="csv",
    )


def bench_accuracy(seeds: int, minutes: float, cache: Path) -> None:
    print(f"== accuracy: {seeds} seeds x {minutes:g} min, 160x90, GPS 1 Hz sigma 4 m GM tau 30 s")
    rng = np.random.default_rng(12345)
    errors: dict[str, list[float]] = {"positions": [], "doppler": []}
    confident: dict[str, list[bool]] = {"positions": [], "doppler": []}
    for seed in range(seeds):
        motion = synthetic_motion(seed, video_s=minutes * 60)
        video = _cached_video(
            cache,
            f"drive90_{minutes:g}min_s{seed}.mp4",
            functools.partial(render_synthetic_video, motion=motion, seed=seed),
        )
        out = cache / f"frames90_{minutes:g}min_s{seed}"
        began = time.perf_counter()
        # Only the motion is needed here: tiny RGB keeps the cache small.
        extract_frames(FramesConfig(rgb_sizes_px=((64, 36),)), video, _START_S, out)
        series = FrameStore(out).motion()
        offset_s = float(rng.uniform(-4.0, 4.0))
        track = synthetic_track(motion, _START_S, offset_s, seed)
        tracks = {
            "positions": track,
            "doppler": _doppler_like(
                track, motion.t_s, motion.heading_rad, motion.speed_mps, offset_s, seed
            ),
        }
        line = f"seed {seed}: injected {offset_s:+.3f} s"
        for name, tr in tracks.items():
            result = estimate_offset(series, tr, SyncConfig())
            err = result.offset_s - offset_s
            errors[name].append(err)
            confident[name].append(result.confident)
            line += (
                f" | {name}: err {err:+.3f} s (std {result.offset_std_s:.3f}) "
                f"r={result.peak_corr:.2f} conf={result.confident}"
            )
        print(line + f" ({time.perf_counter() - began:.1f} s)", flush=True)
    for name, errs in errors.items():
        e = np.abs(np.asarray(errs))
        print(
            f"{name:9s}: within 0.1 s {np.mean(e < 0.1):.0%}, median |err| {np.median(e):.3f} s, "
            f"max {e.max():.3f} s, confident {np.mean(confident[name]):.0%}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=2.0, help="720p drive length")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--sync-minutes", type=float, default=2.0, help="accuracy drive length")
    parser.add_argument(
        "--cache-dir", type=Path, default=Path(tempfile.gettempdir()) / "navloc-bench"
    )
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--skip-accuracy", action="store_true")
    parser.add_argument("--clear-cache", action="store_true")
    parser.add_argument(
        "--child", nargs=3, metavar=("MODE", "VIDEO", "OUT"), help=argparse.SUPPRESS
    )
    args = parser.parse_args()
    if args.child:
        _child(args.child[0], Path(args.child[1]), Path(args.child[2]))
        return
    if args.clear_cache:
        shutil.rmtree(args.cache_dir, ignore_errors=True)
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    if not args.skip_speed:
        bench_speed(args.minutes, args.cache_dir)
    if not args.skip_accuracy and args.seeds > 0:
        bench_accuracy(args.seeds, args.sync_minutes, args.cache_dir)


if __name__ == "__main__":
    main()
