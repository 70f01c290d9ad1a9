"""`map.build`: a new immutable map version from every annotated drive of an area (issue 6).

The build itself is `ml.roadmap.build.build_area_map`; this handler reads the area's rows,
downloads the drives' tracks and labels, calls it, uploads what it wrote and records the
version (DESIGN.md: a handler downloads, calls one ml step, uploads and writes rows). When the
latest version kept its build state (`build/...` files), the build updates it: the drives it
refined keep their refined labels, whose labels are then not downloaded.
"""

import hashlib
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import areas
from app.db import session_scope
from app.drives import latest_annotations
from app.jobkinds import MAP_BUILD
from app.jobs import JobContext, JobFailed, job_handler
from app.models import Area, Blob, Drive, DriveState, MapVersion, NodeStatus
from app.runtime import (
    BUILD_STATE_PREFIX,
    MAP_CORRECTIONS,
    MAP_DOCUMENT,
    MAP_GEOJSON,
    MAP_PNG,
    refined_labels_name,
)
from app.tasks.common import NPZ_MEDIA_TYPE, materialize, version_file
from ml.roadmap import build
from ml.roadmap.build import (
    AreaDrive,
    AreaFrame,
    AreaMapConfig,
    AreaMapError,
    AreaMapResult,
    AreaNodes,
    build_area_map,
    can_update,
)
from ml.roadmap.graph import Intersection
from ml.track import read_track_csv


@dataclass(frozen=True)
class _StoredDrive:
    drive_id: str
    track_sha256: str
    track_key: str
    track_source: str
    labels_key: str | None  # the latest annotation's labels.npz and report.json, when stored
    report_key: str | None
    labels_sha256: str  # "" without labels: refined labels depend on them too


@dataclass(frozen=True)
class _AreaInputs:
    area: AreaFrame
    drives: list[_StoredDrive]
    nodes: AreaNodes
    latest: tuple[int, str] | None  # latest version number and its input hash
    latest_files: dict[str, Any]  # the latest version's stored files (its build state)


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
        rows = latest_annotations(session, [d.id for d, _ in inside])
        drives = []
        for drive, track in inside:
            row = rows.get(drive.id)
            drives.append(
                _StoredDrive(
                    drive_id=drive.id,
                    track_sha256=track.sha256,
                    track_key=track.storage_key,
                    track_source=drive.track_source or "csv",
                    labels_key=row.labels_key if row else None,
                    report_key=row.report_key if row else None,
                    labels_sha256=row.labels_sha256 if row else "",
                )
            )
        latest = session.scalars(
            select(MapVersion)
            .where(MapVersion.area_id == area_id)
            .order_by(MapVersion.version.desc())
            .limit(1)
        ).first()
        accepted = areas.intersections(area, NodeStatus.accepted)
        box_m = (float(x.min()), float(y.min()), float(x.max()), float(y.max()))
        return _AreaInputs(
            area=AreaFrame(area_id, frame, box_m),
            drives=drives,
            nodes=AreaNodes(
                accepted=tuple(accepted),
                known=(*accepted, *areas.intersections(area, NodeStatus.proposed)),
                next_node_number=area.next_node_number,
            ),
            latest=(latest.version, latest.input_sha256) if latest else None,
            latest_files=dict(latest.files) if latest else {},
        )


def _input_hash(inputs: _AreaInputs, conf: AreaMapConfig) -> str:
    """What the version's rows and stored files depend on, known before any download: a
    rebuild of the same inputs is a no-op."""
    digest = hashlib.sha256()
    digest.update(repr((conf.build, conf.proposal, inputs.area.frame.to_dict())).encode())
    for drive in inputs.drives:
        digest.update(f"{drive.track_sha256}:{drive.labels_sha256}".encode())
    for node in sorted(inputs.nodes.accepted, key=lambda n: n.node_id):
        digest.update(repr(node).encode())
    return digest.hexdigest()


# The build folder's files a version keeps so that the next build can update it
# (ml.roadmap.update), stored as "build/<path>".
_STATE_FILES = (build.RESULT, *build.STATE_FILES)


def _state_name(path: str) -> str:
    return f"{BUILD_STATE_PREFIX}{path}"


def _previous_build(
    ctx: JobContext, inputs: _AreaInputs, work: Path
) -> tuple[Path | None, set[str]]:
    """The latest version's build folder, as far as an update reads it, under work/previous;
    and the drives whose refined labels it holds for labels that are still theirs (their
    labels need no download: the build keeps those files). (None, set()) when the version
    kept no state (an older version, or a drive of it was deleted)."""
    files = inputs.latest_files
    if not all(_state_name(p) in files for p in _STATE_FILES) or MAP_CORRECTIONS not in files:
        return None, set()
    prev = work / "previous"
    for path in _STATE_FILES:
        (prev / path).parent.mkdir(parents=True, exist_ok=True)
        materialize(ctx, files[_state_name(path)]["storage_key"], prev / path)
    materialize(ctx, files[MAP_CORRECTIONS]["storage_key"], prev / build.CORRECTIONS)
    result = AreaMapResult.load(prev)
    kept = set()
    current = {d.drive_id: d.labels_sha256 for d in inputs.drives}
    (prev / build.REFINED_DIR).mkdir()
    for drive_id, refined in result.refined.items():
        entry = files.get(refined_labels_name(drive_id))
        if entry is not None and current.get(drive_id) == refined.source_sha256:
            materialize(ctx, entry["storage_key"], refined.path)
            kept.add(drive_id)
    return prev, kept


def _tracks(ctx: JobContext, drives: list[_StoredDrive]) -> list[AreaDrive]:
    out = []
    for drive in drives:
        ctx.check_cancelled()
        track = read_track_csv(ctx.storage.get_bytes(drive.track_key), drive.track_source)
        out.append(AreaDrive(drive.drive_id, track))
    return out


def _with_labels(
    ctx: JobContext, drives: list[_StoredDrive], tracks: list[AreaDrive], work: Path, kept: set[str]
) -> list[AreaDrive]:
    """The drives with their labels, except those in kept (the previous build's refined
    labels of these very labels are kept as they are)."""
    out = []
    for drive, area_drive in zip(drives, tracks, strict=True):
        ctx.check_cancelled()
        if drive.drive_id in kept or not (drive.labels_key and drive.report_key):
            out.append(area_drive)
            continue
        labels = materialize(ctx, drive.labels_key, work / f"{drive.drive_id}-labels.npz")
        report = materialize(ctx, drive.report_key, work / f"{drive.drive_id}-report.json")
        out.append(replace(area_drive, labels_path=labels, report_path=report))
    return out


@job_handler(MAP_BUILD)
def build_map_job(ctx: JobContext) -> dict[str, Any]:
    """A new immutable map version from every annotated drive of an area (issue 6)."""
    area_id = str(ctx.payload["area_id"])
    conf = AreaMapConfig()
    inputs = _area_inputs(ctx, area_id)
    if not inputs.drives:
        raise JobFailed(f"area {area_id} has no annotated drive inside its bounds yet")
    input_sha = _input_hash(inputs, conf)
    if inputs.latest is not None and inputs.latest[1] == input_sha:
        return {"version": inputs.latest[0], "unchanged": True}

    def progress(fraction: float, message: str) -> None:
        ctx.progress(0.05 + 0.85 * fraction, message)
        ctx.check_cancelled()

    work_root = ctx.settings.data_dir / "work"
    work_root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=work_root) as tmp:
        work = Path(tmp)
        previous, kept = _previous_build(ctx, inputs, work)
        tracks = _tracks(ctx, inputs.drives)
        if previous is not None and not can_update(
            previous, conf, tracks, inputs.nodes, inputs.area
        ):
            previous, kept = None, set()  # from scratch: every drive's labels refined
        drives = _with_labels(ctx, inputs.drives, tracks, work, kept)
        try:
            out = build_area_map(
                conf, drives, inputs.nodes, inputs.area, work / "map", progress, previous
            )
        except AreaMapError as exc:
            if exc.proposed is not None and exc.next_node_number is not None:
                _store_proposals(ctx, area_id, exc.proposed, exc.next_node_number)
            raise JobFailed(str(exc)) from exc
        result = AreaMapResult.load(out)
        ctx.progress(0.9, "storing the map version")
        files = _upload(ctx, out, result)
    version = _record_version(ctx, area_id, input_sha, result, files, inputs)
    return {"version": version, **result.stats}


def _upload(ctx: JobContext, out: Path, result: AreaMapResult) -> dict[str, Any]:
    """The build's files as the version's; name -> {storage_key, sha256, size_bytes, ...}."""
    files = {}
    for name, local, media_type in (
        (MAP_DOCUMENT, build.MAP_JSON, "application/json"),
        (MAP_GEOJSON, build.MAP_GEOJSON, "application/geo+json"),
        (MAP_PNG, build.MAP_PNG, "image/png"),
        (MAP_CORRECTIONS, build.CORRECTIONS, NPZ_MEDIA_TYPE),
    ):
        files[name] = version_file(ctx, name, (out / local).read_bytes(), media_type)
    for path in _STATE_FILES:
        media = "application/json" if path.endswith(".json") else NPZ_MEDIA_TYPE
        name = _state_name(path)
        files[name] = version_file(ctx, name, (out / path).read_bytes(), media)
    for drive_id, refined in result.refined.items():
        name = refined_labels_name(drive_id)
        files[name] = {
            **version_file(ctx, name, refined.path.read_bytes(), NPZ_MEDIA_TYPE),
            # Which labels were refined: GET /v1/drives/{id}/labels serves these only while
            # they are still the drive's labels (a re-annotation makes them stale).
            "source_sha256": refined.source_sha256,
            "frames_refined": refined.frames_refined,
        }
    return files


def _take_proposals(
    session: Session, area: Area, proposed: list[Intersection], next_node_number: int
) -> None:
    # The build named new nodes from the counter it was given; an admin's edit meanwhile may
    # have taken ids too, so the counter only ever moves forward.
    area.next_node_number = max(area.next_node_number, next_node_number)
    areas.store_proposals(session, area, proposed)


def _store_proposals(
    ctx: JobContext, area_id: str, proposed: list[Intersection], next_node_number: int
) -> None:
    """A failed build's proposals still go to the admin (they may be why it failed)."""
    with session_scope(ctx.factory) as session:
        area = session.get(Area, area_id)
        if area is not None:
            _take_proposals(session, area, proposed, next_node_number)


def _record_version(
    ctx: JobContext,
    area_id: str,
    input_sha: str,
    result: AreaMapResult,
    files: dict[str, Any],
    inputs: _AreaInputs,
) -> int:
    with session_scope(ctx.factory) as session:
        area = session.get(Area, area_id)
        if area is None:
            raise JobFailed(f"area {area_id} was deleted during the build")
        _take_proposals(session, area, result.proposed, result.next_node_number)
        version = MapVersion(
            area_id=area_id,
            fleet_id=ctx.fleet_id,
            version=areas.next_version_number(session, area_id),
            job_id=ctx.job_id,
            input_sha256=input_sha,
            node_source=result.node_source,
            stats=result.stats,
            files=files,
            drive_ids=[d.drive_id for d in inputs.drives],
        )
        session.add(version)
        session.flush()
        if area.auto_activate:
            areas.activate(session, area, version)
        return version.version
