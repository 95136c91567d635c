"""Request and response bodies. The job body itself is :class:`services.spec.JobSpec`, the model
the CLI's ``--spec`` reads; frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from services.registry.tables import JobStatus
from services.spec import Camera

Vec3 = tuple[float, float, float]

# Page offsets stop at the largest INTEGER every database binds (SQLite: signed 64-bit).
MAX_OFFSET = 2**63 - 1


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class FieldError(BaseModel):
    field: str = Field(description="dotted path of the offending field, e.g. camera.quaternion_wxyz")
    msg: str
    type: str
    loc: list[str | int] = Field(description="the path with its origin: body, query or header")
    allowed: str | None = Field(None, description="the field's allowed values, when it has bounds")


class ValidationErrorOut(BaseModel):
    message: str
    detail: list[FieldError]


class ErrorOut(BaseModel):
    detail: str


# -- jobs -------------------------------------------------------------------------------------


class JobCreated(_Out):
    id: str
    status: JobStatus


class Progress(BaseModel):
    model_config = ConfigDict(extra="allow")

    episodes: int = 0
    env_steps: int = 0
    rolling_success: float = 0.0
    mean_return: float = 0.0
    elapsed_s: float = 0.0
    eta_s: float | None = None


class JobOut(_Out):
    id: str
    status: JobStatus
    progress: Progress | None
    error: str | None = Field(description="what went wrong and what to do about it")
    model_id: str | None
    spec: dict[str, Any]
    attempt: int = Field(description="worker starts so far")
    max_attempts: int
    worker: str | None = Field(description="host:pid of the worker that ran it last")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    heartbeat_at: datetime | None


class JobList(BaseModel):
    items: list[JobOut]
    total: int
    limit: int
    offset: int


# -- models -----------------------------------------------------------------------------------


class Pose(BaseModel):
    position_m: Vec3
    quaternion_wxyz: tuple[float, float, float, float]


class Box(BaseModel):
    lo: Vec3
    hi: Vec3


class DH(BaseModel):
    d_m: list[float]
    a_m: list[float]
    alpha_rad: list[float]


class Metrics(BaseModel):
    model_config = ConfigDict(extra="allow")

    success_rate: float = Field(description="held-out success: TTD within tolerance")
    median_error_mm: float
    p95_error_mm: float
    mean_return: float
    return_variance: float
    train_seconds: float
    episodes: int


class ModelOut(BaseModel):
    id: str
    job_id: str
    algorithm: str
    dimension: int
    spec: dict[str, Any]
    metrics: Metrics
    camera_pose_base: Pose = Field(description="the camera (OpenCV axes) in the base frame")
    target_box_base_m: Box
    tool_offset_m: Vec3 = Field(description="needle tip in the flange frame")
    base_pose_world: Pose
    dh: DH = Field(description="UR10 DH parameters, for a client's own forward kinematics")
    joint_limits_rad: list[float]
    weights_sha256: str
    weights_size_bytes: int
    created_at: datetime

    @classmethod
    def from_row(cls, model) -> "ModelOut":
        return cls(
            id=model.id,
            job_id=model.job_id,
            algorithm=model.algorithm,
            dimension=model.dimension,
            spec=model.spec,
            metrics=model.metrics,
            weights_sha256=model.weights_sha256,
            weights_size_bytes=model.weights_size_bytes,
            created_at=model.created_at,
            **model.geometry,
        )


class ModelList(BaseModel):
    items: list[ModelOut]
    total: int
    limit: int
    offset: int


# -- predict ----------------------------------------------------------------------------------


class CameraPlacement(Camera):
    """A camera pose replacing the model's own (a camera that has moved). Position and quaternion
    are checked as in the job spec; the measurement noise stays the model's."""

    @field_validator("noise_mm")
    @classmethod
    def _noise_is_the_models(cls, v: float) -> float:
        if v != 0:
            raise ValueError("noise_mm belongs to the model's spec; leave it out of a placement")
        return v


class PredictBatchIn(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    model_id: str
    targets_cam_m: list[Vec3] = Field(min_length=1, description="targets as the camera sees them")
    camera: CameraPlacement | None = None


class PredictOut(BaseModel):
    model_id: str
    target_cam_m: Vec3
    target_base_m: Vec3 = Field(description="the target in the base frame, via the true camera pose")
    joint_goals_rad: list[float] = Field(description="6 joint goals, UR controller convention")
    tip_base_m: Vec3 = Field(description="where the simulated needle tip ended")
    steps: int
    reached: bool
    final_error_m: float = Field(description="tip-target distance at the end (simulator truth)")
    detail: str | None = Field(description="why the target was not reached, if it was not")


class PredictBatchOut(BaseModel):
    model_id: str
    results: list[PredictOut]


# -- health -----------------------------------------------------------------------------------


class Check(BaseModel):
    ok: bool
    detail: str


class Health(BaseModel):
    status: str = Field(description="ok when the database and Redis both answer")
    database: Check
    redis: Check
