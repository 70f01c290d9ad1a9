"""Every job kind the service runs: its name, queue and how its spec is built.

Routes and the upload path enqueue jobs through these functions only, so they never import a
handler (`app/tasks/`), nor what a handler imports (the pipeline, later torch). Each kind's
handler registers under the same name in `app/tasks/<kind>.py`.
"""

from app.jobs import JobSpec

ANNOTATE_DRIVE = "annotate.drive"
MAP_BUILD = "map.build"
TRAIN_LOCALIZER = "train.localizer"
TRAIN_NAVIGATOR = "train.navigator"
EVALUATE_MODEL = "evaluate.model"
TRAIN_KINDS = {"localizer": TRAIN_LOCALIZER, "navigator": TRAIN_NAVIGATOR}

# kind -> queue: what the API needs to know about a kind without importing its handler.
# Training goes to the gpu queue: a worker on a GPU machine takes it, and the embedded
# default's one worker serves both queues.
QUEUES: dict[str, str] = {
    ANNOTATE_DRIVE: "cpu",
    MAP_BUILD: "cpu",
    TRAIN_LOCALIZER: "gpu",
    TRAIN_NAVIGATOR: "gpu",
    EVALUATE_MODEL: "cpu",
}


def annotate_drive_spec(fleet_id: str, drive_id: str, track_sha256: str | None) -> JobSpec:
    """Keyed by drive and track, so a re-upload of the same data never annotates twice."""
    return JobSpec(
        kind=ANNOTATE_DRIVE,
        fleet_id=fleet_id,
        payload={"drive_id": drive_id},
        idempotency_key=f"{ANNOTATE_DRIVE}:{drive_id}:{track_sha256}",
        drive_id=drive_id,
        queue=QUEUES[ANNOTATE_DRIVE],
    )


def map_build_spec(fleet_id: str, area_id: str, parent_id: str | None = None) -> JobSpec:
    """Debounced per area: a burst of uploads gives one running and at most one waiting build."""
    return JobSpec(
        kind=MAP_BUILD,
        fleet_id=fleet_id,
        payload={"area_id": area_id},
        concurrency_key=f"{MAP_BUILD}:{area_id}",
        parent_id=parent_id,
        queue=QUEUES[MAP_BUILD],
    )


def train_spec(fleet_id: str, kind: str, model_id: str) -> JobSpec:
    """Trains the model version `model_id` (a `training` row written by the route). One
    attempt only: a retried run would resume from a checkpoint the failed attempt may not
    have left, and an admin retrains with one request."""
    name = TRAIN_KINDS[kind]
    return JobSpec(
        kind=name,
        fleet_id=fleet_id,
        payload={"model_id": model_id},
        idempotency_key=f"{name}:{model_id}",
        queue=QUEUES[name],
        max_attempts=1,
    )


def evaluate_spec(fleet_id: str, model_id: str, parent_id: str | None = None) -> JobSpec:
    """Shadow evaluation of a candidate beside the area's active model."""
    return JobSpec(
        kind=EVALUATE_MODEL,
        fleet_id=fleet_id,
        payload={"model_id": model_id},
        parent_id=parent_id,
        queue=QUEUES[EVALUATE_MODEL],
    )
