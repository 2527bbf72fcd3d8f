"""Service configuration: every setting is an ``ECOLEAF_*`` environment variable (or a ``.env`` entry).

Nothing is read at import time; call :func:`get_settings` (cached) where a setting is needed, and
``get_settings.cache_clear()`` in tests after changing the environment.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_SECRET_KEY = "change-me-development-only"
MIB = 1024 * 1024


class Settings(BaseSettings):
    """Runtime settings of the ecoleaf service (env prefix ``ECOLEAF_``)."""

    model_config = SettingsConfigDict(env_prefix="ECOLEAF_", env_file=".env", extra="ignore")

    env: Literal["development", "production"] = Field(
        "development", description="development allows the default secret; production refuses it."
    )
    data_dir: Path = Field(
        Path("./var"), description="Root of the SQLite file, the blob store and Parquet traces."
    )
    database_url: str | None = Field(
        None, description="SQLAlchemy URL; default sqlite:///<data_dir>/ecoleaf.db (WAL mode)."
    )
    secret_key: str = Field(
        DEFAULT_SECRET_KEY, description="Secret for signing sessions; must be set in production."
    )
    metrics_token: str | None = Field(
        None,
        description="When set, GET /metrics answers only a request with `Authorization: Bearer <this token>` "
        "(Prometheus' `authorization` scrape setting); unset, it is open like the health checks.",
    )
    max_upload_bytes: int = Field(200 * MIB, gt=0, description="Largest accepted request body [bytes].")
    max_inflated_bytes: int = Field(
        1024 * MIB, gt=0, description="Largest accepted size of a gzip upload once decompressed [bytes]."
    )
    rate_limit_per_minute: int = Field(
        120, ge=0, description="Requests per minute allowed for one API token (0 disables the limit)."
    )
    rate_limit_backend: Literal["memory", "redis"] = Field(
        "memory",
        description="Where the rate limit counts: this process, or Redis at redis_url (shared by all).",
    )
    workers: int = Field(1, ge=0, description="In-process job threads of the local executor (0: none).")
    job_backend: Literal["local", "celery"] = Field("local", description="Where jobs run: threads or Celery.")
    gc_freeze: bool = Field(
        True,
        description="At the end of start-up (the API's lifespan, `ecoleaf worker`), collect once and move every "
        "object made so far to the collector's permanent generation (gc.freeze): a full collection then scans "
        "only what requests and jobs made since, not the ~300,000 objects of the imported stack (225 ms a time, "
        "the GET p99's spikes).",
    )
    worker_nice: int = Field(
        10,
        ge=0,
        le=19,
        description="How much `ecoleaf worker` lowers its CPU priority (os.nice) when it starts: scoring is "
        "background work, the API's requests on the same host go first (0: unchanged).",
    )
    worker_sched_idle: bool = Field(
        True,
        description="`ecoleaf worker` runs under Linux's SCHED_IDLE policy (where the OS has it): its jobs take "
        "the CPU only when nothing of normal priority on the host wants it, so a request is never slowed by a "
        "scoring job on its core (bench/pipeline.py: GET p99 while both cores score 88-90 ms against 120-126 ms "
        "niced). A host whose normal work saturates every core leaves the jobs waiting; false: only the nice.",
    )
    jobs_inline: bool = Field(
        False, description="Run each job synchronously when it is enqueued (tests, single-shot scripts)."
    )
    redis_url: str = Field("redis://127.0.0.1:6379/0", description="Celery broker and result backend.")
    job_max_attempts: int = Field(
        3,
        ge=1,
        description="A job whose worker died this many times while running it (killed, out of memory) is failed "
        "instead of re-queued; a job whose handler raises fails at once (its error is not transient).",
    )
    job_lease_s: float = Field(
        60.0,
        gt=0,
        description="A running job whose worker has not renewed its lease for this long is re-queued [s] (the "
        "worker died); a live worker renews it every third of it.",
    )
    gc_blobs_interval_s: float = Field(
        86400.0,
        ge=0,
        allow_inf_nan=False,
        description="How often the job runner sweeps orphan blobs, traces and temporary files [s] (0: never; "
        "`ecoleaf gc-blobs` still works).",
    )
    gc_blobs_grace_s: float = Field(
        3600.0,
        ge=0,
        allow_inf_nan=False,
        description="The scheduled sweep removes only files last modified longer ago than this [s], so an "
        "upload in flight is never swept.",
    )
    cookie_secure: bool | None = Field(
        None, description="Send cookies with Secure (HTTPS only); default: on unless env is development."
    )
    session_hours: float = Field(
        12.0, gt=0, description="A browser session ends this long after its last use [h] (sliding)."
    )
    session_max_hours: float = Field(
        7 * 24.0, gt=0, description="A browser session ends at the latest this long after sign-in [h]."
    )
    login_attempts_per_minute: int = Field(
        10, ge=0, description="Sign-in attempts allowed per client address per minute (0 disables)."
    )
    login_max_failures: int = Field(
        5, ge=1, description="Consecutive wrong passwords after which an account is locked."
    )
    login_lockout_minutes: float = Field(
        15.0, gt=0, description="How long a locked account refuses every sign-in [min]."
    )
    # streaming and live leaves (docs/api.md "Streaming", docs/operations.md "Live trips")
    stream_max_batch_bytes: int = Field(
        8 * MIB,
        gt=0,
        description="Largest stream batch, on the wire and once decompressed [bytes]; 413 beyond.",
    )
    stream_idle_timeout_s: float = Field(
        120.0, gt=0, description="A live trip closes when no new sample arrived for this long [s]."
    )
    stream_engine_off_s: float = Field(
        180.0, gt=0, description="A live trip closes when its samples show rpm 0 at standstill this long [s]."
    )
    live_backend: Literal["database", "redis"] = Field(
        "database",
        description="How live events reach the SSE clients of every API process: polling the database, or "
        "Redis pub/sub at redis_url.",
    )
    live_poll_s: float = Field(0.25, gt=0, description="How often an API process polls for live events [s].")
    live_sweep_s: float = Field(
        5.0, ge=0, description="How often an API process closes idle live trips [s] (0: never, tests)."
    )
    live_max_minute_age_s: float = Field(
        600.0,
        ge=0,
        description="A minute is scored live only if it ended less than this long ago [s]; older ones (a backlog, "
        "a replayed log) wait for the whole-trip score.",
    )
    live_event_retention_s: float = Field(
        86400.0, gt=0, description="Live events older than this are deleted by the sweeper [s]."
    )
    calibration_min_new_minutes: float = Field(
        0.0,
        ge=0,
        description="A vehicle is recalibrated (a calibrate_vehicle job) once a trip of it is scored and its trips "
        "uploaded since its active calibration hold this many minutes [min]; 0 (the default until issue 10's "
        "replay and mismatch targets are met): only on request (POST /api/v1/vehicles/{id}/calibration).",
    )
    calibration_max_hours: float = Field(
        100.0,
        gt=0,
        description="A vehicle calibration uses its newest scored trips up to this many hours of driving [h].",
    )
    calibration_self_calibrate: bool = Field(
        False,
        description="Score a trip of a vehicle without an active calibration with a calibration fitted on the "
        "trip itself (minutes provisional); false (the default, as `ecoleaf score` without --self-calibrate): the "
        "vehicle's profile and the fleet's fuel model.",
    )

    @model_validator(mode="after")
    def _refuse_default_secret_in_production(self) -> Settings:
        if self.env == "production" and self.secret_key == DEFAULT_SECRET_KEY:
            raise ValueError(
                "ECOLEAF_SECRET_KEY must be set to a non-default value when ECOLEAF_ENV=production"
            )
        if self.env == "production" and len(self.secret_key) < 16:
            raise ValueError("ECOLEAF_SECRET_KEY must be at least 16 characters in production")
        return self

    @property
    def secure_cookies(self) -> bool:
        """Whether cookies carry ``Secure``: ``cookie_secure`` if set, else everywhere but development."""
        return self.cookie_secure if self.cookie_secure is not None else self.env != "development"

    @property
    def sqlalchemy_url(self) -> str:
        """The database URL actually used (the SQLite default resolved under ``data_dir``)."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'ecoleaf.db').resolve()}"

    @property
    def blob_dir(self) -> Path:
        """Content-addressed store of raw uploads."""
        return self.data_dir / "blobs"

    @property
    def trace_dir(self) -> Path:
        """Canonical traces as Parquet, one file per trip."""
        return self.data_dir / "traces"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read from the environment once."""
    return Settings()


def freeze_start_up_objects() -> None:
    """``gc.collect()`` then ``gc.freeze()`` (settings ``gc_freeze``): the objects of the imported stack and the
    start-up leave the cyclic collector's generations, so its full collections stay short in a serving process."""
    import gc

    gc.collect()
    gc.freeze()
