"""Areas and maps end to end: GPS uploaded by tus, map.build on a real worker, the map API.

The drives are a synthetic square block with an arm out of each corner, driven both ways round
at 1 Hz with 2 m GPS noise; two drives also carry a slow GPS error (a constant offset of
5 m). Annotation needs video and is tested on its own (test_annotate_job.py); here each drive's
GPS is uploaded for real, labelled by ml.annotate.annotate_track (what annotate.drive runs on
the track) and stored as a finished annotation job's artifacts, and the drive is then marked
annotated, which is all map.build reads.
"""

import hashlib
import io
import itertools
import json
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.drives import latest_annotation
from app.models import Drive, DriveAnnotation, DriveState, Job, JobArtifact, JobStatus, MapVersion
from app.storage import storage_from_settings
from ml.annotate import annotate_track
from ml.drive_annotation import LABELS, REPORT
from ml.geo import LocalFrame
from ml.track import Track, write_track_csv
from tests import tus_helpers as tus
from tests.conftest import FleetKeys, drive_body
from tests.jobs_helpers import api_and_worker, wait_for

ORIGIN = (60.17, 24.94)
BOUNDS = {"min_lat": 60.16, "min_lon": 24.92, "max_lat": 60.18, "max_lon": 24.96}
SIDE_M, ARM_M, LANE_M = 300.0, 150.0, 1.5
CORNERS = {"A": (0.0, 0.0), "B": (SIDE_M, 0.0), "C": (SIDE_M, SIDE_M), "D": (0.0, SIDE_M)}
ARMS = {  # one arm out of each corner, continuing a side of the square
    "A": (-ARM_M, 0.0),
    "B": (SIDE_M, -ARM_M),
    "C": (SIDE_M + ARM_M, SIDE_M),
    "D": (0.0, SIDE_M + ARM_M),
}
# In on an arm, round the block 1.25 times, out on another arm: each side >= 3 times each way.
ROUTES = [
    ["a", "A", "B", "C", "D", "A", "B", "b"],
    ["b", "B", "C", "D", "A", "B", "C", "c"],
    ["d", "D", "A", "B", "C", "D", "A", "a"],
    ["a", "A", "D", "C", "B", "A", "D", "d"],
    ["c", "C", "B", "A", "D", "C", "B", "b"],
    ["b", "B", "A", "D", "C", "B", "A", "a"],
]


def _point(name: str) -> np.ndarray:
    return np.array(CORNERS[name] if name.isupper() else ARMS[name.upper()], dtype=float)


# Drive index -> its slow GPS error (east, north), metres: the map build should take it off.
BIASED = {1: (4.0, -3.0), 8: (-3.0, 4.0)}
LABEL_HZ = 2.0


def true_xy(route: list[str]) -> np.ndarray:
    """1 Hz positions at 10 m/s along the route's right lane."""
    legs = []
    for a, b in itertools.pairwise([_point(n) for n in route]):
        d = (b - a) / np.linalg.norm(b - a)
        right = LANE_M * np.array([d[1], -d[0]])
        steps = np.arange(0.0, np.linalg.norm(b - a), 10.0)[:, None]
        legs.append(a + right + steps * d)
    return np.concatenate(legs)


def gps_track(
    route: list[str], seed: int, start_s: float, bias_m: tuple[float, float] = (0.0, 0.0)
) -> Track:
    """Fixes at true_xy with 2 m Gaussian noise plus bias_m."""
    xy = true_xy(route)
    xy = xy + np.random.default_rng(seed).normal(0.0, 2.0, xy.shape) + np.asarray(bias_m)
    lat, lon = LocalFrame(*ORIGIN).to_wgs84(xy[:, 0], xy[:, 1])
    n = len(xy)
    nan = np.full(n, np.nan)
    return Track(start_s + np.arange(n, dtype=float), lat, lon, nan, nan, nan, nan, "csv")


@pytest.fixture
def stack(tmp_path: Path, database_factory) -> Iterator[tuple[httpx.Client, FleetKeys, Settings]]:  # type: ignore[no-untyped-def]
    with api_and_worker(tmp_path, database_factory(), "maps") as (http, keys, settings):
        yield http, keys, settings


def _store_labels(session: Session, settings: Settings, drive: Drive, track: Track) -> str:
    """The track's real labels and report as a succeeded annotate.drive job's artifacts."""
    t = np.arange(track.t_s[0], track.t_s[-1], 1.0 / LABEL_HZ)
    labels, report = annotate_track(track, t)
    job = Job(kind="annotate.drive", fleet_id=drive.fleet_id, status=JobStatus.succeeded.value)
    job.payload = {"drive_id": drive.id}
    session.add(job)
    session.flush()
    buf = io.BytesIO()
    arrays: dict[str, Any] = labels
    np.savez_compressed(buf, **arrays)
    storage = storage_from_settings(settings)
    shas = {}
    for name, data in ((LABELS, buf.getvalue()), (REPORT, json.dumps(report).encode())):
        key = f"jobs/{job.id}/{name}"
        storage.put_bytes(key, data)
        shas[name] = sha = hashlib.sha256(data).hexdigest()
        session.add(
            JobArtifact(job_id=job.id, name=name, storage_key=key, sha256=sha, size_bytes=len(data))
        )
    # The row annotate.drive writes: what the map build and the labels routes read. No frames
    # here (the map build does not read them); the keys name where they would be.
    latest = latest_annotation(session, drive.id)
    session.add(
        DriveAnnotation(
            drive_id=drive.id,
            version=latest.version + 1 if latest else 1,
            job_id=job.id,
            frames_key=f"jobs/{job.id}/frames",
            labels_key=f"jobs/{job.id}/{LABELS}",
            labels_sha256=shas[LABELS],
            report_key=f"jobs/{job.id}/{REPORT}",
            frame_count=len(labels["t_s"]),
            sample_fps=LABEL_HZ,
            sizes={"rgb_px": [[320, 180]], "gray_px": [160, 90]},
            input_key=shas[LABELS],
        )
    )
    return job.id


def _mark_annotated(settings: Settings, drive_id: str, track: Track) -> None:
    engine = make_engine(settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        drive = session.get(Drive, drive_id)
        assert drive is not None and drive.track_sha256 is not None
        drive.state = DriveState.annotated.value
        drive.annotation = {
            "job_id": _store_labels(session, settings, drive, track),
            "bounds": {
                "min_lat": float(track.lat_deg.min()),
                "min_lon": float(track.lon_deg.min()),
                "max_lat": float(track.lat_deg.max()),
                "max_lon": float(track.lon_deg.max()),
            },
        }
    engine.dispose()


def _upload_one(
    http: httpx.Client,
    keys: FleetKeys,
    settings: Settings,
    i: int,
    route: list[str],
    started: datetime,
    bias_m: tuple[float, float] = (0.0, 0.0),
) -> str:
    """Drive i of the route uploaded by tus and marked annotated; its id."""
    drive = http.post(
        "/v1/drives", json=drive_body(started_at=started.isoformat()), headers=keys.headers()
    ).json()
    track = gps_track(route, i, started.timestamp(), bias_m)
    resp = tus.upload(http, keys.headers(), drive["id"], "gps", write_track_csv(track), f"d{i}.csv")
    assert resp.status_code == 204, resp.text
    _mark_annotated(settings, drive["id"], track)
    return str(drive["id"])


def upload_drives(http: httpx.Client, keys: FleetKeys, settings: Settings) -> list[str]:
    return [  # twice, fresh noise: >= 5 passes per fork
        _upload_one(
            http,
            keys,
            settings,
            i,
            route,
            datetime(2026, 5, 1, 8, i, tzinfo=UTC),
            BIASED.get(i, (0.0, 0.0)),
        )
        for i, route in enumerate(ROUTES * 2)
    ]


def _upload_more(http: httpx.Client, keys: FleetKeys, settings: Settings, n: int) -> list[str]:
    """n more annotated drives of the routes, with noise of their own."""
    return [
        _upload_one(
            http,
            keys,
            settings,
            len(ROUTES) * 2 + k,
            ROUTES[k % len(ROUTES)],
            datetime(2026, 5, 2, 8, k, tzinfo=UTC),
        )
        for k in range(n)
    ]


def _build(http: httpx.Client, keys: FleetKeys, area_id: str) -> dict[str, Any]:
    resp = http.post(f"/v1/areas/{area_id}/maps", headers=keys.headers("admin"))
    assert resp.status_code == 202, resp.text
    job_id = resp.json()["id"]

    def finished() -> dict[str, Any] | None:
        job: dict[str, Any] = http.get(f"/v1/jobs/{job_id}", headers=keys.headers("admin")).json()
        return job if job["status"] in ("succeeded", "failed", "dead") else None

    try:
        return wait_for(finished, 120, 0.3, "map.build to finish")
    except TimeoutError:
        job = http.get(f"/v1/jobs/{job_id}", headers=keys.headers("admin")).json()
        raise AssertionError(f"map.build did not finish: {job}") from None


def _near(lat: float, lon: float, xy_m: tuple[float, float], tol_m: float) -> bool:
    x, y = LocalFrame(*ORIGIN).to_local(lat, lon)
    return float(np.hypot(float(x) - xy_m[0], float(y) - xy_m[1])) <= tol_m


def test_map_from_proposed_nodes_then_admin_nodes(
    stack: tuple[httpx.Client, FleetKeys, Settings],
) -> None:
    http, keys, settings = stack
    admin, driver = keys.headers("admin"), keys.headers("driver")
    area = http.post("/v1/areas", json={"name": "block", "bounds": BOUNDS}, headers=admin)
    assert area.status_code == 201, area.text
    area_id = area.json()["id"]
    assert area.json()["active_map_version"] is None
    drive_ids = upload_drives(http, keys, settings)

    job = _build(http, keys, area_id)
    assert job["status"] == "succeeded", job["error"]
    assert job["progress"] == 1.0 and job["result"]["version"] == 1

    # Every corner of the block is proposed, within 10 m, and the arms' far ends, where the
    # traces stop; nothing on the straight sides.
    proposals = http.get(f"/v1/areas/{area_id}/node-proposals", headers=admin).json()
    for corner in CORNERS.values():
        assert any(_near(p["lat"], p["lon"], corner, 10.0) for p in proposals), proposals
    places = [*CORNERS.values(), *ARMS.values()]
    for p in proposals:
        assert any(_near(p["lat"], p["lon"], c, 25.0) for c in places), p

    [version] = http.get(f"/v1/areas/{area_id}/maps", headers=driver).json()
    assert (version["version"], version["active"], version["node_source"]) == (1, True, "proposed")
    assert sorted(version["drive_ids"]) == sorted(drive_ids)
    assert version["files"] == [
        # What the next build updates this version from (ml.roadmap.update).
        "build/result.json",
        "build/state/fits.json",
        "build/state/state.json",
        "build/state/state.npz",
        "corrections.npz",
        *sorted(f"labels-{d}.npz" for d in drive_ids),
        "map.geojson",
        "map.json",
        "map.png",
    ]
    assert version["stats"].get("incremental") is None  # the area's first map
    refined = version["stats"]["refined_labels"]
    assert refined["drives"] == len(drive_ids)
    assert refined["frames_refined"] >= 0.9 * refined["frames"] > 0
    _assert_labels_refined(http, driver, area_id, drive_ids)
    _assert_drive_labels(http, keys, drive_ids[0], (area_id, 1))
    assert version["stats"]["join_max_gap_m"] <= 0.05
    base = f"/v1/areas/{area_id}/maps/1"
    doc = http.get(f"{base}/map.json", headers=driver)
    assert doc.status_code == 200 and doc.headers["content-type"] == "application/json"
    segments = doc.json()["segments"]
    assert len(segments) >= 8  # four sides, both ways
    geojson = http.get(f"{base}/map.geojson", headers=driver).json()
    assert geojson["type"] == "FeatureCollection" and geojson["features"]
    png = http.get(f"{base}/map.png", headers=driver)
    assert png.content[:4] == b"\x89PNG"
    tus.assert_problem(
        http.get(f"{base}/map.pdf", headers=driver), 404, "map_file_not_found", "name"
    )

    # Route from the middle of side AB, heading east, to the node at C: one left turn at B.
    node_c = next(p["node_id"] for p in proposals if _near(p["lat"], p["lon"], CORNERS["C"], 10))
    lat, lon = LocalFrame(*ORIGIN).to_wgs84(150.0, -LANE_M)
    route = http.get(
        f"/v1/areas/{area_id}/route",
        params={"from": f"{float(lat)},{float(lon)}", "heading": 90, "to": node_c},
        headers=driver,
    )
    assert route.status_code == 200, route.text
    body = route.json()
    assert [i["maneuver"] for i in body["instructions"]] == ["left"]
    assert 130 <= body["instructions"][0]["dist_m"] <= 160
    assert 400 <= body["length_m"] <= 470
    assert body["geometry"]["type"] == "LineString"
    # Heading west on the same spot is the other lane: right at A, right at D, to C.
    west = http.get(
        f"/v1/areas/{area_id}/route",
        params={"from": f"{float(lat)},{float(lon)}", "heading": 270, "to": node_c},
        headers=driver,
    ).json()
    assert [i["maneuver"] for i in west["instructions"]] == ["right", "right"]

    plan = http.post(
        f"/v1/areas/{area_id}/collection-plan",
        json={"budget_m": 5000, "simulations": 20, "drives": 2},
        headers=admin,
    )
    assert plan.status_code == 200, plan.text
    plan_body = plan.json()
    assert len(plan_body["drives"]) == 2 and 5000 <= plan_body["length_m"] <= 7000
    assert plan_body["coverage"]
    assert any(c["mapped_traversals"] >= 3 for c in plan_body["coverage"])

    # Same drives, same nodes: the rebuild is a no-op, no new version.
    again = _build(http, keys, area_id)
    assert again["status"] == "succeeded" and again["result"] == {"version": 1, "unchanged": True}

    # Two more drives: the next version updates the first from their passes alone.
    more = _upload_more(http, keys, settings, 2)
    second = _build(http, keys, area_id)
    assert second["status"] == "succeeded", second["error"]
    v2 = http.get(f"/v1/areas/{area_id}/maps", headers=driver).json()[-1]
    assert v2["version"] == 2 and sorted(v2["drive_ids"]) == sorted(drive_ids + more)
    assert v2["stats"]["incremental"]["new_drives"] == 2
    assert v2["stats"]["incremental"]["pieces_rebucketed"] >= 0
    assert v2["stats"]["refined_labels"]["kept_from_previous"] == len(drive_ids)
    assert (
        len(http.get(f"/v1/areas/{area_id}/maps/2/map.json", headers=driver).json()["segments"])
        >= 8
    )
    _assert_drive_labels(http, keys, more[0], (area_id, 2))

    # The admin accepts the proposals: ids stay, and the next build uses them.
    accepted = http.post(
        f"/v1/areas/{area_id}/node-proposals/accept", json={"node_ids": None}, headers=admin
    ).json()
    assert {n["node_id"] for n in accepted} == {p["node_id"] for p in proposals}
    edited = [
        {"node_id": n["node_id"], "lat": n["lat"], "lon": n["lon"], "radius_m": 15.0}
        for n in accepted
    ]
    put = http.put(f"/v1/areas/{area_id}/nodes", json={"nodes": edited}, headers=admin)
    assert put.status_code == 200 and {n["radius_m"] for n in put.json()} == {15.0}
    third = _build(http, keys, area_id)
    assert third["status"] == "succeeded", third["error"]
    versions = http.get(f"/v1/areas/{area_id}/maps", headers=driver).json()
    assert [(v["version"], v["active"], v["node_source"]) for v in versions] == [
        (1, False, "proposed"),
        (2, False, "proposed"),
        (3, True, "accepted"),
    ]
    assert versions[-1]["stats"].get("incremental") is None  # other nodes: from scratch
    doc2 = http.get(f"/v1/areas/{area_id}/maps/3/map.json", headers=driver).json()
    # The accepted nodes, and the build's waypoints along the block's 300 m sides.
    ids2 = {n["id"] for n in doc2["nodes"]}
    assert {i for i in ids2 if not i.startswith("w")} == {n["node_id"] for n in accepted}
    assert ids2 - {n["node_id"] for n in accepted}
    _assert_drive_labels(http, keys, drive_ids[1], (area_id, 3))

    # Back to version 1, by hand: one active version at a time.
    back = http.post(f"/v1/areas/{area_id}/maps/1/activate", headers=admin)
    assert back.status_code == 200 and back.json()["active"] is True
    engine = make_engine(settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        actives = session.query(MapVersion).filter(MapVersion.active.is_(True)).all()
        assert [(v.area_id, v.version) for v in actives] == [(area_id, 1)]
    engine.dispose()
    _assert_drive_labels(http, keys, drive_ids[1], (area_id, 1))

    # Re-annotated (other labels): the active version's refined labels are stale, so the
    # drive's labels are its new GPS-only ones until a build refines those.
    started = datetime(2026, 5, 1, 8, 1, tzinfo=UTC).timestamp()
    _mark_annotated(settings, drive_ids[1], gps_track(ROUTES[1], 101, started))
    _assert_drive_labels(http, keys, drive_ids[1], None)
    fourth = _build(http, keys, area_id)
    assert fourth["status"] == "succeeded" and fourth["result"]["version"] == 4
    _assert_drive_labels(http, keys, drive_ids[1], (area_id, 4))


def _assert_drive_labels(
    http: httpx.Client, keys: FleetKeys, drive_id: str, refined_by: tuple[str, int] | None
) -> None:
    """GET /v1/drives/{id}/labels serves the active version's refined labels of the drive
    (refined_by: area, version) or, with none, the annotation's own; both stay reachable."""
    device = keys.headers()
    found = http.get(f"/v1/drives/{drive_id}/annotation", headers=device)
    assert found.status_code == 200, found.text
    body = found.json()
    assert [f["name"] for f in body["files"]] == [LABELS, REPORT]
    own = http.get(f"/v1/drives/{drive_id}/annotation/{LABELS}", headers=device)
    assert own.status_code == 200
    assert hashlib.sha256(own.content).hexdigest() == body["files"][0]["sha256"]
    report = http.get(f"/v1/drives/{drive_id}/annotation/{REPORT}", headers=device)
    assert report.headers["content-type"] == "application/json" and "local_frame" in report.json()
    tus.assert_problem(
        http.get(f"/v1/drives/{drive_id}/annotation/nope.npz", headers=device),
        404,
        "annotation_file_not_found",
        "name",
    )
    served = http.get(f"/v1/drives/{drive_id}/labels", headers=device)
    assert served.status_code == 200
    gps = http.get(f"/v1/drives/{drive_id}/labels", params={"source": "gps"}, headers=device)
    assert gps.headers["navloc-labels-source"] == "gps" and gps.content == own.content
    if refined_by is None:
        assert body["labels_source"] == "gps" and body["refined_labels"] == []
        assert served.headers["navloc-labels-source"] == "gps"
        assert served.content == own.content
        return
    area_id, version = refined_by
    assert body["labels_source"] == "map"
    [refined] = body["refined_labels"]
    assert (refined["area_id"], refined["version"]) == refined_by
    assert refined["frames_refined"] > 0
    assert served.headers["navloc-labels-source"] == f"map; area={area_id}; version={version}"
    assert served.content == http.get(refined["url"], headers=keys.headers("driver")).content
    assert served.content != own.content
    with np.load(io.BytesIO(served.content)) as npz:
        assert int(npz["map_refined"].sum()) == refined["frames_refined"]


def _labels_rms_m(labels: dict[str, np.ndarray], route: list[str]) -> float:
    """RMS distance of the labelled positions to the true ones (at the label times)."""
    truth = true_xy(route)
    ok = labels["state_valid"]
    t = labels["t_s"][ok] - labels["t_s"][0]  # the track starts at its first fix
    x, y = LocalFrame(*ORIGIN).to_local(labels["lat_deg"][ok], labels["lon_deg"][ok])
    tx = np.interp(t, np.arange(len(truth)), truth[:, 0])
    ty = np.interp(t, np.arange(len(truth)), truth[:, 1])
    return float(np.sqrt(np.mean((x - tx) ** 2 + (y - ty) ** 2)))


def _assert_labels_refined(
    http: httpx.Client, headers: dict[str, str], area_id: str, drive_ids: list[str]
) -> None:
    """The biased drives' refined labels lose much of their offset (measured: 5.2 -> 3.4 m and
    6.4 -> 5.1 m RMS) and the fleet's labels as a whole are no worse; futures stay as the GPS
    gave them. The unbiased drives that share the arms with the biased ones take some of their
    offset (up to +1.2 m): two of four passes there are off by 5 m, so the consensus is too."""
    corrections = http.get(f"/v1/areas/{area_id}/maps/1/corrections.npz", headers=headers)
    assert corrections.status_code == 200
    with np.load(io.BytesIO(corrections.content)) as npz:
        assert {f"{d}/err_m" for d in drive_ids} <= set(npz.files)
    sq_before, sq_after = [], []
    for i, (drive_id, route) in enumerate(zip(drive_ids, ROUTES * 2, strict=True)):
        resp = http.get(f"/v1/areas/{area_id}/maps/1/labels-{drive_id}.npz", headers=headers)
        assert resp.status_code == 200
        with np.load(io.BytesIO(resp.content)) as npz:
            refined = {k: npz[k] for k in npz.files}
        track = gps_track(route, i, refined["t_s"][0], BIASED.get(i, (0.0, 0.0)))
        labels, _ = annotate_track(track, refined["t_s"])
        before, after = _labels_rms_m(labels, route), _labels_rms_m(refined, route)
        if i in BIASED:
            assert before >= 4.0 and after <= 0.85 * before, (i, before, after)
        sq_before.append(before**2)
        sq_after.append(after**2)
        both = labels["future_valid"]
        np.testing.assert_array_equal(refined["future_xy_m"][both], labels["future_xy_m"][both])
    assert np.mean(sq_after) <= np.mean(sq_before), (sq_before, sq_after)


def test_map_api_refuses_bad_input(stack: tuple[httpx.Client, FleetKeys, Settings]) -> None:
    http, keys, settings = stack
    admin, driver = keys.headers("admin"), keys.headers("driver")
    bad = {**BOUNDS, "min_lat": 60.2}
    tus.assert_problem(
        http.post("/v1/areas", json={"name": "x", "bounds": bad}, headers=admin),
        422,
        "invalid_request",
        "body.bounds",
    )
    area_id = http.post("/v1/areas", json={"name": "a", "bounds": BOUNDS}, headers=admin).json()[
        "id"
    ]
    tus.assert_problem(
        http.post("/v1/areas", json={"name": "a", "bounds": BOUNDS}, headers=admin),
        409,
        "area_exists",
        "name",
    )
    drive = http.post("/v1/drives", json=drive_body(), headers=keys.headers()).json()
    for path in ("annotation", "labels", "annotation/labels.npz"):
        tus.assert_problem(
            http.get(f"/v1/drives/{drive['id']}/{path}", headers=keys.headers()),
            409,
            "drive_not_annotated",
            "drive_id",
        )
    tus.assert_problem(
        http.get(f"/v1/drives/{drive['id']}/labels?source=best-ish", headers=keys.headers()),
        422,
        "invalid_request",
        "query.source",
    )
    route = f"/v1/areas/{area_id}/route"
    query = {"from": "60.17,24.94", "heading": 0, "to": "n1"}
    tus.assert_problem(
        http.get(route, params=query, headers=driver), 409, "no_active_map", "area_id"
    )
    tus.assert_problem(
        http.get(route, params={**query, "from": "north"}, headers=driver),
        400,
        "invalid_position",
        "from",
    )
    far = {"lat": 10.0, "lon": 10.0, "radius_m": 10}
    tus.assert_problem(
        http.put(f"/v1/areas/{area_id}/nodes", json={"nodes": [far]}, headers=admin),
        400,
        "node_outside_area",
        "nodes[0]",
    )
    twice = {"node_id": "x", "lat": 60.17, "lon": 24.94, "radius_m": 10}
    tus.assert_problem(
        http.put(f"/v1/areas/{area_id}/nodes", json={"nodes": [twice, twice]}, headers=admin),
        400,
        "duplicate_node_id",
        "nodes[1].node_id",
    )
    assert http.get(f"/v1/areas/{area_id}/nodes", headers=driver).json() == []
    # A valid edit is stored; new nodes get fresh ids; an empty list clears them.
    one = {"lat": 60.17, "lon": 24.94, "radius_m": 12}
    assert http.put(f"/v1/areas/{area_id}/nodes", json={"nodes": [one]}, headers=admin).is_success
    [stored] = http.get(f"/v1/areas/{area_id}/nodes", headers=driver).json()
    assert (stored["node_id"], stored["radius_m"], stored["source"]) == ("n1", 12.0, "admin")
    assert http.put(f"/v1/areas/{area_id}/nodes", json={"nodes": []}, headers=admin).is_success
    assert http.get(f"/v1/areas/{area_id}/nodes", headers=driver).json() == []
    tus.assert_problem(
        http.post(
            f"/v1/areas/{area_id}/node-proposals/accept", json={"node_ids": ["p9"]}, headers=admin
        ),
        404,
        "proposal_not_found",
        "node_ids[0]",
    )
    # No annotated drive in the area: the build fails with a reason, nothing is created.
    job = _build(http, keys, area_id)
    assert job["status"] == "failed" and "no annotated drive" in job["error"]
    assert http.get(f"/v1/areas/{area_id}/maps", headers=driver).json() == []
    tus.assert_problem(
        http.get(f"/v1/areas/{area_id}/maps/1", headers=driver),
        404,
        "map_version_not_found",
        "version",
    )

    # With a map: an unknown node and a pose off the map are 404 and 422.
    upload_drives(http, keys, settings)
    assert _build(http, keys, area_id)["status"] == "succeeded"
    tus.assert_problem(
        http.get(route, params={**query, "to": "nope"}, headers=driver), 404, "node_not_found", "to"
    )
    node = http.get(f"/v1/areas/{area_id}/node-proposals", headers=admin).json()[0]["node_id"]
    lat, lon = LocalFrame(*ORIGIN).to_wgs84(150.0, 150.0)  # inside the block, no road
    off = {"from": f"{float(lat)},{float(lon)}", "heading": 0, "to": node}
    tus.assert_problem(http.get(route, params=off, headers=driver), 422, "no_route", "from")
