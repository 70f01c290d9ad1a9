"""One Settings object for the whole service (env prefix NAVLOC_).

The embedded default keeps everything under ./var: the SQLite file, blobs and partial uploads,
so `navloc serve` needs no server installed.
"""

from functools import cached_property
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

GIB = 1024**3


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="NAVLOC_", env_file=".env", extra="ignore")

    data_dir: Path = Field(Path("var"), description="Root of every embedded-default path.")
    database_url: str = Field(
        "", description="SQLAlchemy URL; empty means SQLite at <data_dir>/navloc.db."
    )
    storage_url: str = Field(
        "",
        description="Blob store: file:///path or s3://bucket/prefix (default <data_dir>/blobs).",
    )
    s3_endpoint_url: str = Field(
        "", description="S3-compatible endpoint (MinIO, Ceph); empty means AWS S3."
    )
    s3_region: str = Field("us-east-1", description="S3 region.")
    s3_access_key_id: str = Field(
        "", description="S3 access key id; empty: boto3's chain (AWS_ACCESS_KEY_ID, roles)."
    )
    s3_secret_access_key: SecretStr = Field(
        SecretStr(""), description="S3 secret; empty: boto3's chain (AWS_SECRET_ACCESS_KEY)."
    )
    upload_dir: Path | None = Field(
        None, description="Partial tus uploads (default <data_dir>/uploads); local disk."
    )
    host: str = Field("127.0.0.1", description="`navloc serve` bind address.")
    port: int = Field(8000, description="`navloc serve` port.")
    tus_max_size_bytes: int = Field(8 * GIB, description="Tus-Max-Size: largest upload accepted.")
    upload_expiry_s: int = Field(
        24 * 3600, description="An unfinished upload expires this long after its last PATCH."
    )
    sweep_interval_s: float = Field(
        60.0, description="How often the server sweeps expired partial uploads."
    )
    gps_max_size_bytes: int = Field(
        256 * 1024**2, description="GPS files larger than this are refused at creation."
    )
    max_patch_bytes: int = Field(
        0, description="Largest body of one PATCH (0: unlimited up to Upload-Length)."
    )
    video_max_width_px: int = Field(3840, description="Videos wider than this are refused.")
    video_max_height_px: int = Field(2160, description="Videos taller than this are refused.")
    video_max_duration_s: float = Field(
        3 * 3600, description="Videos longer than this are refused."
    )
    probe_timeout_s: float = Field(60.0, description="Wall-clock limit of one video probe.")
    probe_memory_mb: int = Field(1024, description="Address-space limit of the probe process.")
    cors_origins: list[str] = Field(
        default_factory=list, description="Browser origins allowed to call the API (tus-js-client)."
    )
    log_level: str = Field("info", description="Log level of the service.")
    job_modules: list[str] = Field(
        default_factory=list,
        description="Extra modules a worker imports to register more job kinds (JSON list), "
        "e.g. a plugin's handlers; the built-in kinds are always registered.",
    )
    broker_url: str = Field(
        "",
        description="Celery broker: redis://..., amqp://...; empty means kombu's filesystem "
        "transport under <data_dir>/broker (no server).",
    )
    job_lease_s: float = Field(
        30.0, description="A running job's lease; a worker silent this long has lost it."
    )
    job_heartbeat_s: float = Field(
        2.0, description="How often a worker renews its lease and reads cancel requests."
    )
    job_sweep_interval_s: float = Field(
        5.0, description="How often the sweeper requeues lost jobs and re-sends lost messages."
    )
    job_redispatch_after_s: float = Field(
        30.0, description="A queued job no worker took for this long is sent again."
    )
    job_max_attempts: int = Field(3, description="Default attempts before a job is dead.")
    job_retry_backoff_s: float = Field(
        2.0, description="Delay before a failed attempt runs again (doubles each attempt)."
    )

    cache_url: str = Field(
        "",
        description="Redis URL for driver sessions (/v1/localize smoothing, /v1/navigate "
        "history), shared by every API worker; empty: in-process (one worker).",
    )
    # onnxruntime by default: on the served nets its forward pass took several times less CPU
    # and wall time than torch's on the same inputs, the same within 1e-4 (bench/serve.py;
    # bench/results/serve.json, "backends"); tests/app/test_inference_backends.py holds both.
    inference_backend: str = Field(
        "onnx", description="How the API runs models: onnx (onnxruntime), or torch."
    )
    # Per-key rate limits (app/ratelimit.py), in Redis when cache_url is set. Generous: a phone
    # streaming 10 frames/s, or uploading 256 KiB chunks at 100 Mbit/s, is never refused.
    rate_upload_per_min: float = Field(
        3000.0,
        description="Upload requests (POST /v1/drives, tus POST/PATCH) one key may make per "
        "minute, sustained; 0 turns the limit off.",
    )
    rate_upload_burst: int = Field(
        500, description="Upload requests one key may make at once before the sustained rate."
    )
    rate_infer_per_s: float = Field(
        20.0,
        description="Inference requests (/v1/localize, /v1/navigate, stream frames) one key "
        "may make per second, sustained; 0 turns the limit off.",
    )
    rate_infer_burst: int = Field(
        40, description="Inference requests one key may make at once before the sustained rate."
    )

    @field_validator("tus_max_size_bytes", "upload_expiry_s")
    @classmethod
    def _positive(cls, value: int) -> int:
        if value <= 0:
            raise ValueError("must be > 0")
        return value

    @field_validator("rate_upload_per_min", "rate_infer_per_s")
    @classmethod
    def _rate(cls, value: float) -> float:
        if value < 0:
            raise ValueError("must be >= 0 (0: no limit)")
        return value

    @field_validator("rate_upload_burst", "rate_infer_burst")
    @classmethod
    def _burst(cls, value: int) -> int:
        if value < 1:
            raise ValueError("must be >= 1")
        return value

    @field_validator("inference_backend")
    @classmethod
    def _backend(cls, value: str) -> str:
        if value not in ("torch", "onnx"):
            raise ValueError("must be torch or onnx")
        return value

    @cached_property
    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'navloc.db').resolve()}"

    @cached_property
    def resolved_storage_url(self) -> str:
        return self.storage_url or (self.data_dir / "blobs").resolve().as_uri()

    @cached_property
    def resolved_broker_dir(self) -> Path:
        return (self.data_dir / "broker").resolve()

    @cached_property
    def resolved_upload_dir(self) -> Path:
        return (self.upload_dir or self.data_dir / "uploads").resolve()


def get_settings() -> Settings:
    return Settings()
