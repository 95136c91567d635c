"""Bodies of /models: a registered model, its metrics and its stored calibration.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from api.schemas.common import Vec3, Vec4
from services.registry.model_calibration import record_of
from services.spec import JobSpec
from services.task.env import home_joints_rad


class PoseOut(BaseModel):
    position_m: Vec3
    quaternion_wxyz: tuple[float, float, float, float]


class BoxOut(BaseModel):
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


class CalibrationOk(BaseModel):
    """``T_base_cam`` fitted from the policy's episodes after training, and how good it is."""

    model_id: str
    status: Literal["ok"]
    T_base_cam: tuple[Vec4, Vec4, Vec4, Vec4] = Field(
        description="camera to base, 4x4 row by row: p_base = R_base_cam p_cam + t_base_cam"
    )
    position_m: Vec3 = Field(description="the fitted camera position in the base frame (t_base_cam)")
    quaternion_wxyz: Vec4 = Field(description="the fitted R_base_cam (camera axes OpenCV)")
    rotation_error_deg: float = Field(
        description="angle between fitted and true R_base_cam (simulator truth)"
    )
    translation_error_mm: float = Field(description="fitted against true camera position (simulator truth)")
    residual_rms_mm: float = Field(description="RMS residual of the inlier pairs")
    residual_max_mm: float
    pairs_used: int = Field(description="policy episodes: (camera-seen tip, fk tip) pairs")
    inliers: int
    touch_median_error_mm: float | None = Field(
        description="new targets touched through the fit (IK + movej, physics): median tip error"
    )
    touch_p95_error_mm: float | None
    touch_max_error_mm: float | None
    mapping_median_error_mm: float | None = Field(
        description="the fit's own share of the touch error: noiseless sightings mapped through it"
    )
    touches: int
    touches_unreachable: int = Field(description="touch targets whose mapped goal had no IK solution")
    policy_success_rate: float = Field(description="of the calibration episodes, on the physics sim")
    noise_mm: float = Field(description="camera noise per axis the calibration ran with (the model's)")
    pairing: Literal["tip", "target"]
    seed: int
    seconds: float = Field(description="how long the worker took to calibrate")


class CalibrationUnavailableOut(BaseModel):
    model_id: str
    status: Literal["unavailable"]
    reason: str = Field(description="why the model has no calibration, and what to do")


CalibrationOut = Annotated[CalibrationOk | CalibrationUnavailableOut, Field(discriminator="status")]
_calibration_out: TypeAdapter[CalibrationOk | CalibrationUnavailableOut] = TypeAdapter(CalibrationOut)


def calibration_out(model) -> CalibrationOk | CalibrationUnavailableOut:
    try:
        return _calibration_out.validate_python({**record_of(model), "model_id": model.id})
    except ValidationError:  # a record of another version's shape: say so rather than fail
        return CalibrationUnavailableOut(
            model_id=model.id,
            status="unavailable",
            reason="the stored calibration has a shape this version cannot read; run `handeye "
            "calibrate` on the model's weights, or train its spec again",
        )


class CalibrationSummary(BaseModel):
    """The headline numbers; ``GET /models/{id}/calibration`` has the transform and the rest."""

    status: Literal["ok", "unavailable"]
    reason: str | None = None
    rotation_error_deg: float | None = None
    translation_error_mm: float | None = None
    touch_median_error_mm: float | None = None


class ModelOut(BaseModel):
    id: str
    job_id: str
    algorithm: str
    dimension: int
    spec: dict[str, Any]
    metrics: Metrics
    camera_pose_base: PoseOut = Field(description="the camera (OpenCV axes) in the base frame")
    target_box_base_m: BoxOut
    tool_offset_m: Vec3 = Field(description="needle tip in the flange frame")
    base_pose_world: PoseOut
    robot: str = Field("ur10", description="the arm the model was trained for (its spec's robot)")
    kinematics: str = Field(
        "nominal DH", description="'nominal DH', or the source of the arm's own kinematics the spec gave"
    )
    dh: DH = Field(description="the arm's nominal DH parameters, for a client's own forward kinematics")
    joint_limits_rad: list[float]
    home_joints_rad: list[float] | None = Field(
        description="the joints every training episode starts from: where a robot starts an "
        "episode of POST /models/{id}/act (null for a spec this version cannot read)"
    )
    calibration: CalibrationSummary
    weights_sha256: str
    weights_size_bytes: int
    created_at: datetime

    @classmethod
    def from_row(cls, model) -> ModelOut:
        out = cls(
            id=model.id,
            job_id=model.job_id,
            algorithm=model.algorithm,
            dimension=model.dimension,
            spec=model.spec,
            metrics=model.metrics,
            calibration=CalibrationSummary.model_validate(record_of(model)),
            weights_sha256=model.weights_sha256,
            weights_size_bytes=model.weights_size_bytes,
            created_at=model.created_at,
            **{"home_joints_rad": None, **model.geometry},
        )
        if out.home_joints_rad is None:  # registered before the geometry carried it
            out.home_joints_rad = _home_joints_rad(model.spec)
        return out


def _home_joints_rad(spec: dict[str, Any]) -> list[float] | None:
    """The same joints the environment starts from, from the model's spec."""
    try:
        return home_joints_rad(JobSpec.model_validate(spec)).tolist()
    except ValidationError:
        return None


class ModelList(BaseModel):
    items: list[ModelOut]
    total: int
    limit: int
    offset: int
