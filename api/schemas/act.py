"""Bodies of /models/{id}/act: one closed-loop step.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, field_validator

from api.schemas.common import MAX_SEEN_DISTANCE_M, SeenPoint, Vec3
from api.schemas.covariance import COVARIANCE_DESCRIPTION, Cov3, valid_covariance
from services.serving.closed_loop import NOISE_WARNING_FACTOR, NOISE_WARNING_MIN_EXCESS_MM
from services.spec import ArmKinematics, Robot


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

    target_cam_m: SeenPoint = Field(
        description="the target as the camera sees it (camera frame, OpenCV axes, m; each coordinate "
        f"within +-{MAX_SEEN_DISTANCE_M:g} m)"
    )
    tip_cam_m: SeenPoint = Field(
        description="the needle tip as the camera sees it now (camera frame, m; each coordinate within "
        f"+-{MAX_SEEN_DISTANCE_M:g} m)"
    )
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

    calibration_id: str | None = Field(
        None,
        max_length=64,
        description="a stored calibration of this camera (POST /calibrations): the tip is then also "
        "where the arm's joints put it, mapped into the camera frame through the calibration, and "
        "the step judges the tip by both, each weighed by its covariance (what reaching through a "
        "calibration should verify with: the camera's depth noise alone may not certify done). A "
        "sighting that disagrees with the calibration beyond both noises is judged by the camera "
        "alone, and noise_warning says so",
    )

    _covariances = field_validator("target_cov_cam_mm2", "tip_cov_cam_mm2")(valid_covariance)


class ActOut(BaseModel):
    """The next move. Send ``joint_goals_rad`` with movej, wait until the arm settles, look again
    and post the next measurement with this answer's ``action`` as ``prev_action``."""

    # A real answer (the README walkthrough's 2-D model at its home pose; the noise fields added
    # since, computed for it: it was trained with a noiseless camera; the tip_* fields as a step
    # sent with calibration_id shows them).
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
                    "tip_judged_by": "camera and calibration",
                    "tip_calibration_d2": 1.93,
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
    tip_judged_by: str = Field(
        "camera",
        description="'camera', or 'camera and calibration' when calibration_id was sent and the "
        "sighting agreed with it (the tip the seen error and done were judged with)",
    )
    tip_calibration_d2: float | None = Field(
        None,
        description="with calibration_id: the sighted tip's squared Mahalanobis distance from where "
        "the calibration puts it (chi-square, 3 degrees of freedom); null without one",
    )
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
        "covariance: camera_noise_mm, or when it was left out the training camera's noise on its "
        "noisiest axis (camera.depth_noise_mm when set); null when both points came with a covariance"
    )
    training_noise_mm: float = Field(
        description="the camera noise per axis on each seen point the model was trained with (mm): "
        "its spec's camera.noise_mm, or with camera.depth_noise_mm the RMS over the two axes across "
        "the line of sight and the one along it"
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
