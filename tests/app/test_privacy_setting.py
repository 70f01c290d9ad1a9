"""The fleet's blur_frames setting (issue 19.6): admins read and change it, a change leaves an
audit entry, and the annotate job of a real worker keeps a fleet's frames blurred or raw by it.
"""

from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import select

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import AuditEntry, Fleet
from ml.data.frames import FrameStore
from ml.track import Track, write_track_csv
from tests import tus_helpers as tus
from tests.conftest import FleetKeys, drive_body
from tests.jobs_helpers import api_and_worker, wait_for
from tests.ml.test_privacy import GRAY_FACE, STORED_FACE, face_video, obscured

SETTINGS = "/v1/fleet/settings"
FACE_CAMERA = {"fps": 30, "width_px": 640, "height_px": 360, "hfov_deg": 65, "mount_height_m": 1.3}


@pytest.fixture
def stack(tmp_path: Path, database_factory) -> Iterator[tuple[httpx.Client, FleetKeys, Settings]]:  # type: ignore[no-untyped-def]
    with api_and_worker(tmp_path, database_factory(), "annotate") as (http, keys, settings):
        yield http, keys, settings


def _audit(settings: Settings, fleet_id: str) -> list[AuditEntry]:
    engine = make_engine(settings.resolved_database_url)
    try:
        with session_scope(make_sessionmaker(engine)) as session:
            rows = session.scalars(
                select(AuditEntry)
                .where(AuditEntry.fleet_id == fleet_id, AuditEntry.action == "fleet.blur_frames")
                .order_by(AuditEntry.created_at)
            ).all()
            session.expunge_all()
            return list(rows)
    finally:
        engine.dispose()


def _blur_frames_in_db(settings: Settings, fleet_id: str) -> bool:
    engine = make_engine(settings.resolved_database_url)
    try:
        with session_scope(make_sessionmaker(engine)) as session:
            fleet = session.get(Fleet, fleet_id)
            assert fleet is not None
            return fleet.blur_frames
    finally:
        engine.dispose()


def test_admin_turns_blurring_off_and_on_with_audit_entries(
    stack: tuple[httpx.Client, FleetKeys, Settings],
) -> None:
    http, keys, settings = stack
    admin = keys.headers("admin")
    got = http.get(SETTINGS, headers=admin)
    assert got.status_code == 200, got.text
    assert got.json() == {"fleet_id": keys.id, "fleet_name": keys.name, "blur_frames": True}

    off = http.patch(SETTINGS, json={"blur_frames": False}, headers=admin)
    assert off.status_code == 200, off.text
    assert off.json()["blur_frames"] is False
    assert http.get(SETTINGS, headers=admin).json()["blur_frames"] is False
    assert _blur_frames_in_db(settings, keys.id) is False
    [entry] = _audit(settings, keys.id)
    assert (entry.target_type, entry.target_id, entry.actor_role) == ("fleet", keys.id, "admin")
    assert entry.detail == {"old": True, "new": False}

    # The same value again, or no field at all, changes nothing and records nothing.
    for body in ({"blur_frames": False}, {}):
        same = http.patch(SETTINGS, json=body, headers=admin)
        assert (same.status_code, same.json()["blur_frames"]) == (200, False)
    assert len(_audit(settings, keys.id)) == 1

    on = http.patch(SETTINGS, json={"blur_frames": True}, headers=admin)
    assert on.json()["blur_frames"] is True
    assert [e.detail for e in _audit(settings, keys.id)] == [
        {"old": True, "new": False},
        {"old": False, "new": True},
    ]


@pytest.mark.parametrize(
    "body", [{"blur_frames": "sometimes"}, {"blur_frames": True, "faces": False}, [True]]
)
def test_bad_settings_are_a_422_problem(
    stack: tuple[httpx.Client, FleetKeys, Settings], body: Any
) -> None:
    http, keys, settings = stack
    resp = http.patch(SETTINGS, json=body, headers=keys.headers("admin"))
    assert resp.status_code == 422, resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    assert {"code", "detail", "fix"} <= set(resp.json())
    assert _blur_frames_in_db(settings, keys.id) is True
    assert _audit(settings, keys.id) == []


def _walk_track(start_s: float, duration_s: float) -> bytes:
    """A phone's 1 Hz GPS fixes walking 1.4 m/s east through the video (Helsinki)."""
    t_s = start_s + np.arange(-2.0, duration_s + 3.0, 1.0)
    lon = 24.9384 + (t_s - start_s) * 1.4 / 50_000.0
    nan = np.full(t_s.shape, np.nan)
    lat = np.full(t_s.shape, 60.1699)
    return write_track_csv(Track(t_s, lat, lon, nan, nan, nan, nan, "csv"))


def _annotated_frames(
    http: httpx.Client, keys: FleetKeys, settings: Settings, video: bytes, minute: int
) -> tuple[FrameStore, dict[str, Any]]:
    started = datetime(2026, 6, 1, 8, minute, tzinfo=UTC)
    drive = http.post(
        "/v1/drives",
        json=drive_body(camera=FACE_CAMERA, started_at=started.isoformat()),
        headers=keys.headers(),
    ).json()
    gps = _walk_track(started.timestamp(), 1.0)
    assert tus.upload(http, keys.headers(), drive["id"], "gps", gps, "walk.csv").status_code == 204
    assert (
        tus.upload(http, keys.headers(), drive["id"], "video", video, "face.mp4").status_code == 204
    )

    def done() -> dict[str, Any] | None:
        got: dict[str, Any] = http.get(f"/v1/drives/{drive['id']}", headers=keys.headers()).json()
        return got if got["state"] in ("annotated", "failed") else None

    annotated = wait_for(done, 300, 0.5, "the drive to be annotated")
    assert annotated["state"] == "annotated", annotated["annotation"]
    summary = annotated["annotation"]
    frames_dir = settings.data_dir / "blobs" / "jobs" / summary["job_id"] / "frames"
    return FrameStore(frames_dir), summary


def test_annotate_job_keeps_frames_blurred_or_raw_by_the_fleets_setting(
    stack: tuple[httpx.Client, FleetKeys, Settings], tmp_path: Path
) -> None:
    http, keys, settings = stack
    video = face_video(tmp_path / "face.mp4", n_frames=30).read_bytes()
    blurred, on = _annotated_frames(http, keys, settings, video, 0)
    assert (
        http.patch(SETTINGS, json={"blur_frames": False}, headers=keys.headers("admin")).json()[
            "blur_frames"
        ]
        is False
    )
    raw, off = _annotated_frames(http, keys, settings, video, 10)

    assert len(blurred) == len(raw) >= 3
    for i in range(len(raw)):
        assert obscured(blurred[i][0], raw[i][0], STORED_FACE)
        assert np.array_equal(blurred[i][0][:, :150], raw[i][0][:, :150])
    for j in range(len(raw.gray_t_s)):
        assert obscured(blurred.gray(j), raw.gray(j), GRAY_FACE)
    # The drive's summary says how many boxes were blurred; the raw drive's says none were.
    assert on["privacy"]["blurred"] is True
    assert on["privacy"]["faces"] >= len(blurred)
    assert on["privacy"]["frames_with_boxes"] == on["privacy"]["frames_searched"] == len(blurred)
    assert off["privacy"] == {"blurred": False}
