"""API models, kept apart from the tables: XCreate for input, XRead for output."""

import re
from datetime import datetime
from typing import Any, Literal, Self

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, field_validator, model_validator

from app.errors import holds_nul
from app.models import DriveState, FileKind, JobStatus, Role, UploadState

_LABEL_KEY = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class InputModel(BaseModel):
    """A request body. No text of ours holds NUL, and PostgreSQL cannot store it (SQLite can):
    refusing it here gives the same 422, naming the field, on both databases."""

    @field_validator("*", mode="after")
    @classmethod
    def _no_nul(cls, value: Any) -> Any:
        if holds_nul(value):
            raise ValueError("holds a NUL (0x00) character; remove it")
        return value


class Intrinsics(InputModel):
    model_config = ConfigDict(extra="forbid")

    fx_px: float = Field(gt=0, description="Focal length along x, pixels.")
    fy_px: float = Field(gt=0, description="Focal length along y, pixels.")
    cx_px: float = Field(ge=0, description="Principal point x, pixels.")
    cy_px: float = Field(ge=0, description="Principal point y, pixels.")


class Camera(InputModel):
    """The phone camera as mounted: frame rate, resolution, field of view, height above road."""

    model_config = ConfigDict(extra="forbid")

    fps: float = Field(gt=0, le=240, description="Nominal frames per second.")
    width_px: int = Field(gt=0, le=7680)
    height_px: int = Field(gt=0, le=4320)
    hfov_deg: float | None = Field(
        None, gt=1, lt=179, description="Horizontal field of view; give this or intrinsics."
    )
    intrinsics: Intrinsics | None = None
    mount_height_m: float = Field(gt=0, le=5, description="Camera height above the road.")

    @model_validator(mode="after")
    def _one_fov(self) -> Self:
        if (self.hfov_deg is None) == (self.intrinsics is None):
            raise ValueError("give exactly one of hfov_deg or intrinsics")
        if self.intrinsics is not None and (
            self.intrinsics.cx_px > self.width_px or self.intrinsics.cy_px > self.height_px
        ):
            raise ValueError("intrinsics principal point lies outside the image")
        return self


class DriveCreate(InputModel):
    model_config = ConfigDict(extra="forbid")

    device_id: str = Field(min_length=1, max_length=200, description="The phone's stable id.")
    started_at: AwareDatetime = Field(description="Recording start, ISO 8601 with a UTC offset.")
    camera: Camera
    labels: dict[str, str] = Field(default_factory=dict, description="Free-form tags.")

    @field_validator("labels")
    @classmethod
    def _labels(cls, labels: dict[str, str]) -> dict[str, str]:
        if len(labels) > 50:
            raise ValueError("at most 50 labels")
        for key, value in labels.items():
            # Keys stay filterable (`label=key:value`, JSON paths): no ':' quotes or spaces.
            if not _LABEL_KEY.match(key) or len(value) > 256:
                raise ValueError(
                    f"label {key[:64]!r}: keys are 1-64 of A-Z a-z 0-9 _ . -, values up to 256"
                )
        return labels


class DriveFileRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    kind: FileKind
    filename: str
    sha256: str = Field(validation_alias="blob_sha256")
    size_bytes: int
    media_type: str
    info: dict[str, Any]
    created_at: datetime


class UploadRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    kind: FileKind
    filename: str
    state: UploadState
    offset_bytes: int
    length_bytes: int
    progress: float = Field(description="offset / length, 0..1.")
    sha256: str
    error: dict[str, Any] | None
    expires_at: datetime | None
    url: str


class TrackSummary(BaseModel):
    sha256: str
    points: int
    source: str


class DriveRead(BaseModel):
    id: str
    fleet_id: str
    device_id: str
    started_at: datetime
    camera: Camera
    labels: dict[str, str]
    state: DriveState
    files: list[DriveFileRead]
    uploads: list[UploadRead]
    track: TrackSummary | None
    annotation: dict[str, Any] | None = Field(
        None, description="Latest annotation: job, clock offset, label counts; or its failure."
    )
    created_at: datetime
    updated_at: datetime


class AnnotationFileRead(BaseModel):
    name: str = Field(description="Fetch at /v1/drives/{id}/annotation/{name}.")
    size_bytes: int
    sha256: str
    media_type: str


class RefinedLabelsRead(BaseModel):
    area_id: str
    version: int
    frames_refined: int = Field(description="Labelled frames whose position the map moved.")
    url: str


class DriveAnnotationRead(BaseModel):
    drive_id: str
    job_id: str
    summary: dict[str, Any] = Field(description="The drive's `annotation`: counts and offsets.")
    files: list[AnnotationFileRead]
    refined_labels: list[RefinedLabelsRead] = Field(
        description="Active map versions holding this drive's current labels refined against "
        "the map (slow GPS error taken off), the one /labels serves first."
    )
    labels_source: str = Field(description="What GET /v1/drives/{id}/labels serves: gps | map.")


class DrivePage(BaseModel):
    items: list[DriveRead]
    next_cursor: str | None = Field(description="Pass as `cursor` for the next page; null at end.")


class KeyCreate(InputModel):
    model_config = ConfigDict(extra="forbid")

    role: Role
    name: str = Field("", max_length=200)


class KeyRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    fleet_id: str
    role: Role
    name: str
    prefix: str
    created_at: datetime
    last_used_at: datetime | None
    revoked_at: datetime | None


class KeyCreated(KeyRead):
    key: str = Field(description="The secret key; shown only this once.")


class Me(BaseModel):
    key_id: str
    fleet_id: str
    fleet_name: str
    role: Role


class Health(BaseModel):
    status: Literal["ok"]
    database: Literal["ok"]
    version: str


class JobRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    kind: str
    queue: str
    status: JobStatus
    payload: dict[str, Any]
    attempts: int
    max_attempts: int
    progress: float
    progress_message: str
    log_tail: str
    result: dict[str, Any] | None
    error: str | None
    idempotency_key: str | None
    concurrency_key: str | None
    parent_id: str | None
    drive_id: str | None
    worker_id: str | None
    cancel_requested: bool
    lease_expires_at: datetime | None
    heartbeat_at: datetime | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class JobPage(BaseModel):
    items: list[JobRead]
    next_cursor: str | None


class Bounds(InputModel):
    """A WGS84 box: the area's extent. Drives whose tracks touch it feed its map."""

    model_config = ConfigDict(extra="forbid")

    min_lat: float = Field(ge=-90, le=90)
    min_lon: float = Field(ge=-180, le=180)
    max_lat: float = Field(ge=-90, le=90)
    max_lon: float = Field(ge=-180, le=180)

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if not (self.min_lat < self.max_lat and self.min_lon < self.max_lon):
            raise ValueError("bounds need min_lat < max_lat and min_lon < max_lon")
        # A transverse Mercator frame is metre-accurate only near its centre.
        if self.max_lat - self.min_lat > 1.0 or self.max_lon - self.min_lon > 1.0:
            raise ValueError("an area spans at most 1 degree each way; split larger regions")
        return self


class AreaCreate(InputModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=100)
    bounds: Bounds
    auto_activate: bool = Field(True, description="A finished map build becomes active.")


class AreaRead(BaseModel):
    id: str
    name: str
    bounds: Bounds
    origin_lat: float = Field(description="Origin of the area's local metric frame.")
    origin_lon: float
    auto_activate: bool
    active_map_version: int | None
    created_at: datetime


class NodeIn(InputModel):
    """An intersection as an admin gives it: centre and radius (paper's map input)."""

    model_config = ConfigDict(extra="forbid")

    node_id: str | None = Field(
        None,
        pattern=r"^[A-Za-z0-9_.-]{1,64}$",
        description="Keep an existing node's id to edit it; omit for a new node.",
    )
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    radius_m: float = Field(gt=0, le=200)


class NodesPut(InputModel):
    model_config = ConfigDict(extra="forbid")

    nodes: list[NodeIn] = Field(max_length=10_000)


class NodeRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    node_id: str
    lat: float
    lon: float
    radius_m: float
    status: Literal["accepted", "proposed"]
    source: str


class AcceptProposals(InputModel):
    model_config = ConfigDict(extra="forbid")

    node_ids: list[str] | None = Field(None, description="Proposals to accept; null: all.")


class MapVersionRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    area_id: str
    version: int
    active: bool
    job_id: str | None
    node_source: str
    stats: dict[str, Any]
    files: list[str] = Field(description="Documents: fetch each at .../maps/{version}/{name}.")
    drive_ids: list[str]
    needs_rebuild: bool = Field(
        description="A drive it was built from has been deleted: build the area's map again."
    )
    rebuild_reason: str | None = Field(description="Which drives were deleted.")
    created_at: datetime
    activated_at: datetime | None

    @field_validator("files", mode="before")
    @classmethod
    def _names(cls, files: Any) -> Any:
        return sorted(files) if isinstance(files, dict) else files


class InstructionRead(BaseModel):
    node_id: str
    maneuver: Literal["left", "right", "straight", "u-turn"]
    angle_deg: float = Field(description="Turn angle, counter-clockwise positive.")
    dist_m: float = Field(description="Along the route from the pose to the node.")


class RouteRead(BaseModel):
    map_version: int
    destination: str
    length_m: float
    segments: list[str]
    instructions: list[InstructionRead]
    geometry: dict[str, Any] = Field(description="GeoJSON LineString, lon/lat.")


class CollectionPlanIn(InputModel):
    model_config = ConfigDict(extra="forbid")

    budget_m: float = Field(gt=0, le=2_000_000, description="Distance the drivers can drive.")
    simulations: int = Field(100, ge=1, le=500)
    min_crossings: int = Field(3, ge=1, le=100, description="Wanted examples per turn.")
    drives: int = Field(1, ge=1, le=100, description="Cut the plan into this many drives.")
    seed: int = 0


class TurnCoverage(BaseModel):
    node_id: str
    from_node: str
    to_node: str
    mapped_traversals: int = Field(description="Passes already in the active map.")
    planned_crossings: int


class CollectionPlanRead(BaseModel):
    map_version: int
    length_m: float
    undercovered_turns: int = Field(description="Turns still below min_crossings after it.")
    drives: list[list[str]] = Field(description="Per drive, the node sequence to drive through.")
    coverage: list[TurnCoverage]


# --------------------------------------------------------------------------- models (issue 17)

ModelKind = Literal["localizer", "navigator"]
ModelStateName = Literal["training", "candidate", "active", "retired", "failed"]
OptionScalar = str | int | float | bool


class TrainConfigIn(InputModel):
    """One net to train: its kind, a name for the registry, and the trainer's settings."""

    model_config = ConfigDict(extra="forbid")

    kind: ModelKind
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,100}$", description="Config name, e.g. ours2.")
    task_options: dict[str, OptionScalar] = Field(
        default_factory=dict, description="The net's options (ml/tasks/<kind>.py)."
    )
    steps: int = Field(200, ge=1, le=1_000_000)
    batch_size: int = Field(16, ge=1, le=1024)
    lr: float = Field(1e-3, gt=0, le=1)
    seed: int = Field(0, ge=0)


class TrainRequest(InputModel):
    model_config = ConfigDict(extra="forbid")

    configs: list[TrainConfigIn] = Field(min_length=1, max_length=8)
    drive_ids: list[str] | None = Field(
        None,
        max_length=10_000,
        description="Drives to learn from; null: every drive of the active map version.",
    )
    budget_s: float | None = Field(
        None, gt=0, le=7 * 24 * 3600, description="Wall-clock budget of each training run."
    )


class HeadlineRead(BaseModel):
    metric: str = Field(description="The area's headline metric for this kind; lower is better.")
    candidate: float | None
    active: float | None = Field(description="The active model's, on the same drives.")
    active_model_id: str | None


class ModelFileRead(BaseModel):
    name: str
    sha256: str
    size_bytes: int
    media_type: str


class ModelVersionRead(BaseModel):
    id: str
    area_id: str
    kind: ModelKind
    config_name: str
    version: int
    state: ModelStateName
    map_version: int = Field(description="The map version it learned.")
    active_map_version: int | None
    stale: bool = Field(description="The area's active map is newer than the one it learned.")
    train_config: dict[str, Any]
    train_job_id: str | None
    eval_job_id: str | None
    drive_ids: list[str]
    trained_on_deleted_drives: list[str] = Field(
        description="Drives it learned that have since been deleted; its weights still carry "
        "what it learned from them (retrain without them)."
    )
    annotation_versions: dict[str, Any] = Field(
        description="Per drive: split, and which labels (sha256, gps or map) it learned."
    )
    files: list[ModelFileRead]
    metrics: dict[str, Any]
    evaluation: dict[str, Any] | None
    headline: HeadlineRead | None
    error: str | None
    previous_id: str | None
    created_by: str | None
    created_at: datetime
    promoted_by: str | None
    promoted_at: datetime | None


class TrainQueued(BaseModel):
    models: list[ModelVersionRead]
    jobs: list[JobRead]


class PromoteIn(InputModel):
    model_config = ConfigDict(extra="forbid")

    force: bool = Field(False, description="Promote even when worse than the active model.")
    reason: str = Field("", max_length=500, description="Logged with the promotion.")


class PositionRead(BaseModel):
    x_m: float = Field(description="East in the area's local metric frame.")
    y_m: float = Field(description="North in the area's local metric frame.")
    lat: float
    lon: float


class ServingModelRead(BaseModel):
    id: str
    kind: ModelKind
    config_name: str
    version: int
    map_version: int = Field(description="The map version it learned.")
    stale: bool = Field(description="The area's active map is newer than the one it learned.")


class LocalizationRead(BaseModel):
    localized: bool
    reason: str | None = Field(
        None,
        description="Why there is no position: no_dot_found (the net found none in "
        "this frame) or off_map (what it found is on no mapped road).",
    )
    position: PositionRead | None
    heading_deg: float | None = Field(description="Direction of travel, clockwise of north.")
    segment: str | None = Field(description="The map segment the car is on.")
    dist_along_m: float | None = Field(description="Distance along that segment.")
    confidence: float = Field(
        description="[0, 1]: how sure the net is of this frame's dot (the mean dot probability "
        "over the decoded disc); smoothed with ours4, the track's (the particles' weight within "
        "10 m of the position); for a PoseNet localizer, which regresses the pose, "
        "exp(-d / 10 m) with d the regressed position's distance to the nearest mapped road."
    )
    smoothed: bool = Field(description="Smoothed over the session's recent frames.")
    smoothing: Literal["none", "ours3", "ours4"] = Field(
        "none",
        description="How: none (no session), ours3 (projection and a line fit over the last "
        "seconds) or ours4 (a particle filter on the road graph; heading and segment are its "
        "road's).",
    )
    session: str | None
    frames_in_session: int
    t_s: float = Field(description="The frame's time as used (the client's, or the server's).")
    model: ServingModelRead
    map_version: int = Field(description="The active map version positions are on.")
    stale: bool


class TrajectoryPointRead(BaseModel):
    t_s: float = Field(description="Seconds ahead of the frame.")
    x_m: float = Field(description="Ahead of the car (car frame).")
    y_m: float = Field(description="Left of the car (car frame).")
    lat: float
    lon: float


class NavigateRead(BaseModel):
    localization: LocalizationRead
    route: RouteRead
    trajectory: list[TrajectoryPointRead] = Field(description="7 points, one per second.")
    speed_mps: list[float] = Field(description="Per second, from the trajectory.")
    steering_deg: list[float] = Field(
        description="Per second, the step's direction in the car frame, left positive."
    )
    past_frames: Literal["request", "session"] = Field(
        description="Where the 3 past frames came from."
    )
    model: ServingModelRead
    map_version: int
    stale: bool = Field(description="Either model learned an older map than the active one.")


class DrivesDeleted(BaseModel):
    """What DELETE /v1/devices/{device_id}/drives removed, and what it marked."""

    device_id: str
    drive_ids: list[str] = Field(description="The drives deleted.")
    blobs_deleted: int = Field(description="Uploaded files' blobs no remaining drive shares.")
    blobs_kept_shared: int = Field(
        description="Blobs kept: a drive that remains has a file with the same content."
    )
    annotations_deleted: int
    jobs_deleted: int
    objects_deleted: int = Field(
        description="Stored objects removed: blobs, frames, crops, labels, reports, plots."
    )
    maps_marked: list[str] = Field(description="Map version ids now marked needs_rebuild.")
    models_marked: list[str] = Field(
        description="Model version ids now listing these drives in trained_on_deleted_drives."
    )


class AuditEntryRead(BaseModel):
    """Who did what, to which object, when."""

    model_config = ConfigDict(from_attributes=True)

    id: str
    created_at: datetime
    actor_key_id: str | None = Field(description="The API key that acted.")
    actor_key_name: str | None = Field(description="That key's name, when it has one.")
    actor_role: str
    action: str = Field(description="e.g. key.create, model.promote, drive.delete.")
    target_type: str = Field(description="e.g. key, area, map, model, drive, device, fleet.")
    target_id: str | None
    detail: dict[str, Any]


class AuditPage(BaseModel):
    items: list[AuditEntryRead]
    next_cursor: str | None = Field(description="Pass as `cursor` for the next page; null at end.")


class FleetSettingsRead(BaseModel):
    """A fleet's settings."""

    fleet_id: str
    fleet_name: str
    blur_frames: bool = Field(
        description="Faces and number plates are blurred before a frame is kept for training."
    )


class FleetSettingsUpdate(BaseModel):
    """The settings to change; those left out keep their value."""

    model_config = ConfigDict(extra="forbid")

    blur_frames: bool | None = Field(
        None,
        description="false keeps frames as shot (an audited admin action); it applies to "
        "drives annotated from then on.",
    )
