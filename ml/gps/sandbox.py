"""Parse an uploaded GPS file in a short-lived child process, under a timeout and a memory cap.

The readers are pure Python: every row becomes Python floats and a label before `finalize`
turns them into arrays, so memory and time grow with the file, not with the track. In the
server's process a 21 MB CSV of 10^6 identical rows took +370 MiB and ~20 s, 50 MB of NMEA
garbage +305 MiB (issue 19). Like the video probe (ml.video), the parse therefore runs in
``python -m ml.gps.sandbox`` under RLIMIT_AS and a wall-clock timeout; the parent only reads
one JSON line and the track the child wrote in the storage CSV format (ml.track), so the
server's memory stays flat whatever it is sent. A file too big or too slow for the limits is
refused as ``too_complex``. A GoPro video's embedded GPS (GPMF) is read the same way, so
FFmpeg never demuxes an upload in the server's process.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import shutil
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

from ml.gps.base import GpsError
from ml.track import Track, TrackCsvError, read_track_csv, write_track_csv

_STDERR_TAIL_CHARS = 400
_log = logging.getLogger(__name__)
# Below the server's CPU priority, like ml.video's probe: its requests get the CPU first.
CHILD_NICE = ["nice", "-n", "10"] if shutil.which("nice") else []
GPMF = "gpmf"  # the source_format of a GoPro video's own GPS
_FIX_TOO_COMPLEX = (
    "Upload one drive per file: the phone's own GPX, NMEA or CSV log of that drive, not a "
    "merged or padded file."
)


@dataclass(frozen=True)
class ParseLimits:
    timeout_s: float = 60.0
    max_memory_mb: int = 1024

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not value > 0:
                raise ValueError(f"ParseLimits.{name} must be > 0, got {value!r}")


def parse_gps_file(path: str | os.PathLike[str], fmt: str, limits: ParseLimits) -> Track:
    """parse_gps(bytes of `path`, fmt) in a child process. Raises GpsError."""
    track = _run_child(path, fmt, limits)
    if track is None:  # only the gpmf reader finds nothing
        raise AssertionError("parse_gps returned no track")
    return track


def gpmf_track_file(path: str | os.PathLike[str], limits: ParseLimits) -> Track | None:
    """track_from_mp4(path) in a child process: FFmpeg demuxes the upload's telemetry there,
    never in the caller's process (as ml.video's probe does for the frames). Raises GpsError;
    None when the video carries no GPMF GPS."""
    return _run_child(path, GPMF, limits)


def _run_child(path: str | os.PathLike[str], fmt: str, limits: ParseLimits) -> Track | None:
    source = Path(path).resolve(strict=True)
    with tempfile.TemporaryDirectory(prefix="gps-parse-") as tmp:
        out = Path(tmp) / "track.csv"
        command = [
            *CHILD_NICE,
            sys.executable,
            "-m",
            "ml.gps.sandbox",
            "--limits",
            json.dumps(asdict(limits)),
            "--format",
            fmt,
            "--out",
            str(out),
            "--",
            str(source),
        ]
        env = dict(os.environ)
        # glibc reserves address space per malloc arena (one per thread); RLIMIT_AS counts it.
        env["MALLOC_ARENA_MAX"] = "2"
        try:
            completed = subprocess.run(
                command,
                cwd=Path(__file__).resolve().parents[2],  # where `ml` imports from
                env=env,
                stdin=subprocess.DEVNULL,
                capture_output=True,
                timeout=limits.timeout_s,
                check=False,
            )
        except subprocess.TimeoutExpired:
            raise GpsError(
                "too_complex",
                f"parsing the GPS data took longer than {limits.timeout_s:g} s",
                _FIX_TOO_COMPLEX,
            ) from None
        if _raise_for_reply(completed) == 0:
            return None
        try:
            return read_track_csv(out.read_bytes(), fmt)
        except (OSError, TrackCsvError) as exc:
            raise GpsError(
                "parse_failed",
                f"the GPS parser's result is unreadable: {exc}",
                "Export the GPS log again as GPX or CSV and upload that.",
            ) from exc


def _raise_for_reply(completed: subprocess.CompletedProcess[bytes]) -> int:
    """The number of points the child wrote, or the GpsError it reported (or its crash)."""
    lines = completed.stdout.decode("utf-8", "replace").strip().splitlines()
    try:
        reply = json.loads(lines[-1])
    except (IndexError, ValueError):
        reply = None
    if isinstance(reply, dict) and "peak_rss_mib" in reply:
        # The child's own peak: RUSAGE_CHILDREN in the parent mixes in every earlier child.
        _log.debug("GPS parse child peak RSS %.1f MiB", reply["peak_rss_mib"])
    if isinstance(reply, dict) and reply.get("ok") is True:
        return int(reply["points"])
    if isinstance(reply, dict) and {"code", "detail", "fix"} <= set(reply):
        raise GpsError(str(reply["code"]), str(reply["detail"]), str(reply["fix"]))
    code = completed.returncode
    how = f"was killed by signal {-code}" if code < 0 else f"exited with {code}"
    stderr = completed.stderr.decode("utf-8", "replace").strip()[-_STDERR_TAIL_CHARS:]
    raise GpsError(
        "parse_failed",
        f"the GPS parser process {how} without a result" + (f": {stderr}" if stderr else ""),
        "Export the GPS log again as GPX or CSV and upload that.",
    )


# --------------------------------------------------------------------------- the child


def _child_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m ml.gps.sandbox")
    parser.add_argument("--limits", required=True)
    parser.add_argument("--format", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("path")
    args = parser.parse_args(argv)
    limits = ParseLimits(**json.loads(args.limits))
    cap = limits.max_memory_mb * 1024 * 1024
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    # Imported after the cap: the readers' imports (numpy, PyAV) count towards it too.
    from ml.gps.factory import parse_gps
    from ml.gps.gpmf import track_from_mp4

    try:
        path = Path(args.path)
        if args.format == GPMF:
            track = track_from_mp4(path)
        else:
            track = parse_gps(path.read_bytes(), args.format)
        if track is not None:
            Path(args.out).write_bytes(write_track_csv(track))
        reply: dict[str, object] = {"ok": True, "points": 0 if track is None else len(track)}
    except GpsError as exc:
        reply = {"ok": False, "code": exc.code, "detail": exc.detail, "fix": exc.fix}
    except (MemoryError, RecursionError):
        reply = {
            "ok": False,
            "code": "too_complex",
            "detail": f"parsing the GPS file needs more than {limits.max_memory_mb} MB",
            "fix": _FIX_TOO_COMPLEX,
        }
    reply["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(reply), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(_child_main(sys.argv[1:]))
