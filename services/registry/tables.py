"""The registry's tables: jobs, the models they produce, each job's artifacts (MCAP, PNG), the
calibrations clients fitted from samples of their own robots, and experiments (grids of jobs) with
their figures as drawn.

The schema is created only by the Alembic migrations in ``migrations/``; these mappings must match
them (a test compares the two). Large payloads (weights, recordings) live in the database as blobs,
so any API replica that reaches the database can serve any model; they are deferred so listing rows
never reads them.
"""

from __future__ import annotations

import secrets
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def new_id() -> str:
    """128 bits from the operating system's CSPRNG: ids are not guessable, and knowing some ids
    reveals nothing of any other (no counter, no clock in them)."""
    return secrets.token_hex(16)


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator):
    """Stored as naive UTC on every backend (SQLite has no time zones); read back as aware UTC."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to the registry; use an aware UTC time")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


class JobStatus(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


FINAL_STATUSES = (JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled)


class Base(DeclarativeBase):
    # Constraint names fixed here and in the migrations, so both backends agree on them.
    metadata = MetaData(
        naming_convention={
            "ix": "ix_%(table_name)s_%(column_0_name)s",
            "uq": "uq_%(table_name)s_%(column_0_name)s",
            "fk": "fk_%(table_name)s_%(column_0_name)s",
        }
    )
    type_annotation_map = {dict[str, Any]: JSON, datetime: UTCDateTime}


class Job(Base):
    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    status: Mapped[str] = mapped_column(String(16), index=True, default=JobStatus.queued)
    spec: Mapped[dict[str, Any]]
    spec_sha256: Mapped[str] = mapped_column(String(64))
    idempotency_key: Mapped[str | None] = mapped_column(String(255), unique=True)
    progress: Mapped[dict[str, Any] | None]
    error: Mapped[str | None] = mapped_column(Text)
    # attempt counts worker starts; a dead worker's job is queued again while attempt < max_attempts.
    attempt: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=1)
    worker: Mapped[str | None] = mapped_column(String(255))
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    heartbeat_at: Mapped[datetime | None]

    model: Mapped[Model | None] = relationship(back_populates="job", lazy="selectin")

    @property
    def model_id(self) -> str | None:
        return self.model.id if self.model is not None else None


class Model(Base):
    __tablename__ = "models"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), unique=True)
    algorithm: Mapped[str] = mapped_column(String(32))
    dimension: Mapped[int] = mapped_column(Integer)
    spec: Mapped[dict[str, Any]]
    metrics: Mapped[dict[str, Any]]
    # The learning curve (hundreds of kB for a long run) is read by no request: deferred like the weights.
    curve: Mapped[dict[str, Any]] = mapped_column(deferred=True)
    # The geometry a client needs for its own forward kinematics, frozen at training time.
    geometry: Mapped[dict[str, Any]]
    # T_base_cam fitted from the policy after training, or why there is none (a 1-D model);
    # NULL for models registered before migration 0002. See services/registry/model_calibration.py.
    calibration: Mapped[dict[str, Any] | None]
    weights_sha256: Mapped[str] = mapped_column(String(64))
    weights_size_bytes: Mapped[int] = mapped_column(Integer)
    weights: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)

    job: Mapped[Job] = relationship(back_populates="model")


class Artifact(Base):
    """A file a job produced, by name: ``recording.mcap``, ``curve.png``."""

    __tablename__ = "artifacts"

    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), primary_key=True)
    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    media_type: Mapped[str] = mapped_column(String(64))
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(Integer)
    data: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Calibration(Base):
    """``T_base_cam`` fitted from samples a client collected on its own robot (POST /calibrations).

    The camera is the client's, so there is no simulator truth here: the record is the fit, its
    residuals and its bootstrap uncertainty. The posted samples are kept (deferred: lists never
    read them) so anyone can repeat the fit and audit it. See services/registry/client_calibrations.py.
    """

    __tablename__ = "calibrations"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    # The model it was collected with, if the client said; NULL for a calibration of its own.
    model_id: Mapped[str | None] = mapped_column(ForeignKey("models.id"), index=True)
    # Lower-case column: PostgreSQL folds unquoted names, and hand-written SQL should not need quotes.
    T_base_cam: Mapped[list[list[float]]] = mapped_column("t_base_cam", JSON)
    position_m: Mapped[list[float]] = mapped_column(JSON)
    quaternion_wxyz: Mapped[list[float]] = mapped_column(JSON)
    residual_rms_mm: Mapped[float] = mapped_column(Float)
    residual_max_mm: Mapped[float] = mapped_column(Float)
    residuals_mm: Mapped[list[float]] = mapped_column(JSON)
    n_samples: Mapped[int] = mapped_column(Integer)
    n_inliers: Mapped[int] = mapped_column(Integer)
    inlier_mask: Mapped[list[bool]] = mapped_column(JSON)
    # NULL when too few inliers for a bootstrap (services.calibration.fit.MIN_BOOTSTRAP_INLIERS).
    rotation_sigma_deg: Mapped[float | None] = mapped_column(Float)
    translation_sigma_mm: Mapped[float | None] = mapped_column(Float)
    sigma_method: Mapped[str] = mapped_column(String(32))
    bootstrap_resamples: Mapped[int | None] = mapped_column(Integer)
    tool_offset_m: Mapped[list[float]] = mapped_column(JSON)
    # The arm the joints were of and the kinematics the fit used (NULL: the nominal DH, whose
    # uncertainty the kinematic sigmas allow for; services/calibration/arm_allowance.py).
    robot: Mapped[str] = mapped_column(String(16), default="ur10", server_default="ur10")
    kinematics: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    kinematic_rotation_sigma_deg: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    kinematic_translation_sigma_mm: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    samples: Mapped[list[dict[str, Any]]] = mapped_column(JSON, deferred=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)


class Experiment(Base):
    """A grid of training runs submitted as ordinary jobs (``POST /experiments``): the grid as
    it was resolved (``services.learning.experiment.grid_json``), its cells' jobs in
    :class:`ExperimentJob`. Its progress and results are read from those jobs and their models."""

    __tablename__ = "experiments"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    grid: Mapped[dict[str, Any]]
    grid_sha256: Mapped[str] = mapped_column(String(64))
    idempotency_key: Mapped[str | None] = mapped_column(String(255), unique=True)
    cells: Mapped[int] = mapped_column(Integer)  # the grid's size, known before its jobs are admitted
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)

    jobs: Mapped[list[ExperimentJob]] = relationship(
        order_by="ExperimentJob.position", cascade="all, delete-orphan", lazy="selectin"
    )


class ExperimentJob(Base):
    """One cell of an experiment and the job that runs it: a link table, so the jobs table stays
    what POST /jobs makes (a cell's job is an ordinary job)."""

    __tablename__ = "experiment_jobs"

    experiment_id: Mapped[str] = mapped_column(ForeignKey("experiments.id"), primary_key=True)
    position: Mapped[int] = mapped_column(Integer, primary_key=True)  # the cell's place in Grid.cells()
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    cell: Mapped[dict[str, Any]]  # algorithm, shaping, dimension, seed


class ExperimentFigure(Base):
    """A finished experiment's figure as drawn (PNG), so that a request serves these bytes instead
    of drawing it again (about 0.5 s of a core), on any API replica. ``runs_sha256`` names the
    runs it was drawn from: a cell's job the reaper failed can still succeed once its worker
    registers the model (``services.registry.jobs.succeed``), and a figure drawn without that
    run is drawn again."""

    __tablename__ = "experiment_figures"

    experiment_id: Mapped[str] = mapped_column(ForeignKey("experiments.id"), primary_key=True)
    name: Mapped[str] = mapped_column(String(64), primary_key=True)  # e.g. success_shaping_dass
    runs_sha256: Mapped[str] = mapped_column(String(64))
    png: Mapped[bytes] = mapped_column(LargeBinary)
    drawn_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)  # drawn again: now
