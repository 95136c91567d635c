"""Request and response bodies. The job body itself is :class:`services.spec.JobSpec`, the model
the CLI's ``--spec`` reads; frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictFloat, TypeAdapter, ValidationError, field_validator
from pydantic.json_schema import JsonValue

from services.calibration.fit import (
    BOOTSTRAP_RESAMPLES,
    MIN_BOOTSTRAP_INLIERS,
    PoseSigma,
    covariance_pose_sigma,
)
from services.registry.model_calibration import record_of
from services.registry.tables import JobStatus
from services.robot import kinematics
from services.serving.closed_loop import NOISE_WARNING_FACTOR, NOISE_WARNING_MIN_EXCESS_MM
from services.spec import ArmKinematics, CameraSpec, JobSpec, Robot
from services.task.env import home_joints_rad

# Strict numbers: FastAPI validates the parsed JSON, where lax floats would take true as 1.0.
Vec3 = tuple[StrictFloat, StrictFloat, StrictFloat]
Vec4 = tuple[StrictFloat, StrictFloat, StrictFloat, StrictFloat]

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
    validation_success: float | None = Field(
        None, description="the stop rule's latest check of the deterministic policy (None before it)"
    )
    validation_median_error_mm: float | None = None
    validation_sim: str | None = Field(
        None,
        description="where that check ran: 'kinematic' (the screen, every 1,024 env steps) or the "
        "job's own sim (the confirmation of a passing screen, which the stop rule judges)",
    )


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


# -- calibration ------------------------------------------------------------------------------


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


# -- predict ----------------------------------------------------------------------------------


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
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    model_id: str
    targets_cam_m: list[Vec3] = Field(min_length=1, description="targets as the camera sees them")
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
    tip_base_m: Vec3 = Field(description="where the simulated needle tip ended")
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


# -- covariances of seen points (/act, /calibrations) -------------------------------------------

Cov3 = tuple[Vec3, Vec3, Vec3]
# No variance beyond (50 mm)^2, camera_noise_mm's bound; no entry of a covariance exceeds its
# largest eigenvalue, so entries beyond it are refused before the eigenvalues are computed.
MAX_VARIANCE_MM2 = 50.0**2
# A client's covariance from its own maths is symmetric and PSD only to rounding (~1e-16 of its
# size); this much (relative to its largest entry, at least (1 um)^2) is let through as rounding.
_COVARIANCE_ROUNDING = 1e-6
COVARIANCE_DESCRIPTION = (
    "3x3, row by row, camera frame (OpenCV axes: x right, y down, z forward), mm^2: symmetric, "
    "positive semi-definite, eigenvalues (variances) at most (50 mm)^2 = 2500 mm^2. A camera whose "
    "depth is noisier than its image (one camera and markers, e.g. 0.7 mm along the optical axis "
    "and 0.02 mm across at 1.7 m) sends [[0.0004, 0, 0], [0, 0.0004, 0], [0, 0, 0.49]]"
)


def covariance_problem(cov: Cov3) -> str | None:
    """Why ``cov`` is not a covariance of one seen point this API takes, or None."""
    C = np.array(cov, float)
    largest_mm2 = float(np.abs(C).max())
    if largest_mm2 > MAX_VARIANCE_MM2:
        return (
            f"an entry of {largest_mm2:.4g} mm^2 is beyond the largest variance allowed, (50 mm)^2 = "
            f"{MAX_VARIANCE_MM2:g} mm^2 (no entry of a covariance exceeds its largest eigenvalue): "
            "a covariance is in mm^2, e.g. 0.49 on the diagonal for 0.7 mm of noise"
        )
    rounding_mm2 = _COVARIANCE_ROUNDING * max(1.0, largest_mm2)
    asymmetry = np.abs(C - C.T)
    if asymmetry.max() > rounding_mm2:
        i, j = np.unravel_index(int(asymmetry.argmax()), C.shape)
        return (
            f"not symmetric: entries [{i}][{j}] and [{j}][{i}] differ by {asymmetry.max():.3g} mm^2 "
            f"(at most {rounding_mm2:.3g} mm^2 of rounding is allowed)"
        )
    eigenvalues_mm2 = np.linalg.eigvalsh((C + C.T) / 2)
    if eigenvalues_mm2[0] < -rounding_mm2:
        return (
            f"not positive semi-definite: its smallest eigenvalue is {eigenvalues_mm2[0]:.4g} mm^2, and "
            f"a covariance's eigenvalues are variances, >= 0 (down to -{rounding_mm2:.3g} for rounding)"
        )
    if eigenvalues_mm2[-1] > MAX_VARIANCE_MM2:
        return (
            f"its largest eigenvalue is {eigenvalues_mm2[-1]:.4g} mm^2 ({math.sqrt(eigenvalues_mm2[-1]):.3g} "
            f"mm of noise): at most (50 mm)^2 = {MAX_VARIANCE_MM2:g} mm^2 is allowed"
        )
    return None


def _a_covariance(cov: Cov3 | None) -> Cov3 | None:
    problem = None if cov is None else covariance_problem(cov)
    if problem:
        raise ValueError(problem)
    return cov


# -- closed loop ------------------------------------------------------------------------------


class ActIn(BaseModel):
    """What the cell measured at rest, before its next move."""

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [
                {
                    "target_cam_m": [-0.11876, -0.121157, 1.732921],
                    "tip_cam_m": [-7.7e-05, -0.000382, 1.721627],
                    "joints_rad": [-0.0142007, -0.8734833, 1.821274, -2.518587, -1.5707963, -0.0142007],
                    "prev_action": None,
                    "camera_noise_mm": 0.2,
                }
            ]
        },
    )

    target_cam_m: Vec3 = Field(description="the target as the camera sees it (camera frame, OpenCV axes, m)")
    tip_cam_m: Vec3 = Field(description="the needle tip as the camera sees it now (camera frame, m)")
    joints_rad: tuple[StrictFloat, StrictFloat, StrictFloat, StrictFloat, StrictFloat, StrictFloat] = Field(
        description="the controller's actual joints, UR convention (rad)"
    )
    prev_action: list[StrictFloat] | None = Field(
        description="the previous answer's action in this episode; null at an episode's first step"
    )
    tool_offset_m: Vec3 | None = Field(
        None, description="the tool tip in the flange frame (m); default: the model's needle"
    )
    camera_noise_mm: StrictFloat | None = Field(
        None,
        ge=0,
        le=50,
        description="the camera's noise per axis on one seen point (mm), which done allows for; "
        "default: the noise the model was trained with. With a covariance for one point only, the "
        "other point's noise",
    )
    target_cov_cam_mm2: Cov3 | None = Field(
        None,
        description="the covariance of target_cam_m's noise, for a camera whose noise differs "
        f"between axes: {COVARIANCE_DESCRIPTION}. Default: camera_noise_mm on each axis",
    )
    tip_cov_cam_mm2: Cov3 | None = Field(
        None,
        description=f"the covariance of tip_cam_m's noise: {COVARIANCE_DESCRIPTION}. Default: "
        "camera_noise_mm on each axis",
    )

    robot: Robot | None = Field(
        None, description="the arm these joints are of; default (and only): the model's"
    )
    kinematics: ArmKinematics | None = Field(
        None,
        description="the arm's own calibrated kinematics (handeye kinematics FILE); default: the model's",
    )

    _covariances = field_validator("target_cov_cam_mm2", "tip_cov_cam_mm2")(_a_covariance)


class ActOut(BaseModel):
    """The next move. Send ``joint_goals_rad`` with movej, wait until the arm settles, look again
    and post the next measurement with this answer's ``action`` as ``prev_action``."""

    # A real answer (the README walkthrough's 2-D model at its home pose; the noise fields added
    # since, computed for it: it was trained with a noiseless camera).
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "model_id": "a660eadd8b213ccc9c34d46705064623",
                    "joint_goals_rad": [0.023169, -0.799425, 1.80493, -2.576302, -1.570796, 0.023169],
                    "tip_goal_base_m": [-0.84487, -0.183564, -0.159392],
                    "tip_base_m": [-0.84487, -0.151959, -0.11054],
                    "action": [-0.632092, -0.977043],
                    "seen_distance_m": 0.169705,
                    "tolerance_m": 0.002,
                    "done_threshold_m": 0.001342,
                    "noise_along_error_mm": 0.282843,
                    "done_margin_mm": 0.657991,
                    "camera_noise_mm": 0.2,
                    "training_noise_mm": 0.0,
                    "noise_warning": "the camera noise sent, 0.2 mm per axis on each seen point, is beyond "
                    "the noiseless camera (camera.noise_mm 0) this model was trained with: its policy never "
                    "saw sightings this noisy and may wander or stop short of the target (done still allows "
                    "for the noise sent); average more frames per sighting, or train a model at the measured "
                    "noise: POST /jobs with camera.noise_mm 0.2",
                    "done": False,
                    "step_m": 0.058184,
                    "tool_offset_m": [0.0, 0.0, 0.15],
                    "robot": "ur10",
                    "kinematics": "nominal DH",
                }
            ]
        }
    )

    model_id: str
    joint_goals_rad: list[float] = Field(
        description="6 joint goals (UR convention) for movej; the current joints when done"
    )
    tip_goal_base_m: Vec3 = Field(
        description="where the goals put the tip (base frame, m), inside the trained box"
    )
    tip_base_m: Vec3 = Field(description="the tip now, from the joints and the tool offset (base frame, m)")
    robot: str = Field(description="the arm whose kinematics gave tip_base_m and the joint goals")
    kinematics: str = Field(description="'nominal DH', or the source of the calibrated kinematics used")
    action: list[float] = Field(description="the policy's action, in [-1, 1]: the next prev_action")
    seen_distance_m: float = Field(description="|target_cam_m - tip_cam_m|: the distance the camera sees")
    tolerance_m: float = Field(description="the model's tolerance")
    done_threshold_m: float = Field(
        description="done when the seen distance is at or below this: the tolerance less "
        "done_margin_mm, the camera noise's 99 % one-sided margin (docs/robot.md). With "
        "camera_noise_mm alone the same in every direction; with covariances it depends on the "
        "seen error's direction"
    )
    noise_along_error_mm: float = Field(
        description="the seen error's noise (1 sigma, mm) along its own direction u: sqrt(u^T S u), "
        "S the sum of the two points' covariances (camera_noise_mm^2 I for a point without one), so "
        "sqrt(2) camera_noise_mm without covariances; along the noisiest axis when the seen error is 0"
    )
    done_margin_mm: float = Field(
        description="tolerance_m less done_threshold_m, in mm: z noise_along_error_mm (z = 2.326, "
        "99 % one-sided) without covariances. With covariances, how far the 99 % noise ellipsoid "
        "around the seen error reaches beyond it (done when the whole ellipsoid lies within the "
        "tolerance): z noise_along_error_mm when the error is along the noisiest axis, more when it "
        "is not, since noise along that axis can also turn the seen error"
    )
    camera_noise_mm: float | None = Field(
        description="the scalar noise per axis (mm) done allowed for on each point sent without a "
        "covariance: camera_noise_mm, or training_noise_mm when it was left out; null when both "
        "points came with a covariance"
    )
    training_noise_mm: float = Field(
        description="the camera noise per axis on each seen point the model was trained with (mm): "
        "its spec's camera.noise_mm"
    )
    noise_warning: str | None = Field(
        description="null, or a sentence when the noise sent is beyond what the model was trained "
        f"for: more than {NOISE_WARNING_FACTOR:g}x training_noise_mm and more than "
        f"{NOISE_WARNING_MIN_EXCESS_MM:g} mm above it. The noise sent is camera_noise_mm or, with "
        "covariances, the RMS over the axes of both points' noise, sqrt(trace(S) / 6): the "
        "isotropic noise whose seen error has the same total variance. done stays safe (it allows for "
        "the noise sent), but the policy never saw such sightings; the sentence says what was sent, "
        "what the model was trained at and what to do: average more frames per sighting, or train a "
        "model at the measured noise (a job with camera.noise_mm set to it)"
    )
    done: bool = Field(description="the tip is within the tolerance (allowing for the noise): stop")
    step_m: float = Field(description="how far the tip goal is from the tip now")
    tool_offset_m: Vec3


# -- health -----------------------------------------------------------------------------------


class Check(BaseModel):
    ok: bool
    detail: str


class Health(BaseModel):
    status: str = Field(description="ok when the database and Redis both answer")
    database: Check
    redis: Check


# -- calibrations -----------------------------------------------------------------------------
# T_base_cam fitted from samples a client collected on its own robot (POST /calibrations).

_EXAMPLE_SAMPLES: list[JsonValue] = [
    {
        "tip_cam_m": [0.199174, 0.210368, 1.783913],
        "joints_rad": [-0.319803, -1.170523, 1.929246, -2.329519, -1.570796, -0.319803],
    },
    {
        "tip_cam_m": [-0.021527, 0.098397, 1.450866],
        "joints_rad": [0.108794, -0.907162, 1.366032, -2.029666, -1.570796, 0.108794],
    },
    {
        "tip_cam_m": [0.300911, 0.05402, 1.530862],
        "joints_rad": [-0.187811, -0.758278, 1.187438, -1.999956, -1.570796, -0.187811],
    },
    {
        "tip_cam_m": [-0.110948, -0.140634, 1.729326],
        "joints_rad": [0.121741, -0.646908, 1.700327, -2.624215, -1.570796, 0.121741],
    },
    {
        "tip_cam_m": [0.026249, -0.066555, 1.617515],
        "joints_rad": [0.02191, -0.740553, 1.528592, -2.358835, -1.570796, 0.02191],
    },
    {
        "tip_cam_m": [0.269487, 0.209668, 1.777657],
        "joints_rad": [-0.374498, -1.125104, 1.833029, -2.278721, -1.570796, -0.374498],
    },
    {
        "tip_cam_m": [0.214521, -0.064749, 1.984483],
        "joints_rad": [-0.385923, -0.662718, 1.911862, -2.81994, -1.570796, -0.385923],
    },
    {
        "tip_cam_m": [0.108041, -0.306587, 1.772549],
        "joints_rad": [-0.078512, -0.348942, 1.339059, -2.560913, -1.570796, -0.078512],
    },
    {
        "tip_cam_m": [0.110232, -0.134901, 1.56673],
        "joints_rad": [-0.019232, -0.587576, 1.256929, -2.240149, -1.570796, -0.019232],
    },
    {
        "tip_cam_m": [-0.025234, 0.126122, 1.90276],
        "joints_rad": [-0.142127, -1.087106, 2.26587, -2.74956, -1.570796, -0.142127],
    },
    {
        "tip_cam_m": [-0.164351, -0.272257, 1.810133],
        "joints_rad": [0.161314, -0.411625, 1.611609, -2.770781, -1.570796, 0.161314],
    },
    {
        "tip_cam_m": [0.152114, -0.212022, 1.754927],
        "joints_rad": [-0.127887, -0.495908, 1.448685, -2.523573, -1.570796, -0.127887],
    },
]

SIGMA_DESCRIPTION = (
    f"by bootstrap: the inlier samples resampled with replacement ({BOOTSTRAP_RESAMPLES} times, fixed "
    "seed, so the same samples give the same sigmas) and each resample fitted as the samples were "
    "(Kabsch; with covariances the weighted fit); the sigma is the RMS over resamples of the 3-D "
    "difference from the full fit (the total rotation angle, not per axis; the camera position's "
    f"distance). Null below {MIN_BOOTSTRAP_INLIERS} inliers, where a bootstrap says little"
)
MODEL_SIGMA_DESCRIPTION = (
    "from the weighted fit's own covariance (the inverse of its Gauss-Newton normal matrix over the "
    "inliers), with the bootstrap's definitions (RMS total rotation angle; RMS camera-position "
    "distance): as right as the samples' tip_cov_cam_mm2 are, where the bootstrap sees the samples' "
    "actual scatter. Null without covariances, and in GET /calibrations lists (derived from the "
    "samples, which lists leave out)"
)


# No camera that can see a needle tip sees it 100 m away; bounding the input keeps the fit finite.
MAX_SEEN_DISTANCE_M = 100.0


class CalibrationSample(BaseModel):
    """One settled pose: what the client's camera saw of the needle tip, and the joints then."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    tip_cam_m: list[Annotated[StrictFloat, Field(ge=-MAX_SEEN_DISTANCE_M, le=MAX_SEEN_DISTANCE_M)]] = Field(
        min_length=3,
        max_length=3,
        description="the needle tip as the client's camera sees it: camera frame (OpenCV axes: x "
        "right, y down, z forward), metres",
    )
    joints_rad: list[StrictFloat] = Field(
        min_length=6,
        max_length=6,
        description="the controller's actual joints at that moment, UR convention (as getActualQ)",
    )
    # Left out when absent: a sample without one is stored and answered as it was posted.
    tip_cov_cam_mm2: Cov3 | None = Field(
        None,
        exclude_if=lambda cov: cov is None,
        description=f"the covariance of tip_cam_m's noise: {COVARIANCE_DESCRIPTION}. With it on every "
        "sample the fit weighs each sample by its covariance (with depth noise 35x the noise across "
        "the image, 5 to 13x closer to the truth than the unweighted fit in simulation: docs/robot.md); "
        "on some samples only: refused. Left out of the stored sample when not sent",
    )

    _covariance = field_validator("tip_cov_cam_mm2")(_a_covariance)

    @field_validator("joints_rad")
    @classmethod
    def _within_limits(cls, v: list[float]) -> list[float]:
        violation = kinematics.limit_violation(v)
        if violation:
            raise ValueError(f"{violation}: not a reading of a UR's joints")
        return v


def check_covariances_all_or_none(samples: list[CalibrationSample]) -> None:
    """Samples carry ``tip_cov_cam_mm2`` on every one or on none: raises ValueError otherwise."""
    without = [i for i, sample in enumerate(samples) if sample.tip_cov_cam_mm2 is None]
    n = len(samples)
    if 0 < len(without) < n:
        raise ValueError(
            f"{n - len(without)} of {n} samples carry tip_cov_cam_mm2 and {len(without)} "
            f"do not (the first without: sample {without[0]}): send a covariance with every sample, for "
            "the fit weighted by them, or with none, for the unweighted fit; a fit cannot weigh "
            "a sample whose noise it does not know against those whose noise it does"
        )


ROBOT_FIELD_DESCRIPTION = (
    "the arm the joints are of (default: the model's, or the paper's ur10 without a model; another "
    "arm than the model's is refused)"
)
KINEMATICS_FIELD_DESCRIPTION = (
    "the arm's own calibrated kinematics (its calibration.conf deltas or ur_calibration's YAML, as "
    "`handeye kinematics FILE` prints them); default: the model's, else the nominal DH, and the "
    "reported sigmas then allow for an uncalibrated arm (HANDEYE_ARM_*_UNCERTAINTY_*)"
)


class CalibrationFromSamplesIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        json_schema_extra={"examples": [{"samples": _EXAMPLE_SAMPLES, "tool_offset_m": [0.0, 0.0, 0.15]}]},
    )

    samples: list[CalibrationSample] = Field(
        description="at least 3, spread in 2 or 3 dimensions (not on one line); more and wider "
        "spread samples give smaller sigmas; at most HANDEYE_CALIBRATION_MAX_SAMPLES",
        json_schema_extra={"minItems": 3},
    )
    tool_offset_m: list[StrictFloat] = Field(
        default_factory=lambda: kinematics.TOOL_OFFSET_M.tolist(),
        min_length=3,
        max_length=3,
        description="the tip the camera sees, in the flange frame (m); default the 15 cm needle",
    )
    model_id: str | None = Field(
        None,
        max_length=64,
        description="the model the samples were collected with (GET /models), to link them",
    )
    robot: Robot | None = Field(None, description=ROBOT_FIELD_DESCRIPTION)
    kinematics: ArmKinematics | None = Field(None, description=KINEMATICS_FIELD_DESCRIPTION)

    @field_validator("samples")
    @classmethod
    def _enough(cls, v: list[CalibrationSample]) -> list[CalibrationSample]:
        if len(v) < 3:
            raise ValueError(
                f"a rigid fit needs at least 3 samples not on one line (each gives 3 equations for "
                f"the 6 unknowns of the camera pose, and 2 leave the rotation about their line "
                f"free); got {len(v)}"
            )
        check_covariances_all_or_none(v)
        return v

    @field_validator("tool_offset_m")
    @classmethod
    def _a_ur10_tool(cls, v: list[float]) -> list[float]:
        length_m = math.hypot(*v)
        if length_m > kinematics.MAX_TOOL_OFFSET_M:
            raise ValueError(
                f"the tool offset is {length_m:.3g} m long; at most {kinematics.MAX_TOOL_OFFSET_M} m "
                "is allowed: check the unit (metres, flange frame; the model's needle is [0, 0, 0.15])"
            )
        return v


class CalibrationRecordOut(BaseModel):
    """A stored calibration. There is no simulator truth here: the camera is the client's."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": "5f0c1b7e9a2d4c3b8e6f1a0d9c8b7a65",
                    "model_id": None,
                    "T_base_cam": [
                        [-0.452265, 0.513687, 0.729097, -2.100079],
                        [0.88586, 0.163876, 0.434047, -0.899188],
                        [0.103482, 0.842182, -0.52917, 0.801143],
                        [0.0, 0.0, 0.0, 1.0],
                    ],
                    "position_m": [-2.100079, -0.899188, 0.801143],
                    "quaternion_wxyz": [0.213566, 0.477763, 0.732344, 0.435666],
                    "residual_rms_mm": 0.607047,
                    "residual_max_mm": 0.973505,
                    "residuals_mm": [
                        0.636806,
                        0.380842,
                        0.270893,
                        0.973505,
                        0.690593,
                        0.453624,
                        0.22322,
                        0.617493,
                        0.714899,
                        0.751087,
                        0.531997,
                        0.615111,
                    ],
                    "n_samples": 12,
                    "n_inliers": 12,
                    "inlier_mask": [True] * 12,
                    "rotation_sigma_deg": 0.123365,
                    "translation_sigma_mm": 5.862137,
                    "sigma_method": "bootstrap+arm",
                    "robot": "ur10",
                    "kinematics": None,
                    "kinematic_rotation_sigma_deg": 0.112944,
                    "kinematic_translation_sigma_mm": 5.775934,
                    "bootstrap_resamples": 200,
                    "rotation_sigma_model_deg": None,
                    "translation_sigma_model_mm": None,
                    "sigma_detail": None,
                    "tool_offset_m": [0.0, 0.0, 0.15],
                    "samples": _EXAMPLE_SAMPLES,
                    "created_at": "2025-03-01T12:00:00Z",
                }
            ]
        },
    )

    id: str
    model_id: str | None = Field(description="the model the samples were collected with, if given")
    T_base_cam: tuple[Vec4, Vec4, Vec4, Vec4] = Field(
        description="camera to base, 4x4 row by row: p_base = R_base_cam p_cam + t_base_cam"
    )
    position_m: Vec3 = Field(description="the camera's position in the base frame (t_base_cam)")
    quaternion_wxyz: Vec4 = Field(description="R_base_cam (camera axes OpenCV), w >= 0")
    residual_rms_mm: float = Field(
        description="RMS distance, over the inliers, of the seen tip mapped "
        "through the fit from the tip computed from the joints"
    )
    residual_max_mm: float = Field(description="the largest inlier residual")
    residuals_mm: list[float] = Field(description="every sample's residual, in the posted order")
    n_samples: int
    n_inliers: int = Field(
        description="samples the fit kept (outliers beyond the 99.9 % noise quantile; with "
        "covariances, of the residual in each sample's own noise, so a kept sample may have a "
        "larger residual_mm than a rejected one)"
    )
    inlier_mask: list[bool] = Field(description="per sample, in the posted order: kept by the fit")
    rotation_sigma_deg: float | None = Field(
        description="uncertainty of R_base_cam, deg, " + SIGMA_DESCRIPTION
    )
    translation_sigma_mm: float | None = Field(
        description="uncertainty of the camera position, mm, " + SIGMA_DESCRIPTION
    )
    sigma_method: Literal["bootstrap", "bootstrap+arm"] = Field(
        description="what rotation_sigma_deg and translation_sigma_mm are: the bootstrap, with or "
        "without covariances (over synthetic cells it covers the true error as often as the "
        "covariance sigmas do when the covariances are right, and still does when they are not); "
        "+arm: with the kinematic sigmas added in quadrature (a fit without the arm's kinematics)"
    )
    robot: str = Field(description="the arm whose kinematics turned the joints into tips")
    kinematics: ArmKinematics | None = Field(
        description="the arm's own kinematics the fit used; null: its nominal DH"
    )
    kinematic_rotation_sigma_deg: float = Field(
        description="the part of rotation_sigma_deg an arm off its nominal DH by the "
        "HANDEYE_ARM_*_UNCERTAINTY_* bounds causes (the fit cannot see it); 0 with kinematics"
    )
    kinematic_translation_sigma_mm: float = Field(description="the same for translation_sigma_mm (mm)")
    bootstrap_resamples: int | None = Field(description="resamples behind the sigmas")
    rotation_sigma_model_deg: float | None = Field(
        description="uncertainty of R_base_cam, deg, " + MODEL_SIGMA_DESCRIPTION
    )
    translation_sigma_model_mm: float | None = Field(
        description="uncertainty of the camera position, mm, " + MODEL_SIGMA_DESCRIPTION
    )
    sigma_detail: str | None = Field(description="why the sigmas are null, if they are")
    tool_offset_m: Vec3 = Field(description="the tip in the flange frame the fit used")
    samples: list[CalibrationSample] | None = Field(
        description="the posted samples, to repeat or audit the fit; null in GET /calibrations lists"
    )
    created_at: datetime

    @classmethod
    def from_row(cls, row, with_samples: bool = True) -> CalibrationRecordOut:
        no_sigma = (
            None
            if row.rotation_sigma_deg is not None
            else f"{row.n_inliers} inliers are too few for a bootstrap (at least {MIN_BOOTSTRAP_INLIERS}): "
            "its resamples would repeat the same few samples; collect more samples for an uncertainty"
        )
        model_sigma = _covariance_sigma(row) if with_samples else None
        kinematic = (row.kinematic_rotation_sigma_deg, row.kinematic_translation_sigma_mm)
        return cls(
            id=row.id,
            model_id=row.model_id,
            T_base_cam=row.T_base_cam,
            position_m=row.position_m,
            quaternion_wxyz=row.quaternion_wxyz,
            residual_rms_mm=row.residual_rms_mm,
            residual_max_mm=row.residual_max_mm,
            residuals_mm=row.residuals_mm,
            n_samples=row.n_samples,
            n_inliers=row.n_inliers,
            inlier_mask=row.inlier_mask,
            rotation_sigma_deg=row.rotation_sigma_deg,
            translation_sigma_mm=row.translation_sigma_mm,
            sigma_method=row.sigma_method,
            bootstrap_resamples=row.bootstrap_resamples,
            rotation_sigma_model_deg=math.hypot(model_sigma.rotation_sigma_deg, kinematic[0])
            if model_sigma
            else None,
            translation_sigma_model_mm=math.hypot(model_sigma.translation_sigma_mm, kinematic[1])
            if model_sigma
            else None,
            sigma_detail=no_sigma,
            robot=row.robot,
            kinematics=row.kinematics,
            kinematic_rotation_sigma_deg=kinematic[0],
            kinematic_translation_sigma_mm=kinematic[1],
            tool_offset_m=row.tool_offset_m,
            samples=row.samples if with_samples else None,
            created_at=row.created_at,
        )


def _covariance_sigma(row) -> PoseSigma | None:
    """The weighted fit's covariance sigmas of a stored calibration whose samples carried
    ``tip_cov_cam_mm2``, None for one whose samples did not. Not columns: they follow from what is
    stored (the fit, its inliers, the samples' sightings and covariances), so the POST answer and
    GET derive them alike; the row's samples must be loaded."""
    inliers = [s for s, kept in zip(row.samples, row.inlier_mask, strict=True) if kept]
    if not inliers or inliers[0].get("tip_cov_cam_mm2") is None:  # all samples have one or none
        return None
    return covariance_pose_sigma(
        np.array([s["tip_cam_m"] for s in inliers], float),
        np.array([s["tip_cov_cam_mm2"] for s in inliers], float) * 1e-6,
        np.asarray(row.T_base_cam, float),
    )


class CalibrationRecordList(BaseModel):
    items: list[CalibrationRecordOut]
    total: int
    limit: int
    offset: int


CalibrationFormat = Literal["json", "easy_handeye", "ros2"]
