"""ml.gps.sandbox: GPS parsing in a child process, under a memory cap and a timeout."""

from pathlib import Path

import numpy as np
import pytest

from ml.gps import GpsError, parse_gps, track_from_mp4
from ml.gps.sandbox import ParseLimits, gpmf_track_file, parse_gps_file
from ml.sim.synthetic_video import write_test_video

T0_S = 1_780_000_000


def _csv(path: Path, rows: int) -> Path:
    lines = (f"{T0_S + i},{60 + i * 1e-6:.7f},24.9,{i % 7}.5\n" for i in range(rows))
    path.write_text("t_s,lat,lon,alt_m\n" + "".join(lines))
    return path


def test_child_parse_equals_the_in_process_parse(tmp_path: Path) -> None:
    path = _csv(tmp_path / "walk.csv", 500)
    child = parse_gps_file(path, "csv", ParseLimits())
    here = parse_gps(path.read_bytes(), "csv")
    assert child.source_format == here.source_format == "csv"
    np.testing.assert_array_equal(child.t_s, here.t_s)
    np.testing.assert_allclose(child.lat_deg, here.lat_deg, atol=1e-9)
    np.testing.assert_allclose(child.alt_m, here.alt_m, atol=1e-3)


def test_reader_errors_come_back_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(f"t_s,lat,lon\n{T0_S},1000,24.9\n{T0_S + 1},60,24.9\n")
    with pytest.raises(GpsError) as caught:
        parse_gps_file(path, "csv", ParseLimits())
    with pytest.raises(GpsError) as direct:
        parse_gps(path.read_bytes(), "csv")
    assert (caught.value.code, caught.value.detail, caught.value.fix) == (
        direct.value.code,
        direct.value.detail,
        direct.value.fix,
    )


def test_a_parse_over_the_memory_cap_is_too_complex(tmp_path: Path) -> None:
    # 200k rows take some 300 MB of Python objects; the readers' imports fit in 150 MB.
    path = _csv(tmp_path / "long.csv", 200_000)
    with pytest.raises(GpsError) as caught:
        parse_gps_file(path, "csv", ParseLimits(timeout_s=120, max_memory_mb=150))
    assert caught.value.code == "too_complex"
    assert "150 MB" in caught.value.detail


def test_a_parse_over_the_time_limit_is_too_complex(tmp_path: Path) -> None:
    path = _csv(tmp_path / "walk.csv", 100)
    # Starting Python alone takes longer than a millisecond.
    with pytest.raises(GpsError) as caught:
        parse_gps_file(path, "csv", ParseLimits(timeout_s=0.001))
    assert caught.value.code == "too_complex"


def test_limits_must_be_positive() -> None:
    with pytest.raises(ValueError, match="timeout_s"):
        ParseLimits(timeout_s=0)
    with pytest.raises(ValueError, match="max_memory_mb"):
        ParseLimits(max_memory_mb=-1)


def test_gopro_telemetry_read_in_the_child_equals_the_in_process_read(shared_data: Path) -> None:
    video = shared_data / "gopro_gpmf_walk" / "gopro_hero7_walk.mp4"
    child = gpmf_track_file(video, ParseLimits())
    here = track_from_mp4(video)
    assert child is not None and here is not None
    assert child.source_format == "gpmf"
    np.testing.assert_array_equal(child.t_s, here.t_s)
    np.testing.assert_allclose(child.lon_deg, here.lon_deg, atol=1e-9)


def test_a_video_without_telemetry_has_no_track(tmp_path: Path) -> None:
    video = write_test_video(tmp_path / "plain.mp4", duration_s=0.5)
    assert gpmf_track_file(video, ParseLimits()) is None
