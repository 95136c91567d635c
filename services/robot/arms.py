"""The UR arms this service knows, one table each: the DH geometry that drives the kinematics, the
MuJoCo model (services/robot/model.py) and the workspace placement, and the inertia and drive
limits the model's dynamics use.

Sources (UR's published figures, as Universal Robots' ROS description repeats them):
- DH parameters, link masses and centres of mass: Universal Robots, "DH parameters for
  calculations of kinematics and dynamics" (universal-robots.com/articles/ur/application-
  installation/dh-parameters-for-calculations-of-kinematics-and-dynamics/); the same numbers are in
  UniversalRobots/Universal_Robots_ROS2_Description, config/<arm>/physical_parameters.yaml and
  default_kinematics.yaml.
- Joint limits, speeds and torques: the same repository's config/<arm>/joint_limits.yaml (position
  +-2 pi, the elbow +-pi as ur_description limits it; the UR3s' continuous wrist_3 kept at +-2 pi).
- Payload and reach: the arms' data sheets.
(Read at UniversalRobots/Universal_Robots_ROS2_Description 2221ec0f, 2024-10; its ur10e centres of
mass equal the ur10's, as the file has them.)

Every arm has the same structure (the UR's: shoulder_pan and the three parallel joints 2-4), so
one closed-form IK serves them all. The DH convention is the standard one:
T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from services.robot.chain import JointChain

_HALF_PI = math.pi / 2
_TWO_PI = 2 * math.pi
ALPHA_RAD = (_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0)  # the same for every UR
# +-2 pi on every joint, the elbow +-pi (joint_limits.yaml, every arm).
Q_LIMIT_RAD = (_TWO_PI, _TWO_PI, math.pi, _TWO_PI, _TWO_PI, _TWO_PI)


@dataclass(frozen=True)
class Arm:
    """One UR arm model: nominal geometry, inertia and drive limits.

    ``d_m``, ``a_m``: the six DH d and a (metres); ``link_mass_kg`` and ``link_com_m``: each link's
    mass and centre of mass in its own DH frame k (UR's table); ``torque_limit_nm`` and
    ``speed_limit_rad_s``: each joint's rated peak torque and speed. ``damping`` and ``armature``
    are the MuJoCo model's motor model (services/robot/model.py): damping = the torque limit over
    the no-load speed (0.83 of the rated speed: the joints push each other, so the observed peaks
    stay within the rated speeds), armature the rotor inertia reflected through the ~100:1
    harmonic drive, by drive size. ``size`` scales the UR10's link radii for the visual capsules
    and the solid-cylinder inertias (the table gives masses and centres only)."""

    name: str
    label: str
    d_m: tuple[float, float, float, float, float, float]
    a_m: tuple[float, float, float, float, float, float]
    link_mass_kg: tuple[float, float, float, float, float, float]
    link_com_m: tuple[tuple[float, float, float], ...]
    torque_limit_nm: tuple[float, float, float, float, float, float]
    speed_limit_rad_s: tuple[float, float, float, float, float, float]
    damping: tuple[float, float, float, float, float, float]
    armature: tuple[float, float, float, float, float, float]
    payload_kg: float
    reach_m: float
    size: float
    alpha_rad: tuple[float, float, float, float, float, float] = ALPHA_RAD
    q_limit_rad: tuple[float, float, float, float, float, float] = Q_LIMIT_RAD
    # This arm's own chain, as its controller's calibration measured it; None: the nominal DH.
    calibration: JointChain | None = None

    def chain(self) -> JointChain:
        """The chain the forward kinematics follows: the calibrated one, or the nominal DH's."""
        return self.calibration or JointChain.from_dh(self.d_m, self.a_m, self.alpha_rad)

    def calibrated(self, chain: JointChain | None) -> Arm:
        """This arm with its own measured chain (None: back to the nominal DH)."""
        return replace(self, calibration=chain)

    @property
    def nominal(self) -> Arm:
        return self.calibrated(None)

    def dh_record(self) -> dict[str, list[float]]:
        """The nominal DH as plain JSON lists (a model's geometry record)."""
        return {"d_m": list(self.d_m), "a_m": list(self.a_m), "alpha_rad": list(self.alpha_rad)}


_PI = math.pi
UR3 = Arm(
    name="ur3",
    label="UR3",
    d_m=(0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819),
    a_m=(0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0),
    link_mass_kg=(2.0, 3.42, 1.26, 0.8, 0.8, 0.35),
    link_com_m=(
        (0.0, -0.02, 0.0),
        (0.13, 0.0, 0.1157),
        (0.05, 0.0, 0.0238),
        (0.0, 0.0, 0.01),
        (0.0, 0.0, 0.01),
        (0.0, 0.0, -0.02),
    ),
    torque_limit_nm=(56.0, 56.0, 28.0, 12.0, 12.0, 12.0),
    speed_limit_rad_s=(_PI, _PI, _PI, 2 * _PI, 2 * _PI, 2 * _PI),
    damping=(21.5, 21.5, 10.7, 2.3, 2.3, 2.3),
    armature=(0.1, 0.1, 0.05, 0.02, 0.02, 0.02),
    payload_kg=3.0,
    reach_m=0.5,
    size=0.55,
)
UR5 = Arm(
    name="ur5",
    label="UR5",
    d_m=(0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823),
    a_m=(0.0, -0.425, -0.39225, 0.0, 0.0, 0.0),
    link_mass_kg=(3.7, 8.393, 2.33, 1.219, 1.219, 0.1879),
    link_com_m=(
        (0.0, -0.02561, 0.00193),
        (0.2125, 0.0, 0.11336),
        (0.15, 0.0, 0.0265),
        (0.0, -0.0018, 0.01634),
        (0.0, 0.0018, 0.01634),
        (0.0, 0.0, -0.001159),
    ),
    torque_limit_nm=(150.0, 150.0, 150.0, 28.0, 28.0, 28.0),
    speed_limit_rad_s=(_PI, _PI, _PI, _PI, _PI, _PI),
    damping=(57.5, 57.5, 57.5, 10.7, 10.7, 10.7),
    armature=(0.5, 0.5, 0.5, 0.05, 0.05, 0.05),
    payload_kg=5.0,
    reach_m=0.85,
    size=0.75,
)
UR10 = Arm(
    name="ur10",
    label="UR10",
    d_m=(0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922),
    a_m=(0.0, -0.612, -0.5723, 0.0, 0.0, 0.0),
    link_mass_kg=(7.1, 12.7, 4.27, 2.0, 2.0, 0.365),
    link_com_m=(
        (0.021, 0.0, 0.027),
        (0.38, 0.0, 0.158),
        (0.24, 0.0, 0.068),
        (0.0, 0.007, 0.018),
        (0.0, 0.007, 0.018),
        (0.0, 0.0, -0.026),
    ),
    torque_limit_nm=(330.0, 330.0, 150.0, 56.0, 56.0, 56.0),
    speed_limit_rad_s=(2 * _PI / 3, 2 * _PI / 3, _PI, _PI, _PI, _PI),
    # The tuned model of the paper's arm (measured, services/robot/model.py): the elbow's damping
    # uses the big joints' no-load speed.
    damping=(190.0, 190.0, 86.0, 20.5, 20.5, 20.5),
    armature=(1.0, 1.0, 0.5, 0.1, 0.1, 0.1),
    payload_kg=10.0,
    reach_m=1.3,
    size=1.0,
)
UR3E = Arm(
    name="ur3e",
    label="UR3e",
    d_m=(0.15185, 0.0, 0.0, 0.13105, 0.08535, 0.0921),
    a_m=(0.0, -0.24355, -0.2132, 0.0, 0.0, 0.0),
    link_mass_kg=(1.98, 3.4445, 1.437, 0.871, 0.805, 0.261),
    link_com_m=(
        (0.0, -0.02, 0.0),
        (0.13, 0.0, 0.1157),
        (0.05, 0.0, 0.0238),
        (0.0, 0.0, 0.01),
        (0.0, 0.0, 0.01),
        (0.0, 0.0, -0.02),
    ),
    torque_limit_nm=(54.0, 54.0, 28.0, 9.0, 9.0, 9.0),
    speed_limit_rad_s=(_PI, _PI, _PI, 2 * _PI, 2 * _PI, 2 * _PI),
    damping=(20.7, 20.7, 10.7, 1.73, 1.73, 1.73),
    armature=(0.1, 0.1, 0.05, 0.02, 0.02, 0.02),
    payload_kg=3.0,
    reach_m=0.5,
    size=0.55,
)
UR5E = Arm(
    name="ur5e",
    label="UR5e",
    d_m=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
    a_m=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
    link_mass_kg=(3.761, 8.058, 2.846, 1.37, 1.3, 0.365),
    link_com_m=(
        (0.0, -0.02561, 0.00193),
        (0.2125, 0.0, 0.11336),
        (0.15, 0.0, 0.0265),
        (0.0, -0.0018, 0.01634),
        (0.0, 0.0018, 0.01634),
        (0.0, 0.0, -0.001159),
    ),
    torque_limit_nm=(150.0, 150.0, 150.0, 28.0, 28.0, 28.0),
    speed_limit_rad_s=(_PI, _PI, _PI, _PI, _PI, _PI),
    damping=(57.5, 57.5, 57.5, 10.7, 10.7, 10.7),
    armature=(0.5, 0.5, 0.5, 0.05, 0.05, 0.05),
    payload_kg=5.0,
    reach_m=0.85,
    size=0.75,
)
UR10E = Arm(
    name="ur10e",
    label="UR10e",
    d_m=(0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655),
    a_m=(0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0),
    link_mass_kg=(7.369, 13.051, 3.989, 2.1, 1.98, 0.615),
    link_com_m=(
        (0.021, 0.0, 0.027),
        (0.38, 0.0, 0.158),
        (0.24, 0.0, 0.068),
        (0.0, 0.007, 0.018),
        (0.0, 0.007, 0.018),
        (0.0, 0.0, -0.026),
    ),
    torque_limit_nm=(330.0, 330.0, 150.0, 54.0, 54.0, 54.0),
    speed_limit_rad_s=(2 * _PI / 3, 2 * _PI / 3, _PI, _PI, _PI, _PI),
    damping=(190.0, 190.0, 57.5, 20.7, 20.7, 20.7),
    armature=(1.0, 1.0, 0.5, 0.1, 0.1, 0.1),
    payload_kg=12.5,
    reach_m=1.3,
    size=1.0,
)
UR16E = Arm(
    name="ur16e",
    label="UR16e",
    d_m=(0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655),
    a_m=(0.0, -0.4784, -0.36, 0.0, 0.0, 0.0),
    link_mass_kg=(7.369, 10.45, 4.321, 2.18, 2.033, 0.907),
    link_com_m=(
        (0.0, -0.016, 0.03),
        (0.302, 0.0, 0.16),
        (0.194, 0.0, 0.065),
        (0.0, -0.009, 0.011),
        (0.0, 0.018, 0.012),
        (0.0, 0.0, -0.044),
    ),
    torque_limit_nm=(330.0, 330.0, 150.0, 54.0, 54.0, 54.0),
    speed_limit_rad_s=(2 * _PI / 3, 2 * _PI / 3, _PI, _PI, _PI, _PI),
    damping=(190.0, 190.0, 57.5, 20.7, 20.7, 20.7),
    armature=(1.0, 1.0, 0.5, 0.1, 0.1, 0.1),
    payload_kg=16.0,
    reach_m=0.9,
    size=1.0,
)

ARMS: dict[str, Arm] = {arm.name: arm for arm in (UR3, UR5, UR10, UR3E, UR5E, UR10E, UR16E)}
ROBOT_NAMES = tuple(ARMS)
DEFAULT_ROBOT = "ur10"  # the paper's arm


def arm(name: str) -> Arm:
    """The arm of that name (one of ROBOT_NAMES); KeyError names the known ones."""
    try:
        return ARMS[name]
    except KeyError:
        raise KeyError(f"unknown robot {name!r}; known: {', '.join(ROBOT_NAMES)}") from None
