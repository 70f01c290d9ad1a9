"""Model versions: candidates, shadow evaluation, promote, rollback, staleness (issue 17).

A model version is a trained net of one area and kind, tied to the map version it learned.
It is born `training` when a retrain is queued, becomes a `candidate` once trained (or
`failed`), and an admin promotes a candidate to `active`, retiring the one it replaces.
The database allows one active model per (area, kind) (a partial unique index), so the old
one is retired and flushed before the new one is marked.

Promotion compares the candidate with the active model on the area's headline metric
(HEADLINE, lower is better), both measured by the shadow evaluation on the same held-out
drives; a worse candidate is refused unless forced, and every promotion is logged.
"""

import logging
from collections.abc import Sequence
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app import areas
from app.errors import Problem
from app.models import Area, MapVersion, ModelState, ModelVersion, utcnow
from app.schemas import HeadlineRead, ModelFileRead, ModelVersionRead

log = logging.getLogger(__name__)

KINDS = ("localizer", "navigator")
# kind -> the evaluation's headline metric; lower is better for both.
HEADLINE = {"localizer": "pos_median_m", "navigator": "ade_m"}
# Names of a model version's files (its artifacts).
CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
METRICS = "metrics.json"
ONNX = "model.onnx"
MANIFEST = "manifest.json"


def get_model(session: Session, fleet_id: str, model_id: str) -> ModelVersion:
    """The model, or 404, also for another fleet's model, so ids leak nothing."""
    model = session.get(ModelVersion, model_id)
    if model is None or model.fleet_id != fleet_id:
        raise Problem(
            404,
            "model_not_found",
            f"No model {model_id!r} in your fleet.",
            fix="List your fleet's models with GET /v1/models.",
            field="model_id",
        )
    return model


def active_model(session: Session, area_id: str, kind: str) -> ModelVersion | None:
    return session.scalar(
        select(ModelVersion).where(
            ModelVersion.area_id == area_id,
            ModelVersion.kind == kind,
            ModelVersion.state == ModelState.active.value,
        )
    )


def next_model_number(session: Session, area_id: str, kind: str) -> int:
    latest = session.scalar(
        select(func.max(ModelVersion.version)).where(
            ModelVersion.area_id == area_id, ModelVersion.kind == kind
        )
    )
    return int(latest or 0) + 1


def active_map_number(session: Session, area_id: str) -> int | None:
    active = areas.active_version(session, area_id)
    return active.version if active is not None else None


def is_stale(model: ModelVersion, active_map: int | None) -> bool:
    """Stale: the area's active map is newer than the one the model learned. It keeps
    serving (the roads rarely move much between versions) and every response says so."""
    return active_map is not None and active_map > model.map_version


def new_candidate(
    session: Session,
    area: Area,
    map_version: MapVersion,
    kind: str,
    config_name: str,
    train_config: dict[str, Any],
    drive_ids: Sequence[str],
    created_by: str,
) -> ModelVersion:
    """A `training` row for a queued retrain; the train job fills in the rest."""
    model = ModelVersion(
        fleet_id=area.fleet_id,
        area_id=area.id,
        kind=kind,
        config_name=config_name,
        version=next_model_number(session, area.id, kind),
        state=ModelState.training.value,
        map_version_id=map_version.id,
        map_version=map_version.version,
        train_config=train_config,
        drive_ids=list(drive_ids),
        annotation_versions={},
        files={},
        metrics={},
        created_by=created_by,
    )
    session.add(model)
    session.flush()
    return model


def headline(model: ModelVersion) -> HeadlineRead | None:
    """The shadow evaluation's headline figures, when the model has been evaluated."""
    ev = model.evaluation
    if not ev:
        return None
    metric = HEADLINE[model.kind]
    return HeadlineRead(
        metric=metric,
        candidate=_number(ev.get("candidate", {}).get(metric)),
        active=_number((ev.get("active") or {}).get(metric)),
        active_model_id=ev.get("active_model_id"),
    )


def _number(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) else None


def _worse(model: ModelVersion, current: ModelVersion) -> tuple[bool, str]:
    """(refuse?, why) for promoting `model` over the active `current` without force."""
    found = headline(model)
    metric = HEADLINE[model.kind]
    if found is None:
        return True, f"model {model.id} has no evaluation yet (its evaluate job has not finished)"
    if found.candidate is None:
        return True, f"model {model.id} answered no frame of the held-out drives ({metric} null)"
    if found.active_model_id != current.id:
        return True, (
            f"model {model.id} was evaluated beside {found.active_model_id or 'no model'}, "
            f"but the active model is now {current.id}: the comparison is out of date"
        )
    if found.active is not None and found.candidate > found.active:
        return True, (
            f"model {model.id} is worse than the active model {current.id} on {metric}: "
            f"{found.candidate:.3f} > {found.active:.3f} (lower is better)"
        )
    return False, ""


def promote(
    session: Session, model: ModelVersion, key_id: str, force: bool, reason: str = ""
) -> ModelVersion:
    """Make a candidate (or a retired model) the active one of its area and kind."""
    if model.state not in (ModelState.candidate.value, ModelState.retired.value):
        raise Problem(
            409,
            "model_not_promotable",
            f"Model {model.id} is {model.state}; only a candidate or retired model can be "
            "promoted.",
            fix="Wait for its training and evaluation jobs to finish, or pick another model.",
            field="model_id",
        )
    current = active_model(session, model.area_id, model.kind)
    if current is not None and not force:
        refuse, why = _worse(model, current)
        if refuse:
            found = headline(model)
            raise Problem(
                409,
                "promotion_refused",
                why,
                fix='Keep the active model, retrain, or send {"force": true} to promote '
                "anyway (it is logged).",
                field="force",
                extra={"headline": found.model_dump() if found else None},
            )
    if current is not None:
        current.state = ModelState.retired.value
        session.flush()  # the partial unique index allows one active: retire first
    model.state = ModelState.active.value
    model.previous_id = current.id if current is not None else None
    model.promoted_by = key_id
    model.promoted_at = utcnow()
    session.flush()
    log.warning(
        "model %s (%s %s v%d) promoted by key %s over %s%s%s",
        model.id,
        model.area_id,
        model.kind,
        model.version,
        key_id,
        current.id if current is not None else "none",
        " (forced)" if force else "",
        f": {reason}" if reason else "",
    )
    return model


def rollback(session: Session, model: ModelVersion, key_id: str) -> ModelVersion:
    """Retire the active `model` and make the one it replaced active again; returns that."""
    if model.state != ModelState.active.value:
        raise Problem(
            409,
            "model_not_active",
            f"Model {model.id} is {model.state}; only the active model can be rolled back.",
            fix="Roll back the active model of the area and kind (GET /v1/models?state=active).",
            field="model_id",
        )
    previous = session.get(ModelVersion, model.previous_id) if model.previous_id else None
    if previous is None or previous.state not in (
        ModelState.retired.value,
        ModelState.candidate.value,
    ):
        raise Problem(
            409,
            "no_previous_model",
            f"Model {model.id} replaced no model that could serve again.",
            fix="Promote another model instead (POST /v1/models/{id}/promote).",
            field="model_id",
        )
    model.state = ModelState.retired.value
    session.flush()
    previous.state = ModelState.active.value
    previous.promoted_by = key_id
    previous.promoted_at = utcnow()
    session.flush()
    log.warning("model %s rolled back to %s by key %s", model.id, previous.id, key_id)
    return previous


def model_read(model: ModelVersion, active_map: int | None) -> ModelVersionRead:
    return ModelVersionRead(
        id=model.id,
        area_id=model.area_id,
        kind=model.kind,
        config_name=model.config_name,
        version=model.version,
        state=model.state,
        map_version=model.map_version,
        active_map_version=active_map,
        stale=is_stale(model, active_map),
        train_config=model.train_config,
        train_job_id=model.train_job_id,
        eval_job_id=model.eval_job_id,
        drive_ids=model.drive_ids,
        trained_on_deleted_drives=model.trained_on_deleted_drives,
        annotation_versions=model.annotation_versions,
        files=[
            ModelFileRead(
                name=name,
                sha256=f["sha256"],
                size_bytes=f["size_bytes"],
                media_type=f["media_type"],
            )
            for name, f in sorted(model.files.items())
        ],
        metrics=model.metrics,
        evaluation=model.evaluation,
        headline=headline(model),
        error=model.error,
        previous_id=model.previous_id,
        created_by=model.created_by,
        created_at=model.created_at,
        promoted_by=model.promoted_by,
        promoted_at=model.promoted_at,
    )


def models_read(session: Session, models: Sequence[ModelVersion]) -> list[ModelVersionRead]:
    maps: dict[str, int | None] = {}
    out = []
    for m in models:
        if m.area_id not in maps:
            maps[m.area_id] = active_map_number(session, m.area_id)
        out.append(model_read(m, maps[m.area_id]))
    return out
