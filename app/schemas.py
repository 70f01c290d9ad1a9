"""API models, kept apart from the tables: XCreate for input, XRead for output."""

import re
from datetime import datetime
from typing import Any, Literal, Self

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, field_validator, model_validator

from app.models import DriveState, FileKind, JobStatus, Role, UploadState

_LABEL_KEY = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class Intrinsics(BaseModel):
    model_config = ConfigDict(extra="forbid")

    fx_px: float = Field(gt=0, description="Focal length along x, pixels.")
    fy_px: float = Field(gt=0, description="Focal length along y, pixels.")
    cx_px: float = Field(ge=0, description="Principal point x, pixels.")
    cy_px: float = Field(ge=0, description="Principal point y, pixels.")


class Camera(BaseModel):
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


class DriveCreate(BaseModel):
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


class DrivePage(BaseModel):
    items: list[DriveRead]
    next_cursor: str | None = Field(description="Pass as `cursor` for the next page; null at end.")


class KeyCreate(BaseModel):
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
