"""/v1/drives: a phone creates a drive, then uploads its files; admins list and delete.

/v1/devices/{device_id}/drives: an admin deletes every drive of one phone (its driver) at once.
"""

from datetime import UTC, datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response
from sqlalchemy import and_, or_, select
from sqlalchemy.orm import selectinload

from app.audit import record
from app.deletion import delete_drives
from app.deps import AdminAuth, DeviceAuth, SessionDep, SettingsDep, StorageDep
from app.drives import (
    annotation_read,
    decode_cursor,
    drive_read,
    encode_cursor,
    get_annotation,
    get_drive,
    labels_source,
    media_type,
)
from app.errors import Problem, problems
from app.models import Drive, DriveState
from app.ratelimit import UploadRateLimit
from app.schemas import DriveAnnotationRead, DriveCreate, DrivePage, DriveRead, DrivesDeleted

router = APIRouter(prefix="/v1/drives", tags=["drives"])
devices = APIRouter(prefix="/v1/devices", tags=["drives"])


@router.post(
    "",
    status_code=201,
    response_model=DriveRead,
    summary="Create a drive",
    dependencies=[UploadRateLimit],
)
def create_drive(body: DriveCreate, principal: DeviceAuth, session: SessionDep) -> DriveRead:
    offset = body.started_at.utcoffset()
    drive = Drive(
        fleet_id=principal.fleet_id,
        device_id=body.device_id,
        started_at=body.started_at.astimezone(UTC),
        started_at_utcoffset_min=int(offset.total_seconds() // 60) if offset else 0,
        camera=body.camera.model_dump(mode="json", exclude_none=True),
        labels=body.labels,
        state=DriveState.created.value,
    )
    session.add(drive)
    session.flush()
    return drive_read(get_drive(session, principal.fleet_id, drive.id))


def _label_filter(label: str) -> tuple[str, str]:
    key, sep, value = label.partition(":")
    if not sep or not key:
        raise Problem(
            400,
            "invalid_label_filter",
            f"label filter {label!r} is not key:value.",
            fix="Filter by label as `label=key:value`.",
            field="label",
        )
    return key, value


@router.get(
    "", response_model=DrivePage, summary="List drives, newest first", responses=problems(400)
)
def list_drives(
    principal: DeviceAuth,
    session: SessionDep,
    state: DriveState | None = None,
    device_id: str | None = None,
    label: Annotated[list[str] | None, Query(description="key:value; repeat to AND")] = None,
    started_after: datetime | None = None,
    started_before: datetime | None = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: str | None = None,
) -> DrivePage:
    query = select(Drive).where(Drive.fleet_id == principal.fleet_id)
    if state is not None:
        query = query.where(Drive.state == state.value)
    if device_id is not None:
        query = query.where(Drive.device_id == device_id)
    for moment, name in ((started_after, "started_after"), (started_before, "started_before")):
        if moment is not None and moment.tzinfo is None:
            raise Problem(
                400,
                "naive_datetime",
                f"{name} has no time zone.",
                fix="Give an ISO 8601 time with Z or an offset, e.g. 2026-01-01T00:00:00Z.",
                field=name,
            )
    if started_after is not None:
        query = query.where(Drive.started_at >= started_after)
    if started_before is not None:
        query = query.where(Drive.started_at < started_before)
    if cursor is not None:
        created_at, drive_id = decode_cursor(cursor)
        query = query.where(
            or_(
                Drive.created_at < created_at,
                and_(Drive.created_at == created_at, Drive.id < drive_id),
            )
        )
    for key, value in (_label_filter(item) for item in label or []):
        query = query.where(Drive.labels[key].as_string() == value)
    query = query.order_by(Drive.created_at.desc(), Drive.id.desc()).options(
        selectinload(Drive.files), selectinload(Drive.uploads)
    )
    items = list(session.scalars(query.limit(limit + 1)).all())
    more = len(items) > limit
    items = items[:limit]
    return DrivePage(
        items=[drive_read(d) for d in items],
        next_cursor=encode_cursor(items[-1]) if more and items else None,
    )


@router.get("/{drive_id}", response_model=DriveRead, summary="A drive with its files and uploads")
def read_drive(drive_id: str, principal: DeviceAuth, session: SessionDep) -> DriveRead:
    return drive_read(get_drive(session, principal.fleet_id, drive_id))


@router.get(
    "/{drive_id}/annotation",
    response_model=DriveAnnotationRead,
    summary="A drive's annotation: its files and the map versions that refined its labels",
    responses=problems(409),
)
def read_annotation(
    drive_id: str, principal: DeviceAuth, session: SessionDep
) -> DriveAnnotationRead:
    drive = get_drive(session, principal.fleet_id, drive_id)
    return annotation_read(drive, get_annotation(session, drive))


# Artifacts are content-addressed and a name is never rewritten within one annotation.
IMMUTABLE = "max-age=31536000, immutable"


@router.get(
    "/{drive_id}/annotation/{name:path}",
    summary="One annotation file: labels.npz, report.json, annotation.png, frames/...",
    responses={
        200: {"content": {"application/octet-stream": {}, "image/png": {}}},
        **problems(409),
    },
)
def read_annotation_file(
    drive_id: str, name: str, principal: DeviceAuth, session: SessionDep, storage: StorageDep
) -> Response:
    drive = get_drive(session, principal.fleet_id, drive_id)
    found = get_annotation(session, drive)
    artifact = found.artifacts.get(name)
    if artifact is None:
        raise Problem(
            404,
            "annotation_file_not_found",
            f"Drive {drive_id!r}'s annotation has no file {name!r}.",
            fix=f"List its files with GET /v1/drives/{drive_id}/annotation.",
            field="name",
        )
    return Response(
        storage.get_bytes(artifact.storage_key),
        media_type=media_type(name),
        headers={"ETag": f'"{artifact.sha256}"', "Cache-Control": IMMUTABLE},
    )


@router.get(
    "/{drive_id}/labels",
    summary="The drive's frame labels (.npz): refined against the active map when one did",
    responses={200: {"content": {"application/octet-stream": {}}}, **problems(409)},
)
def read_labels(
    drive_id: str,
    principal: DeviceAuth,
    session: SessionDep,
    storage: StorageDep,
    source: Annotated[
        Literal["best", "gps"],
        Query(
            description="best: map-refined when an active map version refined them; gps: "
            "the annotation's own GPS-only labels"
        ),
    ] = "best",
) -> Response:
    drive = get_drive(session, principal.fleet_id, drive_id)
    found = get_annotation(session, drive)
    labels = found.gps if source == "gps" else found.best_labels
    return Response(
        storage.get_bytes(labels.key),
        media_type="application/octet-stream",
        # Not immutable: the next active map version refines them anew.
        headers={"ETag": f'"{labels.sha256}"', "Navloc-Labels-Source": labels_source(labels)},
    )


@router.delete(
    "/{drive_id}",
    status_code=204,
    summary="Delete a drive and everything made from it",
    responses=problems(409),
)
def remove_drive(
    drive_id: str,
    principal: AdminAuth,
    session: SessionDep,
    storage: StorageDep,
    settings: SettingsDep,
) -> Response:
    """Removes its files' blobs (those no other drive shares), partial uploads, frames,
    crops, labels, annotation versions, its jobs and their artifacts, and the labels map
    builds refined from it. Map versions built from it are marked `needs_rebuild`; models
    trained on it list it in `trained_on_deleted_drives`. 409 while its annotate job runs."""
    drive = get_drive(session, principal.fleet_id, drive_id)
    delete_drives(session, storage, settings, [drive], principal)
    return Response(status_code=204)


@devices.delete(
    "/{device_id}/drives",
    response_model=DrivesDeleted,
    summary="Delete every drive of a device (its driver)",
    responses=problems(409),
)
def remove_device_drives(
    device_id: str,
    principal: AdminAuth,
    session: SessionDep,
    storage: StorageDep,
    settings: SettingsDep,
) -> DrivesDeleted:
    """Like DELETE /v1/drives/{id} for each of the device's drives, in one transaction (all
    or none), answered at once with what was removed and marked (200). 404 when the fleet has
    no drive of that device, 409 while one of its annotate jobs runs."""
    rows = session.scalars(
        select(Drive)
        .where(Drive.fleet_id == principal.fleet_id, Drive.device_id == device_id)
        .order_by(Drive.created_at, Drive.id)
        .options(selectinload(Drive.files), selectinload(Drive.uploads))
    ).all()
    if not rows:
        raise Problem(
            404,
            "device_not_found",
            f"Your fleet has no drive of device {device_id!r}.",
            fix="List drives with GET /v1/drives?device_id=... to check the id.",
            field="device_id",
        )
    done = delete_drives(session, storage, settings, rows, principal)
    counts = {
        "blobs_deleted": done.blobs_deleted,
        "blobs_kept_shared": done.blobs_kept_shared,
        "annotations_deleted": done.annotations_deleted,
        "jobs_deleted": done.jobs_deleted,
        "objects_deleted": done.objects_deleted,
    }
    record(
        session,
        principal,
        "device.drives.delete",
        "device",
        device_id,
        {"drive_ids": done.drive_ids, **counts},
    )
    return DrivesDeleted(
        device_id=device_id,
        drive_ids=done.drive_ids,
        maps_marked=sorted(set(done.maps_marked)),
        models_marked=sorted(set(done.models_marked)),
        **counts,
    )
