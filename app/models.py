"""ORM tables: fleets and keys, drives, their uploads and annotations, jobs, areas and their
map versions."""

import enum
import uuid
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    String,
    Text,
    UniqueConstraint,
    false,
    text,
    true,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

from app.db import Base


def new_id() -> str:
    return uuid.uuid4().hex


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """Aware UTC datetimes on every backend (SQLite has no time zones: store naive UTC)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime; navloc stores aware UTC times only")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Role(enum.StrEnum):
    device = "device"
    driver = "driver"
    admin = "admin"


class DriveState(enum.StrEnum):
    created = "created"
    uploading = "uploading"
    uploaded = "uploaded"
    annotating = "annotating"
    annotated = "annotated"
    failed = "failed"


class FileKind(enum.StrEnum):
    video = "video"
    gps = "gps"


class UploadState(enum.StrEnum):
    receiving = "receiving"
    complete = "complete"
    rejected = "rejected"
    terminated = "terminated"
    expired = "expired"


class JobStatus(enum.StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"
    dead = "dead"


FINISHED_JOB_STATES = frozenset(
    {JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled, JobStatus.dead}
)


class Fleet(Base):
    __tablename__ = "fleets"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    # Faces and number plates are blurred before any training frame is stored (issue 19 #6);
    # an admin may turn it off for the fleet, which the audit log records.
    blur_frames: Mapped[bool] = mapped_column(Boolean, default=True, server_default=true())
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ApiKey(Base):
    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    fleet_id: Mapped[str] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"), index=True)
    role: Mapped[str] = mapped_column(String(16))
    name: Mapped[str] = mapped_column(String(200), default="")
    # The public prefix finds the row; only a hash of the secret part is kept.
    prefix: Mapped[str] = mapped_column(String(16), unique=True)
    secret_sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    last_used_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)

    fleet: Mapped[Fleet] = relationship()


class Blob(Base):
    """Content-addressed bytes in the blob store; shared by every drive file with that hash."""

    __tablename__ = "blobs"

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    media_type: Mapped[str] = mapped_column(String(100))
    storage_key: Mapped[str] = mapped_column(String(300))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Drive(Base):
    __tablename__ = "drives"
    __table_args__ = (Index("ix_drives_fleet_created", "fleet_id", "created_at", "id"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    fleet_id: Mapped[str] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"))
    device_id: Mapped[str] = mapped_column(String(200), index=True)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime)
    # The client's own UTC offset at the start, kept so local times can be shown back.
    started_at_utcoffset_min: Mapped[int] = mapped_column(default=0)
    camera: Mapped[dict[str, Any]] = mapped_column(JSON)
    labels: Mapped[dict[str, str]] = mapped_column(JSON, default=dict)
    state: Mapped[str] = mapped_column(String(20), default=DriveState.created.value, index=True)
    track_sha256: Mapped[str | None] = mapped_column(ForeignKey("blobs.sha256"), nullable=True)
    track_points: Mapped[int | None] = mapped_column(nullable=True)
    track_source: Mapped[str | None] = mapped_column(String(20), nullable=True)
    # Summary of the latest annotation (job, clock offset, counts) or why it failed.
    annotation: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)

    files: Mapped[list["DriveFile"]] = relationship(
        back_populates="drive", cascade="all, delete-orphan", order_by="DriveFile.created_at"
    )
    uploads: Mapped[list["Upload"]] = relationship(
        back_populates="drive", cascade="all, delete-orphan", order_by="Upload.created_at"
    )


class DriveFile(Base):
    __tablename__ = "drive_files"
    __table_args__ = (UniqueConstraint("drive_id", "kind", "blob_sha256"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    drive_id: Mapped[str] = mapped_column(ForeignKey("drives.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(10))
    filename: Mapped[str] = mapped_column(String(255))
    blob_sha256: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"), index=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    media_type: Mapped[str] = mapped_column(String(100))
    # Probe result for a video, or a GPS summary (format, points, time span).
    info: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    drive: Mapped[Drive] = relationship(back_populates="files")


class DriveAnnotation(Base):
    """One stored annotation of a drive: where its frames and labels are, and their shape.

    A re-annotation adds version n+1 and never rewrites n, so a model trained on version n
    still names the frames it read (issue 14). The keys are storage keys: `frames_key` is the
    prefix under which the frames folder's files lie (`<frames_key>/meta.json`, ...).
    """

    __tablename__ = "drive_annotations"
    __table_args__ = (UniqueConstraint("drive_id", "version"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    drive_id: Mapped[str] = mapped_column(ForeignKey("drives.id", ondelete="CASCADE"), index=True)
    version: Mapped[int] = mapped_column()  # 1, 2, ... per drive
    job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    frames_key: Mapped[str] = mapped_column(String(300))
    labels_key: Mapped[str] = mapped_column(String(300))
    labels_sha256: Mapped[str] = mapped_column(String(64))
    report_key: Mapped[str] = mapped_column(String(300))
    frame_count: Mapped[int] = mapped_column()
    sample_fps: Mapped[float] = mapped_column(Float)
    # {"rgb_px": [[w, h], ...], "gray_px": [w, h]}: the stored resolutions of the frames.
    sizes: Mapped[dict[str, Any]] = mapped_column(JSON)
    # The annotate step's input key (sha256 of config + video + track) and its config.
    input_key: Mapped[str] = mapped_column(String(64))
    config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Upload(Base):
    """One tus upload; its bytes grow in the upload dir until complete, then move to a Blob."""

    __tablename__ = "uploads"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    fleet_id: Mapped[str] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"), index=True)
    drive_id: Mapped[str] = mapped_column(ForeignKey("drives.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(10))
    filename: Mapped[str] = mapped_column(String(255))
    sha256: Mapped[str] = mapped_column(String(64))
    length_bytes: Mapped[int] = mapped_column(BigInteger)
    offset_bytes: Mapped[int] = mapped_column(BigInteger, default=0)
    state: Mapped[str] = mapped_column(String(20), default=UploadState.receiving.value, index=True)
    error: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    meta: Mapped[dict[str, str]] = mapped_column(JSON, default=dict)
    drive_file_id: Mapped[str | None] = mapped_column(
        ForeignKey("drive_files.id", ondelete="SET NULL"), nullable=True
    )
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime, index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)

    drive: Mapped[Drive] = relationship(back_populates="uploads")


class Job(Base):
    """A background job. This row is the truth; Celery only delivers its id (DESIGN.md #7).

    Two partial unique indexes let the database itself enforce the debounce of a
    `concurrency_key`: at most one job runs and at most one waits per key.
    """

    __tablename__ = "jobs"
    __table_args__ = (
        UniqueConstraint("fleet_id", "idempotency_key"),
        Index("ix_jobs_fleet_created", "fleet_id", "created_at", "id"),
        Index(
            "uq_jobs_running_concurrency_key",
            "concurrency_key",
            unique=True,
            sqlite_where=text("status = 'running' AND concurrency_key IS NOT NULL"),
            postgresql_where=text("status = 'running' AND concurrency_key IS NOT NULL"),
        ),
        Index(
            "uq_jobs_queued_concurrency_key",
            "concurrency_key",
            unique=True,
            sqlite_where=text("status = 'queued' AND concurrency_key IS NOT NULL"),
            postgresql_where=text("status = 'queued' AND concurrency_key IS NOT NULL"),
        ),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    fleet_id: Mapped[str] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(64), index=True)
    queue: Mapped[str] = mapped_column(String(16), default="cpu")
    payload: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.queued.value, index=True)
    attempts: Mapped[int] = mapped_column(default=0)
    max_attempts: Mapped[int] = mapped_column(default=3)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    concurrency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    parent_id: Mapped[str | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True, index=True
    )
    drive_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    worker_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    dispatched_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    dispatches: Mapped[int] = mapped_column(default=0)
    not_before: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    progress_message: Mapped[str] = mapped_column(String(500), default="")
    log_tail: Mapped[str] = mapped_column(Text, default="")
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)


class JobArtifact(Base):
    """An output a job wrote, keyed by (job, name) so a re-run never duplicates it."""

    __tablename__ = "job_artifacts"
    __table_args__ = (UniqueConstraint("job_id", "name"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    storage_key: Mapped[str] = mapped_column(String(300))
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class NodeStatus(enum.StrEnum):
    accepted = "accepted"  # used by map builds: given by an admin or an accepted proposal
    proposed = "proposed"  # found in the tracks by the last map build, awaiting the admin


class Area(Base):
    """One map: a bounding box of the world with its own local metric frame (issue 6)."""

    __tablename__ = "areas"
    __table_args__ = (UniqueConstraint("fleet_id", "name"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    fleet_id: Mapped[str] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(100))
    # The local frame's origin (transverse Mercator centred here, ml.geo.LocalFrame).
    origin_lat: Mapped[float] = mapped_column(Float)
    origin_lon: Mapped[float] = mapped_column(Float)
    min_lat: Mapped[float] = mapped_column(Float)
    min_lon: Mapped[float] = mapped_column(Float)
    max_lat: Mapped[float] = mapped_column(Float)
    max_lon: Mapped[float] = mapped_column(Float)
    # A finished build becomes the active map by itself; off, an admin activates each one.
    auto_activate: Mapped[bool] = mapped_column(Boolean, default=True)
    # Node ids handed out so far, so a deleted node's id is never reused for another place.
    next_node_number: Mapped[int] = mapped_column(default=1)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    nodes: Mapped[list["AreaNode"]] = relationship(
        back_populates="area", cascade="all, delete-orphan", order_by="AreaNode.node_id"
    )


class AreaNode(Base):
    """An intersection: centre and radius (paper § Analytical Map Representation)."""

    __tablename__ = "area_nodes"
    __table_args__ = (UniqueConstraint("area_id", "node_id"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    area_id: Mapped[str] = mapped_column(ForeignKey("areas.id", ondelete="CASCADE"), index=True)
    node_id: Mapped[str] = mapped_column(String(64))  # stable across rebuilds
    lat: Mapped[float] = mapped_column(Float)
    lon: Mapped[float] = mapped_column(Float)
    radius_m: Mapped[float] = mapped_column(Float)
    status: Mapped[str] = mapped_column(String(16), default=NodeStatus.accepted.value)
    source: Mapped[str] = mapped_column(String(16), default="admin")  # admin | proposed
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)

    area: Mapped[Area] = relationship(back_populates="nodes")


class MapVersion(Base):
    """An immutable built map; its documents are blobs named in `files`. One active per area."""

    __tablename__ = "map_versions"
    __table_args__ = (
        UniqueConstraint("area_id", "version"),
        Index(
            "uq_map_versions_active_area",
            "area_id",
            unique=True,
            sqlite_where=text("active"),
            postgresql_where=text("active"),
        ),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    area_id: Mapped[str] = mapped_column(ForeignKey("areas.id", ondelete="CASCADE"), index=True)
    fleet_id: Mapped[str] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"), index=True)
    version: Mapped[int] = mapped_column()
    active: Mapped[bool] = mapped_column(Boolean, default=False)
    job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    # Hash of what went in (tracks, nodes, config): a rebuild of the same inputs is a no-op.
    input_sha256: Mapped[str] = mapped_column(String(64), index=True)
    node_source: Mapped[str] = mapped_column(String(16))  # accepted | proposed
    stats: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # name -> {storage_key, sha256, size_bytes, media_type}
    files: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    drive_ids: Mapped[list[str]] = mapped_column(JSON, default=list)
    # Set when a drive it was built from is deleted (issue 19 #7): the version stays (models
    # name it) but its roads may rest on data that is gone; the next build drops the drive.
    needs_rebuild: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    rebuild_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    activated_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class ModelState(enum.StrEnum):
    training = "training"
    candidate = "candidate"
    active = "active"
    retired = "retired"
    failed = "failed"


class ModelVersion(Base):
    """A trained net of an area, tied to the map version it learned (issue 17).

    Immutable once trained except for its state and evaluation; at most one active per
    (area, kind), enforced by the partial unique index.
    """

    __tablename__ = "model_versions"
    __table_args__ = (
        UniqueConstraint("area_id", "kind", "version"),
        Index(
            "uq_model_versions_active_area_kind",
            "area_id",
            "kind",
            unique=True,
            sqlite_where=text("state = 'active'"),
            postgresql_where=text("state = 'active'"),
        ),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    fleet_id: Mapped[str] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"), index=True)
    area_id: Mapped[str] = mapped_column(ForeignKey("areas.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(16))  # localizer | navigator
    config_name: Mapped[str] = mapped_column(String(100))
    version: Mapped[int] = mapped_column()  # 1, 2, ... per (area, kind)
    state: Mapped[str] = mapped_column(String(16), default=ModelState.training.value, index=True)
    map_version_id: Mapped[str | None] = mapped_column(
        ForeignKey("map_versions.id", ondelete="SET NULL"), nullable=True
    )
    map_version: Mapped[int] = mapped_column()  # the map version number it learned
    # What the training job runs: TrainConfig fields, kept so a retrain can repeat it.
    train_config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    train_job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    eval_job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    drive_ids: Mapped[list[str]] = mapped_column(JSON, default=list)
    # The drive_ids since deleted (issue 19 #7): the weights still carry what they learned.
    trained_on_deleted_drives: Mapped[list[str]] = mapped_column(
        JSON, default=list, server_default=text("'[]'")
    )
    # drive id -> {"split": train|test, "labels_sha256": ..., "labels_source": gps|map}
    annotation_versions: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # name (checkpoint, onnx, config, metrics) -> {storage_key, sha256, size_bytes, media_type}
    files: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)  # training's own
    # Shadow evaluation: the candidate and the then-active model on the same held-out drives.
    evaluation: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    # The model this one replaced when promoted: where a rollback goes back to.
    previous_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_by: Mapped[str | None] = mapped_column(String(32), nullable=True)  # api key id
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    promoted_by: Mapped[str | None] = mapped_column(String(32), nullable=True)
    promoted_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)


class AuditEntry(Base):
    """One admin action of a fleet: who (key and role), what (action on a target), when.

    Written in the transaction of the action it records (app/audit.py), so an action that
    fails leaves no entry. actor_key_id is a plain id, not a foreign key: the entry must
    outlive whatever it names.
    """

    __tablename__ = "audit_log"
    __table_args__ = (Index("ix_audit_log_fleet_created", "fleet_id", "created_at", "id"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    fleet_id: Mapped[str] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"))
    actor_key_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    actor_role: Mapped[str] = mapped_column(String(16))
    action: Mapped[str] = mapped_column(String(64))  # e.g. key.create, drive.delete
    target_type: Mapped[str] = mapped_column(String(32))  # e.g. key, drive, model, fleet
    target_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    detail: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
