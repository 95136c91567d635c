"""The service's settings, in one place: environment variables ``HANDEYE_*`` (or a ``.env`` file).

The API, the worker and the CLI's ``serve`` / ``worker`` / ``db upgrade`` all read them through
:func:`get_settings`. Logging is configured here too, so every process writes the same structured
lines (JSON, one object a line) carrying the job id when there is one.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from functools import lru_cache
from pathlib import Path

import redis.connection
from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HANDEYE_", env_file=".env", extra="ignore")

    data_dir: Path = Field(
        Path("./data"), description="holds the SQLite database (artifacts are rows in the database)"
    )
    database_url: str = Field(
        "", description="SQLAlchemy URL; empty means a SQLite file in the data directory"
    )
    redis_url: str = "redis://127.0.0.1:6379/0"
    queue_name: str = Field("handeye", description="RQ queue the API fills and workers drain")
    # repr=False: printing or logging the settings object never shows the key.
    api_key: str | None = Field(
        None,
        repr=False,
        description="if set, mutating endpoints and downloads require it in the X-API-Key header "
        "(and /predict and /act too with HANDEYE_PREDICT_REQUIRES_KEY)",
    )
    redis_timeout_s: float = Field(
        5.0, gt=0, description="the API gives up on a Redis command after this (then 503)"
    )
    retry_after_s: int = Field(
        10, ge=1, description="Retry-After of a 503 (Redis down) or 429 (queue full) answer"
    )

    # Budget ceilings a job spec may ask for; a spec above them is refused with 422.
    max_episodes: int = Field(1 << 20, ge=1)
    max_seconds: float = Field(24 * 3600.0, gt=0)
    max_eval_episodes: int = Field(100_000, ge=1)
    # Admission limits: a request past them is refused with the limit's name and value.
    max_body_bytes: int = Field(1 << 20, ge=1024, description="largest request body accepted (413)")
    max_queued_jobs: int = Field(1000, ge=1, description="queued jobs beyond which POST /jobs is 429")

    # RQ's hard timeout is the training budget plus room for start-up, evaluation and recording.
    job_timeout_margin_s: float = Field(600.0, ge=0)
    job_timeout_per_eval_episode_s: float = Field(0.05, ge=0)

    # A running job's worker writes a heartbeat every heartbeat_s; the reaper (in every worker and
    # API process, every reaper_interval_s) fails or retries jobs silent for heartbeat_timeout_s.
    heartbeat_s: float = Field(5.0, gt=0)
    heartbeat_timeout_s: float = Field(60.0, gt=0)
    reaper_interval_s: float = Field(15.0, gt=0)
    # A trained model the database cannot take (outage, read-only file) is retried this long, then
    # kept in data_dir/pending/ and registered by its worker once the database is back.
    registration_retry_s: float = Field(
        60.0, ge=0, description="seconds a worker retries registering a model before keeping it on disk"
    )

    recorded_episodes: int = Field(
        20, ge=1, le=1000, description="evaluation episodes written to each job's MCAP"
    )
    # After training, the worker fits T_base_cam from this many policy episodes (physics sim) and
    # checks it by touching this many new targets; the report is stored with the model.
    calibration_targets: int = Field(
        200, ge=3, le=10_000, description="policy episodes (point pairs) of a model's calibration"
    )
    calibration_touches: int = Field(
        100, ge=1, le=10_000, description="touch-test targets checking a model's calibration"
    )
    predict_cache_models: int = Field(8, ge=1, description="policies kept loaded for /predict")
    # A policy in that cache was loaded from bytes whose sha256 was checked; the stored bytes can
    # still be altered afterwards. Re-reading and re-hashing them costs 0.4 ms (SQLite) to 2-3 ms
    # (PostgreSQL) for a 280 kB policy, so it is done at most this often per model, not per request.
    weights_recheck_s: float = Field(
        1.0,
        ge=0,
        description="a model /predict or /act serves has its registry row and stored weights "
        "re-read, and their sha256 re-checked, at most this often (0: on every request); weights "
        "altered in storage are refused (500) at the first request after this window",
    )
    predict_requires_key: bool = Field(
        False,
        description="with HANDEYE_API_KEY set, GET/POST /predict and POST /models/{id}/act need "
        "it in X-API-Key too (401 without); by default they stay open like the other reads",
    )
    # Per-client limits of /predict and /act (each request runs closed-loop episodes: CPU). A
    # client is its X-API-Key when that is the service's key, else its IP address. Unset or 0: off.
    predict_rate_per_s: float | None = Field(
        None,
        ge=0,
        description="requests a second one client may make to /predict and /act (a token bucket "
        "holding one second's worth, at least 1); beyond it 429 with Retry-After. Unset or 0: no "
        "limit",
    )
    predict_concurrency: int | None = Field(
        None,
        ge=0,
        description="requests one client may have in flight on /predict and /act at once; one "
        "more is 429 with Retry-After at once (not queued). Unset or 0: no limit",
    )
    predict_max_targets: int = Field(256, ge=1, description="targets one POST /predict may carry")
    # POST /calibrations: the fit, its bootstrap and the stored record grow with the samples (a
    # body of 10,000 samples is about 1.5 MB, so HANDEYE_MAX_BODY_BYTES may bind first).
    calibration_max_samples: int = Field(
        10_000, ge=3, description="samples one POST /calibrations may carry (422 beyond)"
    )
    # The most one request's computation may take (the calibration routes' fits, bootstraps,
    # plans and checks): past it the work stops and the answer is a 503 naming this setting. A
    # request at the sample limit takes a few seconds on 2 cores (docs/operations.md).
    request_work_s: float = Field(
        60.0, gt=0, description="seconds one calibration request may compute before it is stopped (503)"
    )
    # A calibration fitted without the arm's own kinematics allows for an arm this far from its
    # nominal DH (services/calibration/arm_allowance.py): an uncalibrated UR's factory deltas are
    # millimetres on a and d and hundredths of a degree on the joint zeros. 0 and 0: no allowance.
    arm_length_uncertainty_mm: float = Field(
        2.0, ge=0, le=50, description="each DH a and d of an arm without its kinematics, +- mm"
    )
    arm_zero_uncertainty_deg: float = Field(
        0.05, ge=0, le=5, description="each joint zero of an arm without its kinematics, +- degrees"
    )

    log_level: str = "INFO"
    sqlite_busy_timeout_s: float = Field(30.0, gt=0)

    @field_validator("redis_url")
    @classmethod
    def _a_redis_url(cls, value: str) -> str:
        """A malformed URL is named at start-up, not found by /healthz's first call (a 500 then)."""
        try:
            redis.connection.parse_url(value)
        except ValueError as exc:  # redis-py names the scheme or the part it cannot read
            raise ValueError(f"not a Redis URL ({exc}), e.g. redis://127.0.0.1:6379/0") from None
        return value

    @field_validator("predict_rate_per_s", "predict_concurrency", mode="before")
    @classmethod
    def _empty_is_unset(cls, value: object) -> object:
        return None if value == "" else value  # compose passes an unset variable through as ""

    @model_validator(mode="after")
    def _defaults(self) -> Settings:
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'handeye.sqlite3').resolve()}"
        if not self.api_key:  # compose passes an unset variable through as ""
            self.api_key = None
        return self

    def job_timeout_s(self, max_seconds: float, eval_episodes: int) -> int:
        # A calibration target is one more episode and a touch one movej: each gets an
        # evaluation episode's allowance, as the recorded episodes do.
        episodes = (
            eval_episodes + self.recorded_episodes + self.calibration_targets + self.calibration_touches
        )
        return int(max_seconds + self.job_timeout_margin_s + self.job_timeout_per_eval_episode_s * episodes)


@lru_cache
def get_settings() -> Settings:
    return Settings()


# Attributes every LogRecord has; anything else was passed with ``extra=`` and is logged as a field.
_STANDARD_ATTRS = set(logging.makeLogRecord({}).__dict__) | {"message", "asctime"}


class JsonLines(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        line = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        line |= {k: v for k, v in record.__dict__.items() if k not in _STANDARD_ATTRS}
        if record.exc_info:
            line["exc"] = self.formatException(record.exc_info)
        return json.dumps(line, default=str)


def configure_logging(settings: Settings) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLines())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(settings.log_level.upper())
