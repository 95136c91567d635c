"""The job spec: one pydantic model read by the CLI (``--spec FILE``), the API and the worker.

Every field is optional; ``{}`` is the paper's 3-D DASS experiment on the default camera, with our
learner's settings (services/learning/configs.py) and a 2 mm tolerance where the paper's is 5 mm.
All poses and points are in the robot base frame (the UR controller's DH base frame); lengths are
metres unless a name says otherwise.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, field_validator, model_validator

from services.learning.configs import BaselineConfigs, PPOConfig
from services.robot import arm_calibration, arms

if TYPE_CHECKING:  # imported where used: scipy's import is a third of `handeye --help`'s start-up
    from services.task.camera import CameraPose

# ppo: ours, the paper's. The rest are Stable-Baselines3's, on the same env (services/learning/baselines.py);
# services.learning.learners.LEARNERS has one learner for each.
Algorithm = Literal["ppo", "sac", "ddpg", "sb3-ppo"]
ALGORITHMS: tuple[str, ...] = get_args(Algorithm)
ShapingKind = Literal["static", "adaptive", "dass"]
PAPER_TOLERANCE_M = 0.005  # the paper's d (§V): Tables 2-4 and the peer comparison use it

# A camera on a stand across the cell, 1.7 m from the centre of the 3-D box, looking down at it
# and rolled 7 degrees on its bracket: rotated with respect to the base on all three axes, as a
# real eye-to-hand camera is. Made with camera.look_at((-2.1, -0.9, 0.8), box centre, roll 7).
DEFAULT_CAMERA_POSITION_M = (-2.1, -0.9, 0.8)
DEFAULT_CAMERA_QUATERNION_WXYZ = (0.213582, 0.477468, 0.732373, 0.435932)


class _Strict(BaseModel):
    # Numbers are StrictInt / StrictFloat: a JSON true is no dimension and "1" no seed (both were
    # coerced to 1); an int is still a float.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# The arms of services/robot/arms.py: CB3 and e-Series.
Robot = Literal["ur3", "ur5", "ur10", "ur3e", "ur5e", "ur10e", "ur16e"]
assert get_args(Robot) == arms.ROBOT_NAMES, "the spec's robots and the arm table must agree"
Six = tuple[StrictFloat, StrictFloat, StrictFloat, StrictFloat, StrictFloat, StrictFloat]


class DHDeltas(_Strict):
    """The controller's calibration.conf, ``[mounting]``: what its factory calibration adds to the
    nominal DH (radians, metres). The parallel joints' d deltas can be hundreds of metres (the fit
    slides joint 2-4 axes along themselves); the chain they make is what is checked."""

    delta_theta: Six
    delta_a: Six
    delta_d: Six
    delta_alpha: Six

    @field_validator("delta_theta", "delta_a", "delta_d", "delta_alpha")
    @classmethod
    def _sane(cls, v: Six) -> Six:
        if max(abs(x) for x in v) > 1000:
            raise ValueError("each delta must be within 1000 (metres or radians)")
        return v


class YamlJoint(_Strict):
    """One joint origin of the kinematics YAML (metres, radians)."""

    x: StrictFloat = Field(ge=-10, le=10)
    y: StrictFloat = Field(ge=-10, le=10)
    z: StrictFloat = Field(ge=-10, le=10)
    roll: StrictFloat = Field(ge=-7, le=7)
    pitch: StrictFloat = Field(ge=-7, le=7)
    yaw: StrictFloat = Field(ge=-7, le=7)


class KinematicsYaml(_Strict):
    """The ``kinematics:`` mapping of ur_calibration's YAML (ur_description's kinematics file)."""

    shoulder: YamlJoint
    upper_arm: YamlJoint
    forearm: YamlJoint
    wrist_1: YamlJoint
    wrist_2: YamlJoint
    wrist_3: YamlJoint
    hash: str | None = Field(None, max_length=100)


class ArmKinematics(_Strict):
    """A real arm's own kinematics, in one of its two formats (services/robot/arm_calibration.py):
    the controller's DH ``deltas`` or ur_calibration's ``kinematics`` YAML (with the order its
    roll/pitch/yaw were written in). ``handeye kinematics FILE`` prints this from either file."""

    # The schema says what _one_format enforces (a null is as good as leaving a format out):
    # exactly one of the two is an object.
    model_config = ConfigDict(
        json_schema_extra={
            "oneOf": [
                {"required": [name], "properties": {name: {"type": "object"}}}
                for name in ("deltas", "kinematics")
            ]
        }
    )

    deltas: DHDeltas | None = None
    kinematics: KinematicsYaml | None = None
    rpy_order: Literal["ur_calibration", "urdf"] = Field(
        "ur_calibration", description="ur_calibration: R = Rx Ry Rz as it writes them; urdf: Rz Ry Rx"
    )
    source: str = Field("", max_length=200, description="where these came from (a file name), for the record")

    @model_validator(mode="after")
    def _one_format(self) -> ArmKinematics:
        if (self.deltas is None) == (self.kinematics is None):
            raise ValueError("give exactly one of 'deltas' (calibration.conf) or 'kinematics' (the YAML)")
        return self

    def arm(self, robot: str) -> arms.Arm:
        """The named arm with this chain; ValueError when the chain is not that arm's."""
        return _calibrated_arm(self, robot)


# A model's kinematics are asked for on every /act, env and stop-rule screen: the chain and its
# check (64 flange poses) are made once per (kinematics, robot). Errors are not cached.
@functools.lru_cache(maxsize=64)
def _calibrated_arm(kinematics: ArmKinematics, robot: str) -> arms.Arm:
    nominal = arms.arm(robot)
    if kinematics.deltas is not None:
        source = kinematics.source or "calibration.conf deltas"
        chain = arm_calibration.chain_from_deltas(nominal, kinematics.deltas.model_dump(), source)
    else:
        assert kinematics.kinematics is not None
        source = kinematics.source or "kinematics YAML"
        joints = kinematics.kinematics.model_dump(exclude={"hash"})
        chain = arm_calibration.chain_from_yaml_joints(joints, kinematics.rpy_order, source)
    off_m = arm_calibration.departure_m(nominal, chain)
    if off_m > arm_calibration.MAX_DEPARTURE_M:
        raise ValueError(
            f"these kinematics move the flange up to {off_m * 1e3:.0f} mm from the nominal "
            f"{nominal.label}'s (a calibration moves it a few mm; at most "
            f"{arm_calibration.MAX_DEPARTURE_M * 1e3:.0f} is accepted): they are another arm's, "
            "or in other units"
        )
    return nominal.calibrated(chain)


class StaticReward(_Strict):
    """Eq. (3): reward ``m`` while TTD > d, ``n`` within it (d is the spec's ``tolerance_m``)."""

    m: StrictFloat = 0.0
    n: StrictFloat = 2.0


class Shaping(_Strict):
    """Reward and action shaping, each ``static`` (3)/(4), ``adaptive`` (12)/(13) or ``dass`` (14)/(15)."""

    reward: ShapingKind = "dass"
    action: ShapingKind = "dass"
    thresholds_m: tuple[StrictFloat, StrictFloat, StrictFloat] = Field(
        (0.173, 0.0866, 0.0433), description="DASS TTD tiers a > b > c (eq. 16)"
    )
    reward_gains: tuple[StrictFloat, StrictFloat, StrictFloat, StrictFloat] = Field(
        (10.0, 20.0, 40.0, 80.0), description="DASS reward gains delta_1..4, far to near (eq. 16)"
    )
    action_gains_m: tuple[StrictFloat, StrictFloat, StrictFloat, StrictFloat] = Field(
        (0.1, 0.05, 0.025, 0.0125), description="DASS action gains phi_1..4 in metres (eq. 17)"
    )
    k: StrictFloat = Field(1.0, gt=0, le=1e4, description="progress reward amplification (eq. 12)")
    lambda_m: StrictFloat = Field(0.05, gt=0, le=1.0, description="adaptive action gain (eq. 13)")
    static_reward: StaticReward = StaticReward()
    static_noise: StrictFloat = Field(
        0.1, ge=0, le=1, description="omega of eq. (4): exploration noise, clipped to +-0.1"
    )

    @field_validator("thresholds_m")
    @classmethod
    def _thresholds_decrease(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        for i, t in enumerate(v):
            if t <= 0:
                raise ValueError(f"thresholds_m[{i}]={t} must be positive")
        for i in range(1, len(v)):
            if not v[i] < v[i - 1]:
                raise ValueError(
                    f"thresholds_m[{i}]={v[i]} must be smaller than thresholds_m[{i - 1}]={v[i - 1]}"
                    " (DASS tiers are strictly decreasing)"
                )
        return v

    @field_validator("reward_gains")
    @classmethod
    def _reward_gains_grow(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        for i in range(1, len(v)):
            if v[i] < v[i - 1]:
                raise ValueError(
                    f"reward_gains[{i}]={v[i]} is smaller than reward_gains[{i - 1}]={v[i - 1]}:"
                    " the DASS rule says the reward gain must not fall as TTD shrinks"
                )
        return v

    @field_validator("action_gains_m")
    @classmethod
    def _action_gains_shrink(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        for i, g in enumerate(v):
            if not 0 < g <= 1.0:
                raise ValueError(f"action_gains_m[{i}]={g} must be in (0, 1] metres")
        for i in range(1, len(v)):
            if v[i] > v[i - 1]:
                raise ValueError(
                    f"action_gains_m[{i}]={v[i]} is larger than action_gains_m[{i - 1}]={v[i - 1]}:"
                    " the DASS rule says the action gain must not grow as TTD shrinks"
                )
        return v


class CameraRange(_Strict):
    """Placements around the nominal camera pose: each episode draws a rotation about each camera
    axis, uniform in +-``rotation_deg``, and a shift along each base axis, uniform in +-``position_m``.
    A model trained so reaches targets for placements it never saw (``/predict`` says whether a
    placement is inside the range)."""

    rotation_deg: StrictFloat = Field(0.0, ge=0, le=45, description="+- degrees about each camera axis")
    position_m: StrictFloat = Field(0.0, ge=0, le=0.5, description="+- metres along each base axis")


class CameraSpec(_Strict):
    """Pose of the camera (OpenCV optical axes) in the base frame, and its measurement noise."""

    position_m: tuple[StrictFloat, StrictFloat, StrictFloat] = DEFAULT_CAMERA_POSITION_M
    quaternion_wxyz: tuple[StrictFloat, StrictFloat, StrictFloat, StrictFloat] = (
        DEFAULT_CAMERA_QUATERNION_WXYZ
    )
    noise_mm: StrictFloat = Field(0.0, ge=0, le=50, description="std of Gaussian noise on each seen point")
    depth_noise_mm: StrictFloat | None = Field(
        None,
        ge=0,
        le=50,
        description="std along the line of sight to each seen point, where noise_mm is then the std "
        "across it (per axis): one camera and markers see depth about ten times worse than across "
        "the image (e.g. noise_mm 0.05, depth_noise_mm 0.5). None: noise_mm on every axis",
    )
    randomise: CameraRange | None = Field(
        None, description="train on random placements around this pose (None: this pose only)"
    )

    @field_validator("position_m")
    @classmethod
    def _position_sane(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if max(abs(c) for c in v) > 20:
            raise ValueError("camera position must be within 20 m of the robot base")
        return v

    @field_validator("quaternion_wxyz")
    @classmethod
    def _unit_quaternion(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        norm = math.sqrt(sum(c * c for c in v))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(
                f"quaternion_wxyz must be a unit quaternion (w, x, y, z); its norm is {norm:.6g}"
            )
        return tuple(c / norm for c in v)

    @property
    def along_noise_mm(self) -> float:
        """The noise along the line of sight: ``depth_noise_mm``, else ``noise_mm``."""
        return self.noise_mm if self.depth_noise_mm is None else self.depth_noise_mm

    @property
    def rms_noise_mm(self) -> float:
        """The noise as one number: the RMS per axis over the two axes across and the one along."""
        return math.sqrt((2 * self.noise_mm**2 + self.along_noise_mm**2) / 3)

    def pose(self) -> CameraPose:
        """This camera's pose (the nominal one, for a spec that randomises it)."""
        from services.task.camera import CameraPose

        return CameraPose.from_quaternion(self.position_m, self.quaternion_wxyz)


class Box(_Strict):
    """An axis-aligned box in the base frame; ``lo == hi`` on an axis fixes that coordinate."""

    lo: tuple[StrictFloat, StrictFloat, StrictFloat]
    hi: tuple[StrictFloat, StrictFloat, StrictFloat]

    @model_validator(mode="after")
    def _ordered(self) -> Box:
        for i, (lo, hi) in enumerate(zip(self.lo, self.hi, strict=True)):
            if lo > hi:
                raise ValueError(f"lo[{i}]={lo} is above hi[{i}]={hi}")
        return self


class Budget(_Strict):
    max_episodes: StrictInt = Field(1 << 20, ge=1, le=1 << 24, description="Table 1: 2^20")
    max_seconds: StrictFloat = Field(600.0, gt=0, le=7 * 24 * 3600)
    stop_at_success: StrictFloat | None = Field(
        0.99, gt=0, le=1, description="stop once held-out success reaches this (None: never)"
    )
    stop_at_median_error_mm: StrictFloat | None = Field(
        2.0, gt=0, le=100, description="...and the held-out median final error is within this"
    )


class WarmStart(_Strict):
    """Start from a registered model instead of from scratch: for a camera that has moved, a
    fine-tuning of the old policy needs far fewer episodes than a new one."""

    model_id: str = Field(
        pattern=r"^[0-9a-f]{32}$", description="id of a registered model of algorithm ppo, same dimension"
    )


class JobSpec(_Strict):
    # Examples for the OpenAPI (client generators and /docs): every field has a default.
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {"dimension": 3},
                {"dimension": 3, "robot": "ur10e", "seed": 1, "budget": {"max_seconds": 120}},
                {
                    "dimension": 3,
                    "camera": {"randomise": {"rotation_deg": 20, "position_m": 0.1}},
                    "budget": {"stop_at_success": 0.995},
                },
            ]
        }
    )

    robot: Robot = Field(
        "ur10", description="the arm: CB3 ur3/ur5/ur10 (the paper's) or e-Series ur3e/ur5e/ur10e/ur16e"
    )
    kinematics: ArmKinematics | None = Field(
        None, description="the arm's own calibrated kinematics (None: its nominal DH); the model keeps them"
    )
    dimension: StrictInt = Field(3, ge=1, le=3, description="target-space dimension (paper's boxes)")
    algorithm: Algorithm = "ppo"
    shaping: Shaping = Shaping()
    camera: CameraSpec = CameraSpec()
    # 2 mm, not the paper's 5 (PAPER_TOLERANCE_M): an episode ends the moment the tip is within the
    # tolerance, so a 5 mm model stops wherever it first gets inside 5 mm (median ~3.5 mm) and the
    # stop rule's 2 mm median never fires; at 2 mm the same learner stops in 10-20k env steps with
    # a median of ~1.5 mm (docs/reproduction.md, "What changed").
    tolerance_m: StrictFloat = Field(
        0.002, gt=0, le=0.1, description="success when TTD <= this (paper: 0.005)"
    )
    seed: StrictInt = Field(0, ge=0, lt=2**31)
    budget: Budget = Budget()
    sim: Literal["physics", "kinematic"] = Field(
        "physics", description="physics: MuJoCo dynamics with the UR10's position servos"
    )
    target_box_m: Box | None = Field(None, description="override of the paper's box (base frame)")
    max_steps: StrictInt = Field(16, ge=1, le=256, description="steps an episode (Table 1: 2^4)")
    eval_episodes: StrictInt = Field(1000, ge=1, le=100_000)
    eval_seed: StrictInt = Field(1_000_003, ge=0, lt=2**31)
    ppo: PPOConfig = Field(default_factory=PPOConfig)
    sb3: BaselineConfigs = Field(
        default_factory=BaselineConfigs, description="SB3 peers' hyper-parameters, by algorithm"
    )
    warm_start: WarmStart | None = Field(None, description="service only: fine-tune a registered model")
    retries: StrictInt = Field(
        0, ge=0, le=1, description="service only: run again once if the worker dies mid-job"
    )

    @model_validator(mode="after")
    def _kinematics_fit_the_robot(self) -> JobSpec:
        if self.kinematics is not None:
            self.kinematics.arm(self.robot)  # raises with the reason
        return self

    def arm(self) -> arms.Arm:
        """The arm this job trains on: ``robot``, with its ``kinematics`` if given."""
        return arms.arm(self.robot) if self.kinematics is None else self.kinematics.arm(self.robot)

    @model_validator(mode="after")
    def _warm_start_is_ours(self) -> JobSpec:
        if self.warm_start is not None and self.algorithm != "ppo":
            raise ValueError(
                f"warm_start is for algorithm 'ppo' (ours); this job's algorithm is {self.algorithm!r}"
            )
        return self
