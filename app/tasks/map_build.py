"""`map.build`: a new immutable map version from every annotated drive of an area (issue 6)."""

import dataclasses
import hashlib
import io
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import areas
from app.db import session_scope
from app.jobkinds import MAP_BUILD
from app.jobs import JobContext, JobFailed, job_handler
from app.models import Area, Blob, Drive, DriveState, JobArtifact, MapVersion, NodeStatus
from app.runtime import MAP_CORRECTIONS, MAP_DOCUMENT, MAP_GEOJSON, MAP_PNG, refined_labels_name
from app.tasks.common import NPZ_MEDIA_TYPE, version_file
from ml.drive_annotation import LABELS, REPORT
from ml.geo import LocalFrame
from ml.roadmap.align import build_map_aligned, join_stats
from ml.roadmap.export import centreline_geojson
from ml.roadmap.fit import MapBuildConfig
from ml.roadmap.graph import Intersection, NodeIndex
from ml.roadmap.mapjson import map_json_bytes, road_map_to_json
from ml.roadmap.plots import map_over_traces_png
from ml.roadmap.proposals import ProposalConfig, match_node_ids, propose_nodes
from ml.roadmap.refine import (
    DriveCorrection,
    clip_passes,
    corrections_npz,
    drive_corrections,
    refine_labels,
    sampled_passes,
)
from ml.track import read_track_csv

MAP_SAMPLE_DT_S = 0.1  # smoothed tracks sampled densely: ~1 m apart at town speeds


@dataclass(frozen=True)
class _AreaDrive:
    drive_id: str
    track_sha256: str
    track_key: str
    track_source: str
    labels_key: str | None  # the annotation's labels.npz and report.json, when stored
    report_key: str | None
    labels_sha256: str  # "" without labels: refined labels depend on them too


@dataclass(frozen=True)
class _AreaInputs:
    frame: LocalFrame
    box_m: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max in the frame
    drives: list[_AreaDrive]
    accepted: list[Intersection]
    known: list[Intersection]  # every node id the area has had a place for
    latest: tuple[int, str] | None  # latest version number and its input hash


def _area_inputs(ctx: JobContext, area_id: str) -> _AreaInputs:
    with session_scope(ctx.factory) as session:
        area = session.get(Area, area_id)
        if area is None or area.fleet_id != ctx.fleet_id:
            raise JobFailed(f"area {area_id} does not exist (deleted?)")
        frame = areas.area_frame(area)
        x, y = frame.to_local(
            [area.min_lat, area.min_lat, area.max_lat, area.max_lat],
            [area.min_lon, area.max_lon, area.min_lon, area.max_lon],
        )
        annotated = session.scalars(
            select(Drive)
            .where(Drive.fleet_id == ctx.fleet_id, Drive.state == DriveState.annotated.value)
            .order_by(Drive.id)
        ).all()
        inside = []
        for drive in annotated:
            blob = session.get(Blob, drive.track_sha256) if drive.track_sha256 else None
            if blob is not None and areas.overlaps(area, (drive.annotation or {}).get("bounds")):
                inside.append((drive, blob))
        drives = _area_drives(session, inside)
        latest = session.scalars(
            select(MapVersion)
            .where(MapVersion.area_id == area_id)
            .order_by(MapVersion.version.desc())
            .limit(1)
        ).first()
        accepted = areas.intersections(area, NodeStatus.accepted)
        return _AreaInputs(
            frame=frame,
            box_m=(float(x.min()), float(y.min()), float(x.max()), float(y.max())),
            drives=drives,
            accepted=accepted,
            known=accepted + areas.intersections(area, NodeStatus.proposed),
            latest=(latest.version, latest.input_sha256) if latest else None,
        )


def _area_drives(session: Session, drives: list[tuple[Drive, Blob]]) -> list[_AreaDrive]:
    """Each drive with its track and, when both are stored, its annotation's labels and
    report (one query for all the drives' artifacts)."""
    job_ids = [str((d.annotation or {}).get("job_id") or "") for d, _ in drives]
    stored = {
        (a.job_id, a.name): a
        for a in session.scalars(
            select(JobArtifact).where(
                JobArtifact.job_id.in_([j for j in job_ids if j]),
                JobArtifact.name.in_((LABELS, REPORT)),
            )
        )
    }
    out = []
    for (drive, track), job_id in zip(drives, job_ids, strict=True):
        labels, report = stored.get((job_id, LABELS)), stored.get((job_id, REPORT))
        if labels is None or report is None:
            labels = report = None
        out.append(
            _AreaDrive(
                drive_id=drive.id,
                track_sha256=track.sha256,
                track_key=track.storage_key,
                track_source=drive.track_source or "csv",
                labels_key=labels.storage_key if labels else None,
                report_key=report.storage_key if report else None,
                labels_sha256=labels.sha256 if labels else "",
            )
        )
    return out


@dataclass(frozen=True)
class _AreaTracks:
    """The drives' smoothed passes inside the area, one piece per run inside its box."""

    owners: list[str]  # drive id of each piece
    times_s: list[np.ndarray]  # GPS-clock times (K,)
    xy_m: list[np.ndarray]  # area frame (K, 2)


def _area_tracks(ctx: JobContext, inputs: _AreaInputs) -> _AreaTracks:
    out = _AreaTracks([], [], [])
    for i, drive in enumerate(inputs.drives):
        ctx.check_cancelled()
        track = read_track_csv(ctx.storage.get_bytes(drive.track_key), drive.track_source)
        passes = sampled_passes(track, inputs.frame, MAP_SAMPLE_DT_S)
        for t, xy in clip_passes(passes, inputs.box_m):
            out.owners.append(drive.drive_id)
            out.times_s.append(t)
            out.xy_m.append(xy)
        ctx.progress(0.05 + 0.35 * (i + 1) / len(inputs.drives), f"smoothed drive {i + 1}")
    return out


def _input_hash(inputs: _AreaInputs, build: MapBuildConfig, proposal: ProposalConfig) -> str:
    digest = hashlib.sha256()
    digest.update(repr((build, proposal, inputs.frame.to_dict())).encode())
    for drive in inputs.drives:
        digest.update(f"{drive.track_sha256}:{drive.labels_sha256}".encode())
    for node in sorted(inputs.accepted, key=lambda n: n.node_id):
        digest.update(repr(node).encode())
    return digest.hexdigest()


def _proposed_nodes(
    ctx: JobContext, area_id: str, inputs: _AreaInputs, tracks: list[np.ndarray]
) -> list[Intersection]:
    """Propose, keep the ids of nodes already known near each proposal, store the rest new."""
    proposed = match_node_ids(inputs.known, propose_nodes(tracks, ProposalConfig()))
    known_ids = {n.node_id for n in inputs.known}
    with session_scope(ctx.factory) as session:
        area = session.get(Area, area_id)
        assert area is not None
        named = [
            n
            if n.node_id in known_ids
            else dataclasses.replace(n, node_id=areas.take_node_id(area))
            for n in proposed
        ]
        areas.store_proposals(session, area, named)
    return named


@job_handler(MAP_BUILD)
def build_map_job(ctx: JobContext) -> dict[str, Any]:
    """A new immutable map version from every annotated drive of an area (issue 6)."""
    area_id = str(ctx.payload["area_id"])
    build, proposal = MapBuildConfig(), ProposalConfig()
    inputs = _area_inputs(ctx, area_id)
    if not inputs.drives:
        raise JobFailed(f"area {area_id} has no annotated drive inside its bounds yet")
    input_sha = _input_hash(inputs, build, proposal)
    if inputs.latest is not None and inputs.latest[1] == input_sha:
        return {"version": inputs.latest[0], "unchanged": True}
    passes = _area_tracks(ctx, inputs)
    tracks = passes.xy_m
    ctx.progress(0.4, "proposing nodes")
    proposed = _proposed_nodes(ctx, area_id, inputs, tracks)
    nodes, node_source = (
        (inputs.accepted, "accepted") if inputs.accepted else (proposed, "proposed")
    )
    if not nodes:
        raise JobFailed(f"area {area_id}: no nodes given and none found in the tracks")
    ctx.check_cancelled()
    ctx.progress(0.5, f"fitting segments between {len(nodes)} nodes")
    road_map, aligned = build_map_aligned(tracks, NodeIndex.build(nodes), build)
    if not road_map.segments:
        raise JobFailed(f"area {area_id}: no road between two nodes was driven")
    joins = join_stats(road_map.segments)
    stats: dict[str, Any] = {
        "drives": len(inputs.drives),
        "track_km": round(
            sum(float(np.sum(np.linalg.norm(np.diff(t, axis=0), axis=1))) for t in tracks) / 1000.0,
            3,
        ),
        "nodes": len(road_map.nodes.nodes),
        "proposed_nodes": len(proposed),
        "roads": len(road_map.roads()),
        "turns": len(road_map.turns()),
        "road_km": round(sum(road_map.segments[r].length_m for r in road_map.roads()) / 1000, 3),
        "join_max_gap_m": joins.max_gap_m,
        "join_max_kink_deg": joins.max_kink_deg,
    }
    ctx.progress(0.8, "writing the map documents")
    doc = road_map_to_json(road_map, inputs.frame, {"area_id": area_id, "stats": stats})
    files = {}
    for name, data, media_type in (
        (MAP_DOCUMENT, map_json_bytes(doc), "application/json"),
        (
            MAP_GEOJSON,
            json.dumps(centreline_geojson(road_map, inputs.frame, nodes), sort_keys=True).encode(),
            "application/geo+json",
        ),
        (MAP_PNG, map_over_traces_png(road_map, tracks), "image/png"),
    ):
        files[name] = version_file(ctx, name, data, media_type)
    ctx.progress(0.9, "refining the drives' labels against the map")
    corrections = drive_corrections(passes.owners, passes.times_s, tracks, aligned)
    files[MAP_CORRECTIONS] = version_file(
        ctx, MAP_CORRECTIONS, corrections_npz(corrections, inputs.frame), NPZ_MEDIA_TYPE
    )
    stats["refined_labels"] = _refine_drive_labels(ctx, inputs, corrections, files)
    version = _record_version(ctx, area_id, input_sha, node_source, stats, files, inputs)
    return {"version": version, **stats}


def _refine_drive_labels(
    ctx: JobContext,
    inputs: _AreaInputs,
    corrections: dict[str, DriveCorrection],
    files: dict[str, Any],
) -> dict[str, Any]:
    """Each drive's labels with its slow GPS error (as the map build estimated it) taken
    off, stored as the version's `labels-<drive>.npz`; returns counts for the stats."""
    drives, frames, refined, shift_m2 = 0, 0, 0, 0.0
    for drive in inputs.drives:
        correction = corrections.get(drive.drive_id)
        if correction is None or drive.labels_key is None or drive.report_key is None:
            continue
        ctx.check_cancelled()
        report = json.loads(ctx.storage.get_bytes(drive.report_key))
        with np.load(io.BytesIO(ctx.storage.get_bytes(drive.labels_key))) as npz:
            labels = {k: npz[k] for k in npz.files}
        label_frame = LocalFrame.from_dict(report["local_frame"])
        out = refine_labels(labels, label_frame, correction, inputs.frame)
        moved = out["map_refined"]
        shift_m2 += float(
            np.sum((out["x_m"][moved] - labels["x_m"][moved]) ** 2)
            + np.sum((out["y_m"][moved] - labels["y_m"][moved]) ** 2)
        )
        buf = io.BytesIO()
        arrays: dict[str, Any] = out
        np.savez_compressed(buf, **arrays)
        name = refined_labels_name(drive.drive_id)
        files[name] = {
            **version_file(ctx, name, buf.getvalue(), NPZ_MEDIA_TYPE),
            # Which labels were refined: GET /v1/drives/{id}/labels serves these only while
            # they are still the drive's labels (a re-annotation makes them stale).
            "source_sha256": drive.labels_sha256,
            "frames_refined": int(moved.sum()),
        }
        drives += 1
        frames += int(labels["state_valid"].sum())
        refined += int(moved.sum())
    return {
        "drives": drives,
        "frames": frames,
        "frames_refined": refined,
        "shift_rms_m": round(math.sqrt(shift_m2 / refined), 3) if refined else 0.0,
    }


def _record_version(
    ctx: JobContext,
    area_id: str,
    input_sha: str,
    node_source: str,
    stats: dict[str, Any],
    files: dict[str, Any],
    inputs: _AreaInputs,
) -> int:
    with session_scope(ctx.factory) as session:
        area = session.get(Area, area_id)
        if area is None:
            raise JobFailed(f"area {area_id} was deleted during the build")
        version = MapVersion(
            area_id=area_id,
            fleet_id=ctx.fleet_id,
            version=areas.next_version_number(session, area_id),
            job_id=ctx.job_id,
            input_sha256=input_sha,
            node_source=node_source,
            stats=stats,
            files=files,
            drive_ids=[d.drive_id for d in inputs.drives],
        )
        session.add(version)
        session.flush()
        if area.auto_activate:
            areas.activate(session, area, version)
        return version.version
