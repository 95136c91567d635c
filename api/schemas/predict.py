"""Bodies of /predict: the targets in, the joint goals out, and where the camera is.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from api.schemas.common import MAX_SEEN_DISTANCE_M, SeenPoint, Vec3
from services.spec import CameraSpec


class CameraPlacement(CameraSpec):
    """A camera pose replacing the model's own (a camera that has moved). Position and quaternion
    are checked as in the job spec; the measurement noise stays the model's."""

    @field_validator("noise_mm")
    @classmethod
    def _noise_is_the_models(cls, v: float) -> float:
        if v != 0:
            raise ValueError("noise_mm belongs to the model's spec; leave it out of a placement")
        return v


PredictMode = Literal["policy", "transform"]
MODE_DESCRIPTION = (
    "policy: the trained policy run closed-loop from the home pose (it never uses a camera pose). "
    "transform: the target mapped to the base frame through the model's stored fitted T_base_cam "
    "(GET /models/{id}/calibration), inverse kinematics from the home pose, one movej in the "
    "physics simulator; no policy. With a camera placement, the placement is the simulator's true "
    "camera while the fit is still the trained camera's, so the error shows how far a moved camera "
    "puts the tip off."
)
PredictSim = Literal["kinematic", "physics"]
SIM_DESCRIPTION = (
    "mode=policy: how the simulated arm follows the policy's joint goals. kinematic (the default): "
    "it is at them after each step, as a position-controlled UR10 is once it has stopped; every "
    "target of the request is one row of one array episode (a 256-target batch: 41 ms). physics: "
    "the MuJoCo servo simulator, the one the default jobs train in, drives it there (640 ms for "
    "256; it settles within 0.05 mm of the same joints). mode=transform always runs its one movej "
    "in physics."
)
CALIBRATION_ID_DESCRIPTION = (
    "mode=transform only: map the targets through this stored calibration (POST /calibrations, "
    "fitted from a client's own samples) instead of the model's, and solve IK for its tool offset. "
    "Its camera is the client's, so without a camera placement there is no ground truth: reached "
    "and final_error_m are null; with one, the placement is taken as the true camera."
)


class PredictBatchIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [
                {"model_id": "8a1d71582285ae5cc4d46aae98c7ed5f", "targets_cam_m": [[-0.05, -0.12, 1.7]]},
                {
                    "model_id": "8a1d71582285ae5cc4d46aae98c7ed5f",
                    "targets_cam_m": [[-0.05, -0.12, 1.7], [0.02, -0.08, 1.68]],
                    "mode": "transform",
                },
            ]
        },
    )

    model_id: str
    targets_cam_m: list[SeenPoint] = Field(
        min_length=1,
        description="targets as the camera sees them (camera frame, m; each coordinate within "
        f"+-{MAX_SEEN_DISTANCE_M:g} m)",
    )
    camera: CameraPlacement | None = None
    mode: PredictMode = Field("policy", description=MODE_DESCRIPTION)
    sim: PredictSim = Field("kinematic", description=SIM_DESCRIPTION)
    calibration_id: str | None = Field(None, max_length=64, description=CALIBRATION_ID_DESCRIPTION)


class TrainedRange(BaseModel):
    rotation_deg: float = Field(description="+- degrees about each camera axis")
    position_m: float = Field(description="+- metres along each base axis")


class Placement(BaseModel):
    rotation_deg: Vec3 = Field(
        description="the camera's turn from the model's nominal camera: "
        "extrinsic x-y-z Euler angles about the nominal camera's axes, "
        "R = R_nominal Rz Ry Rx"
    )
    offset_m: Vec3 = Field(description="the camera's shift from the nominal, base frame")
    trained_range: TrainedRange = Field(description="the placements the model was trained on")
    inside_trained_range: bool


class PredictOut(BaseModel):
    model_id: str
    mode: PredictMode
    sim: PredictSim = Field(description="how the simulated arm moved (transform mode: physics)")
    target_cam_m: Vec3
    target_base_m: Vec3 = Field(description="the target in the base frame, via the true camera pose")
    goal_base_m: Vec3 | None = Field(
        None, description="transform mode: the target mapped through the fitted T_base_cam (the IK goal)"
    )
    joint_goals_rad: list[float] = Field(description="6 joint goals, UR controller convention")
    tip_base_m: Vec3 = Field(
        description="where the simulated needle tip ended (through a stored calibration: the tip of "
        "the arm it was fitted on, at the joints the simulator settled at)"
    )
    kinematics: str | None = Field(
        None,
        description="transform mode: the arm the joint goals were solved on, 'nominal DH' or where its "
        "calibrated kinematics came from (a stored calibration's, else the model's)",
    )
    steps: int = Field(description="policy steps taken; 1 in transform mode (one movej)")
    reached: bool | None = Field(
        description="tip within the model's tolerance of the target (simulator truth); null with a "
        "calibration_id and no camera placement: the client's camera has no ground truth here"
    )
    final_error_m: float | None = Field(
        description="tip-target distance at the end (simulator truth); null when reached is null"
    )
    placement: Placement = Field(description="the camera used, against the model's trained range")
    detail: str | None = Field(description="why the target was not reached, if it was not")


class PredictBatchOut(BaseModel):
    model_id: str
    results: list[PredictOut]
