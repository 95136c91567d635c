"""`POST /calibrations/plan` (the samples so far in, the next pose and the sigmas out) and
`POST /calibrations/{id}/check` (new samples in: has the camera moved?)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, ValidationInfo, field_validator

from api.schemas.calibrations import (
    KINEMATICS_FIELD_DESCRIPTION,
    ROBOT_FIELD_DESCRIPTION,
    CalibrationSample,
    check_covariances_all_or_none,
)
from api.schemas.common import ToolOffsetM, Vec3, tool_offset_field
from services.calibration.plan import PlanStep
from services.robot import kinematics
from services.spec import ArmKinematics, Box, Robot

DEFAULT_GOAL_DEG = 0.05
DEFAULT_GOAL_MM = 0.5


Joints6 = tuple[StrictFloat, StrictFloat, StrictFloat, StrictFloat, StrictFloat, StrictFloat]


class SigmaGoalIn(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    rotation_sigma_deg: StrictFloat = Field(
        DEFAULT_GOAL_DEG, gt=0, le=10, description="done when the fit's RMS rotation error is within this"
    )
    translation_sigma_mm: StrictFloat = Field(
        DEFAULT_GOAL_MM, gt=0, le=100, description="...and its RMS camera-position error within this"
    )


class CalibrationPlanIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [
                {"model_id": "8a1d71582285ae5cc4d46aae98c7ed5f", "samples": [], "camera_noise_mm": 0.5}
            ]
        },
    )

    samples: list[CalibrationSample] = Field(
        default_factory=list,
        description="the settled poses so far (none at first), as POST /calibrations takes them; with "
        "tip_cov_cam_mm2 on every sample or on none",
    )
    model_id: str | None = Field(
        None,
        max_length=64,
        description="a registered model: its trained box (which its camera placements see) and home "
        "joints; without one, box_base_m and home_joints_rad are needed",
    )
    box_base_m: Box | None = Field(
        None,
        validate_default=True,
        description="the box the plan may send the tip to (base frame, m): default the model's",
    )
    home_joints_rad: list[StrictFloat] | None = Field(
        None,
        validate_default=True,
        min_length=6,
        max_length=6,
        description="the IK branch to plan on (UR convention): default the model's home joints",
    )
    tool_offset_m: ToolOffsetM = tool_offset_field()
    camera_noise_mm: StrictFloat | None = Field(
        None,
        gt=0,
        le=100,
        validate_default=True,
        description="one sighting's noise per axis (mm): the samples' without tip_cov_cam_mm2, and the next "
        "one's; with covariances on the samples the next sample is taken to be as noisy as their mean",
    )
    goal: SigmaGoalIn = Field(default_factory=SigmaGoalIn)
    unseen_joints_rad: list[Joints6] = Field(
        default_factory=list,
        max_length=1000,
        description="poses the plan sent where the camera could not see the tool (the target or the "
        "arm in the way): the plan leaves them out",
    )
    robot: Robot | None = Field(None, description=ROBOT_FIELD_DESCRIPTION)
    kinematics: ArmKinematics | None = Field(None, description=KINEMATICS_FIELD_DESCRIPTION)

    @field_validator("samples")
    @classmethod
    def _samples(cls, v: list[CalibrationSample]) -> list[CalibrationSample]:
        check_covariances_all_or_none(v)
        return v

    @field_validator("home_joints_rad")
    @classmethod
    def _within_limits(cls, v: list[float] | None) -> list[float] | None:
        violation = None if v is None else kinematics.limit_violation(v)
        if violation:
            raise ValueError(f"{violation}: not a UR joint vector")
        return v

    # Rules across fields, each a validator of the field it asks for (validate_default: it runs
    # when the field is left out), so that the 422 names that field, not the body. A field
    # validator sees the fields before it (info.data); one that failed is not there, and its own
    # error says what is wrong.
    @field_validator("box_base_m", "home_joints_rad")
    @classmethod
    def _given_without_a_model(cls, v: Any, info: ValidationInfo) -> Any:
        if v is None and "model_id" in info.data and info.data["model_id"] is None:
            raise ValueError(
                f"{info.field_name} is needed without model_id: give model_id (its trained box and "
                "home joints), or both box_base_m and home_joints_rad"
            )
        return v

    @field_validator("camera_noise_mm")
    @classmethod
    def _noise_given(cls, v: float | None, info: ValidationInfo) -> float | None:
        # No sample yet: the first poses are spread over the box, weighed by nothing, and a camera
        # whose sightings carry their covariances says its noise with its first sample.
        samples = info.data.get("samples")
        if v is None and samples and samples[0].tip_cov_cam_mm2 is None:
            raise ValueError(
                "camera_noise_mm is needed (one sighting's noise per axis, mm) unless every sample "
                "carries tip_cov_cam_mm2: the plan weighs the next sample by it"
            )
        return v


class PlannedPoseOut(BaseModel):
    joints_rad: list[float] = Field(description="the movej goal (UR convention), needle vertical")
    tip_base_m: Vec3 = Field(description="where the tip will be (base frame, m)")


class CalibrationPlanOut(BaseModel):
    next: PlannedPoseOut = Field(description="where to go next: move there, sight the tip, add the sample")
    phase: str = Field(
        description="spread: no fit yet, the poses spread over the box; optimal: the pose that "
        "shrinks the fit's sigmas most against the goal"
    )
    goal_met: bool = Field(description="both sigmas within the goal: post the samples to POST /calibrations")
    samples: int
    rotation_sigma_deg: float | None = Field(description="the fit's sigma now (null before the first fit)")
    translation_sigma_mm: float | None
    predicted_rotation_sigma_deg: float | None = Field(description="after the next sample, as planned")
    predicted_translation_sigma_mm: float | None
    T_base_cam: list[list[float]] | None = Field(description="the fit now (null before the first fit)")
    box_base_m: dict[str, list[float]]
    candidates: int = Field(description="the reachable grid points the plan chose from")

    @classmethod
    def from_step(cls, step: PlanStep, box: dict[str, list[float]], candidates: int) -> CalibrationPlanOut:
        T: Any = None if step.T_base_cam is None else step.T_base_cam.tolist()
        return cls(
            next=PlannedPoseOut(
                joints_rad=step.next.joints_rad.tolist(), tip_base_m=tuple(step.next.tip_base_m.tolist())
            ),
            phase=step.phase,
            goal_met=step.goal_met,
            samples=step.samples,
            rotation_sigma_deg=step.rotation_sigma_deg,
            translation_sigma_mm=step.translation_sigma_mm,
            predicted_rotation_sigma_deg=step.predicted_rotation_sigma_deg,
            predicted_translation_sigma_mm=step.predicted_translation_sigma_mm,
            T_base_cam=T,
            box_base_m=box,
            candidates=candidates,
        )


class CalibrationCheckIn(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    samples: list[CalibrationSample] = Field(
        description="new settled poses (1 or more; 3-5 say by how much it moved), as POST /calibrations "
        "takes them, with tip_cov_cam_mm2 on every sample or on none",
        json_schema_extra={"minItems": 1},
    )
    camera_noise_mm: StrictFloat | None = Field(
        None,
        gt=0,
        le=100,
        validate_default=True,
        description="one sighting's noise per axis (mm), for samples without tip_cov_cam_mm2",
    )
    false_alarm: StrictFloat = Field(
        0.01, ge=1e-6, le=0.2, description="the share of checks of an unmoved camera that say moved"
    )
    kinematics: ArmKinematics | None = Field(
        None, description="the arm's own kinematics; default: those the calibration was fitted with"
    )

    @field_validator("samples")
    @classmethod
    def _samples(cls, v: list[CalibrationSample]) -> list[CalibrationSample]:
        if not v:
            raise ValueError(
                "a check needs at least 1 sample (3-5 say by how much the camera moved), got none"
            )
        check_covariances_all_or_none(v)
        return v

    @field_validator("camera_noise_mm")
    @classmethod
    def _noise_given(cls, v: float | None, info: ValidationInfo) -> float | None:
        samples = info.data.get("samples")  # absent when they were refused
        if v is None and samples and samples[0].tip_cov_cam_mm2 is None:
            raise ValueError("camera_noise_mm is needed for samples without tip_cov_cam_mm2")
        return v


class CalibrationCheckOut(BaseModel):
    calibration_id: str
    moved: bool = Field(description="statistic above threshold: the samples disagree with the calibration")
    statistic: float = Field(description="chi-square of the new samples' residuals in their joint noise")
    dof: int = Field(description="its degrees of freedom: 3 a sample")
    threshold: float = Field(description="the chi-square quantile at 1 - false_alarm")
    p_value: float = Field(description="the chance of a statistic this large for an unmoved camera")
    false_alarm: float
    rotation_deg: float | None = Field(
        description="how far the new samples' own fit is turned from the stored one (null below 3 samples)"
    )
    translation_mm: float | None = Field(description="...and how far the camera moved, mm")
    shift_mm: float = Field(description="the new samples' mean residual through the stored calibration, mm")
    mahalanobis: list[float] = Field(description="each sample's residual in its own noise (1 is typical)")
