"""Bodies of /calibrations: samples in, a stored calibration out.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictFloat, field_validator
from pydantic.json_schema import JsonValue

from api.schemas.common import SeenCoordinate, ToolOffsetM, Vec3, Vec4, tool_offset_field
from api.schemas.covariance import COVARIANCE_DESCRIPTION, Cov3, valid_covariance
from services.calibration.fit import BOOTSTRAP_RESAMPLES, MIN_BOOTSTRAP_INLIERS, PoseSigma
from services.calibration.samples import model_sigma, tips_base_m
from services.robot import arms, kinematics
from services.spec import ArmKinematics, Robot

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


class CalibrationSample(BaseModel):
    """One settled pose: what the client's camera saw of the needle tip, and the joints then."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    tip_cam_m: list[SeenCoordinate] = Field(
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

    _covariance = field_validator("tip_cov_cam_mm2")(valid_covariance)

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
    tool_offset_m: ToolOffsetM = tool_offset_field()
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
    own = None if row.kinematics is None else ArmKinematics.model_validate(row.kinematics)
    arm = own.arm(row.robot) if own is not None else arms.arm(row.robot)
    joints_rad = np.array([s["joints_rad"] for s in inliers], float)
    return model_sigma(
        np.asarray(row.T_base_cam, float),
        np.array([s["tip_cam_m"] for s in inliers], float),
        tips_base_m(joints_rad, np.asarray(row.tool_offset_m, float), arm),
        np.array([s["tip_cov_cam_mm2"] for s in inliers], float) * 1e-6,
    )


class CalibrationRecordList(BaseModel):
    items: list[CalibrationRecordOut]
    total: int
    limit: int
    offset: int


CalibrationFormat = Literal["json", "easy_handeye", "ros2"]
