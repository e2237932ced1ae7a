"""Service configuration: every knob is an environment variable with a documented default (README.md)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


class Settings(BaseSettings):
    """Settings read from the environment (names in ``validation_alias``)."""

    model_config = SettingsConfigDict(extra="ignore", populate_by_name=True)

    data_dir: Path = Field(Path("./data"), validation_alias="SYSID_DATA_DIR")
    redis_url: str | None = Field(None, validation_alias="REDIS_URL")
    port: int = Field(8000, validation_alias="SYSID_PORT")
    host: str = Field("127.0.0.1", validation_alias="SYSID_HOST")
    workers: int = Field(2, ge=0, validation_alias="SYSID_WORKERS")
    queue_name: str = Field("sysid", validation_alias="SYSID_QUEUE")

    # authentication: comma-separated API keys; empty = every route open (service/auth.py)
    api_keys: Annotated[tuple[str, ...], NoDecode] = Field((), validation_alias="SYSID_API_KEYS", repr=False)
    # hardening (README "Security and limits"): tenants, open mode, quotas, disk, retention
    api_keys_file: Path | None = Field(None, validation_alias="SYSID_API_KEYS_FILE")
    admin_tenants: Annotated[tuple[str, ...], NoDecode] = Field(
        ("admin",), validation_alias="SYSID_ADMIN_TENANTS"
    )
    allow_open: bool = Field(False, validation_alias="SYSID_ALLOW_OPEN")
    public_base_url: str | None = Field(None, validation_alias="SYSID_PUBLIC_BASE_URL")
    broker_dir: Path | None = Field(None, validation_alias="SYSID_BROKER_DIR")
    min_free_bytes: int = Field(256 * 1024 * 1024, ge=0, validation_alias="SYSID_MIN_FREE_BYTES")
    tmp_max_age_s: float = Field(3600.0, gt=0, validation_alias="SYSID_TMP_MAX_AGE_S")
    quota_stored_bytes: int = Field(10 * 1024**3, ge=0, validation_alias="SYSID_QUOTA_STORED_BYTES")
    quota_records: int = Field(10_000, ge=0, validation_alias="SYSID_QUOTA_RECORDS")
    quota_active_jobs: int = Field(1_000, ge=0, validation_alias="SYSID_QUOTA_ACTIVE_JOBS")
    rate_limit_rps: float = Field(100.0, ge=0, validation_alias="SYSID_RATE_LIMIT_RPS")
    rate_limit_burst: int = Field(200, ge=1, validation_alias="SYSID_RATE_LIMIT_BURST")
    max_queue_length: int = Field(10_000, ge=0, validation_alias="SYSID_MAX_QUEUE_LENGTH")

    # limits
    max_upload_bytes: int = Field(512 * 1024 * 1024, validation_alias="SYSID_MAX_UPLOAD_BYTES")
    max_json_body_bytes: int = Field(1024 * 1024, ge=0, validation_alias="SYSID_MAX_JSON_BODY_BYTES")
    max_samples: int = Field(10_000_000, validation_alias="SYSID_MAX_SAMPLES")
    max_channels: int = Field(256, validation_alias="SYSID_MAX_CHANNELS")
    max_order: int = Field(100, validation_alias="SYSID_MAX_ORDER")
    max_batch: int = Field(1000, validation_alias="SYSID_MAX_BATCH")
    time_tolerance: float = Field(0.01, gt=0, validation_alias="SYSID_TIME_TOLERANCE")
    # record ingest (service/ingest/): decompressed bytes of compressed containers (MCAP chunks, ...),
    # uploads parsed at once (more: 503 + Retry-After), metadata bounds
    max_decompressed_bytes: int = Field(256 * 1024**2, gt=0, validation_alias="SYSID_MAX_DECOMPRESSED_BYTES")
    max_concurrent_uploads: int = Field(4, ge=1, validation_alias="SYSID_MAX_CONCURRENT_UPLOADS")
    max_metadata_bytes: int = Field(64 * 1024, ge=0, validation_alias="SYSID_MAX_METADATA_BYTES")
    max_metadata_depth: int = Field(16, ge=1, validation_alias="SYSID_MAX_METADATA_DEPTH")

    # jobs and workers
    job_timeout_s: int = Field(900, validation_alias="SYSID_JOB_TIMEOUT_S")
    max_attempts: int = Field(3, ge=1, validation_alias="SYSID_MAX_ATTEMPTS")
    reaper_interval_s: float = Field(5.0, gt=0, validation_alias="SYSID_REAPER_INTERVAL_S")
    heartbeat_interval_s: int = Field(5, ge=1, validation_alias="SYSID_HEARTBEAT_INTERVAL_S")
    stale_after_s: float = Field(20.0, gt=0, validation_alias="SYSID_STALE_AFTER_S")
    worker_ttl_s: int = Field(60, ge=15, validation_alias="SYSID_WORKER_TTL_S")
    worker_warmup: bool = Field(True, validation_alias="SYSID_WORKER_WARMUP")
    # records an executor keeps in memory between jobs (worker/tasks.py RecordCache); 0 = none
    record_cache_bytes: int = Field(128 * 1024**2, ge=0, validation_alias="SYSID_RECORD_CACHE_BYTES")

    # webhooks (worker/webhooks.py): the default tenant's signing key until it rotates; empty = generated
    webhook_secret: str = Field("", validation_alias="SYSID_WEBHOOK_SECRET", repr=False)

    # retention (0 = keep until the client deletes it)
    job_retention_days: float = Field(30.0, ge=0, validation_alias="SYSID_JOB_RETENTION_DAYS")
    record_retention_days: float = Field(90.0, ge=0, validation_alias="SYSID_RECORD_RETENTION_DAYS")

    # development / tests only: registers the `sleep` kind (service/kinds/testing.py)
    test_kinds: bool = Field(False, validation_alias="SYSID_TEST_KINDS")

    @field_validator("admin_tenants", mode="before")
    @classmethod
    def _split_tenants(cls, value: Any) -> Any:
        return tuple(t.strip() for t in value.split(",") if t.strip()) if isinstance(value, str) else value

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_api_keys(cls, value: Any) -> Any:
        """``"k1,k2"`` (the environment's spelling) or a sequence -> the keys, blanks dropped."""
        if value is None:
            return ()
        items = value.split(",") if isinstance(value, str) else value
        if not isinstance(items, (list, tuple)):
            return value  # pydantic reports the wrong type
        keys = tuple(k for k in (k.strip() if isinstance(k, str) else k for k in items) if k != "")
        for k in keys:  # HTTP carries header values as latin-1 bytes: only printable ASCII round-trips
            if isinstance(k, str) and not (k.isascii() and k.isprintable() and " " not in k):
                raise ValueError("SYSID_API_KEYS: a key must be printable ASCII without spaces "
                                 "(e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')")
        return keys


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings (read once from the environment)."""
    return Settings()
