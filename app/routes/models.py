"""/v1/models and /v1/areas/{id}/train: the registry of trained nets (issue 17).

Admins retrain, promote and roll back; drivers read their fleet's models and download the
ONNX file for on-device use. Another fleet's models answer 404.
"""

from typing import Annotated

from fastapi import APIRouter, Query, Response
from sqlalchemy import select

from app import areas, registry
from app.audit import record
from app.deps import AdminAuth, DriverAuth, JobsDep, SessionDep, StorageDep
from app.errors import Problem, problems
from app.jobkinds import train_spec
from app.models import Drive, DriveState, ModelVersion
from app.schemas import (
    JobRead,
    ModelKind,
    ModelStateName,
    ModelVersionRead,
    PromoteIn,
    TrainQueued,
    TrainRequest,
)

router = APIRouter(tags=["models"])

MIN_DRIVES = 2  # at least one to learn from and one held out for the shadow evaluation


def _training_drives(
    session: SessionDep, fleet_id: str, requested: list[str] | None, default: list[str]
) -> list[str]:
    ids = list(dict.fromkeys(requested if requested is not None else default))
    field = "drive_ids" if requested is not None else "area_id"
    found = {
        d.id: d
        for d in session.scalars(select(Drive).where(Drive.fleet_id == fleet_id, Drive.id.in_(ids)))
    }
    for i, drive_id in enumerate(ids):
        drive = found.get(drive_id)
        if drive is None or drive.state != DriveState.annotated.value:
            raise Problem(
                422,
                "drive_not_trainable",
                f"Drive {drive_id!r} is "
                + ("not in your fleet." if drive is None else f"{drive.state}, not annotated."),
                fix="Send annotated drives of your fleet (GET /v1/drives), or omit drive_ids "
                "to use every drive of the active map.",
                field=f"drive_ids.{i}" if requested is not None else field,
            )
    if len(ids) < MIN_DRIVES:
        raise Problem(
            422,
            "too_few_drives",
            f"Training needs at least {MIN_DRIVES} annotated drives (one is held out for the "
            f"evaluation); got {len(ids)}.",
            fix="Upload and annotate more drives of the area, then rebuild its map.",
            field=field,
        )
    return ids


@router.post(
    "/v1/areas/{area_id}/train",
    status_code=202,
    response_model=TrainQueued,
    summary="Retrain nets of an area",
    responses=problems(409),
)
def train(
    area_id: str, body: TrainRequest, principal: AdminAuth, session: SessionDep, jobs: JobsDep
) -> TrainQueued:
    """Queues one training job per config on the area's active map version; each, once
    trained, queues its shadow evaluation beside the active model. The new model versions
    start `training` and become `candidate` (or `failed`)."""
    area = areas.get_area(session, principal.fleet_id, area_id)
    version = areas.require_active(session, area)
    drive_ids = _training_drives(session, principal.fleet_id, body.drive_ids, version.drive_ids)
    models, queued = [], []
    for config in body.configs:
        train_config = {
            "task": config.kind,
            "task_options": config.task_options,
            "steps": config.steps,
            "batch_size": config.batch_size,
            "lr": config.lr,
            "seed": config.seed,
            "budget_s": body.budget_s or 0.0,
        }
        model = registry.new_candidate(
            session,
            area,
            version,
            config.kind,
            config.name,
            train_config,
            drive_ids,
            principal.key_id,
        )
        job = jobs.enqueue(session, train_spec(principal.fleet_id, config.kind, model.id))
        model.train_job_id = job.id
        models.append(model)
        queued.append(JobRead.model_validate(job))
    session.flush()
    record(
        session,
        principal,
        "model.train",
        "area",
        area.id,
        {
            "map_version": version.version,
            "models": [m.id for m in models],
            "jobs": [j.id for j in queued],
            "configs": [c.name for c in body.configs],
            "drive_ids": drive_ids,
        },
    )
    return TrainQueued(models=registry.models_read(session, models), jobs=queued)


@router.get("/v1/models", response_model=list[ModelVersionRead], summary="List models")
def list_models(
    principal: DriverAuth,
    session: SessionDep,
    area_id: Annotated[str | None, Query(description="Only this area's models.")] = None,
    kind: Annotated[ModelKind | None, Query()] = None,
    state: Annotated[ModelStateName | None, Query()] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
) -> list[ModelVersionRead]:
    """Newest first."""
    query = select(ModelVersion).where(ModelVersion.fleet_id == principal.fleet_id)
    if area_id is not None:
        query = query.where(ModelVersion.area_id == area_id)
    if kind is not None:
        query = query.where(ModelVersion.kind == kind)
    if state is not None:
        query = query.where(ModelVersion.state == state)
    rows = session.scalars(
        query.order_by(ModelVersion.created_at.desc(), ModelVersion.id).limit(limit)
    ).all()
    return registry.models_read(session, rows)


@router.get("/v1/models/{model_id}", response_model=ModelVersionRead, summary="A model")
def get_model(model_id: str, principal: DriverAuth, session: SessionDep) -> ModelVersionRead:
    """Its metrics, shadow evaluation and lineage: map version, drives and their labels,
    training and evaluation jobs."""
    model = registry.get_model(session, principal.fleet_id, model_id)
    return registry.models_read(session, [model])[0]


@router.post(
    "/v1/models/{model_id}/promote",
    response_model=ModelVersionRead,
    summary="Promote a model",
    responses=problems(409),
)
def promote(
    model_id: str, principal: AdminAuth, session: SessionDep, body: PromoteIn | None = None
) -> ModelVersionRead:
    """Makes the model its area's active one for its kind. Refused (409) when its shadow
    evaluation is worse than the active model's on the headline metric, or missing or out
    of date, unless `force`."""
    body = body or PromoteIn()
    model = registry.get_model(session, principal.fleet_id, model_id)
    registry.promote(session, model, principal.key_id, body.force, body.reason)
    record(
        session,
        principal,
        "model.promote",
        "model",
        model.id,
        {"force": body.force, "reason": body.reason, "previous_id": model.previous_id},
    )
    return registry.models_read(session, [model])[0]


@router.post(
    "/v1/models/{model_id}/rollback",
    response_model=ModelVersionRead,
    summary="Roll back to the previous model",
    responses=problems(409),
)
def rollback(model_id: str, principal: AdminAuth, session: SessionDep) -> ModelVersionRead:
    """Retires the active model `model_id` and makes the one it replaced active again;
    returns that one."""
    model = registry.get_model(session, principal.fleet_id, model_id)
    previous = registry.rollback(session, model, principal.key_id)
    record(session, principal, "model.rollback", "model", model.id, {"restored_id": previous.id})
    return registry.models_read(session, [previous])[0]


@router.get(
    "/v1/models/{model_id}/onnx",
    summary="The model as ONNX, for on-device use",
    responses={200: {"content": {"application/octet-stream": {}}}},
)
def get_onnx(
    model_id: str, principal: DriverAuth, session: SessionDep, storage: StorageDep
) -> Response:
    model = registry.get_model(session, principal.fleet_id, model_id)
    entry = model.files.get(registry.ONNX)
    if entry is None:
        raise Problem(
            404,
            "onnx_not_available",
            f"Model {model.id} has no ONNX export (state {model.state}).",
            fix="Wait for its training job to finish; a failed training has none.",
            field="model_id",
        )
    return Response(
        storage.get_bytes(entry["storage_key"]),
        media_type="application/octet-stream",
        headers={
            "ETag": f'"{entry["sha256"]}"',
            "Cache-Control": "max-age=31536000, immutable",
            "Content-Disposition": f'attachment; filename="{model.kind}-{model.id}.onnx"',
        },
    )
