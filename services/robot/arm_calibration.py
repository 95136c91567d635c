"""A real UR's own kinematics: the factory calibration its controller carries, in either of the two
formats users have, turned into the arm's JointChain (services/robot/chain.py).

- The controller's ``calibration.conf`` (``[mounting]``: ``delta_theta``, ``delta_a``, ``delta_d``,
  ``delta_alpha``, six each, radians and metres): the deltas add to the nominal DH,
  T_i = Rz(theta_i + dtheta_i + q_i) Tz(d_i + dd_i) Tx(a_i + da_i) Rx(alpha_i + dalpha_i), as
  Universal_Robots_ROS_Driver's ur_calibration builds it (src/calibration.cpp, buildChain) from
  the KinematicsInfo the controller sends on port 30001 (nominal + delta, element-wise).
- The kinematics YAML that ur_calibration writes and ur_description reads (``kinematics:`` with
  shoulder, upper_arm, forearm, wrist_1, wrist_2, wrist_3, each x y z roll pitch yaw, and a
  ``hash``): joint i's origin is Trans(x, y, z) R(roll, pitch, yaw), chain from the controller's
  base (base_link_inertia) to wrist_3_link (tool0, the flange). ur_calibration writes the angles
  with Eigen's eulerAngles(0, 1, 2), R = Rx(roll) Ry(pitch) Rz(yaw), while URDF reads the same
  triple as Rz(yaw) Ry(pitch) Rx(roll): for a calibrated arm the two differ by up to ~0.04 mm
  (equal for the nominal files). ``rpy_order="ur_calibration"`` (the default) reproduces the
  controller's DH-with-deltas exactly; ``"urdf"`` reads the file as ROS does.

Both give a chain; a chain that moves the tip far from the nominal arm's is another arm's (or a
unit error) and is refused (``departure_m``).
"""

from __future__ import annotations

import configparser
import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
import yaml

from services.robot.arms import Arm
from services.robot.chain import JointChain
from services.yaml_errors import yaml_problem

YAML_JOINTS = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
DELTA_KEYS = ("delta_theta", "delta_a", "delta_d", "delta_alpha")
RpyOrder = Literal["ur_calibration", "urdf"]
# A calibrated chain moves the tip by a few millimetres; 20 mm is another arm's or a unit error.
MAX_DEPARTURE_M = 0.02


def chain_from_deltas(
    arm: Arm, deltas: Mapping[str, Sequence[float]], source: str = "calibration.conf"
) -> JointChain:
    """The chain of ``arm``'s nominal DH plus the controller's deltas (calibration.conf's keys)."""
    dtheta, da, dd, dalpha = (np.asarray(deltas[key], float) for key in DELTA_KEYS)
    return JointChain.from_dh(
        np.array(arm.d_m) + dd, np.array(arm.a_m) + da, np.array(arm.alpha_rad) + dalpha, dtheta, source
    )


def _rotation(roll: float, pitch: float, yaw: float, order: RpyOrder) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return Rx @ Ry @ Rz if order == "ur_calibration" else Rz @ Ry @ Rx


def chain_from_yaml_joints(
    joints: Mapping[str, Mapping[str, float]],
    rpy_order: RpyOrder = "ur_calibration",
    source: str = "kinematics YAML",
) -> JointChain:
    """The chain of the kinematics YAML's six joint origins (its ``kinematics:`` mapping)."""
    origins = []
    for name in YAML_JOINTS:
        joint = joints[name]
        T = np.eye(4)
        T[:3, :3] = _rotation(joint["roll"], joint["pitch"], joint["yaw"], rpy_order)
        T[:3, 3] = joint["x"], joint["y"], joint["z"]
        origins.append(T)
    return JointChain.from_matrices(origins, np.eye(4), source)


def departure_m(arm: Arm, chain: JointChain) -> float:
    """How far ``chain`` moves the flange from ``arm``'s nominal one, at most, over a fixed spread of
    joint vectors (m): millimetres for a calibration of this arm, decimetres for another arm's."""
    q = np.random.default_rng(0).uniform(-math.pi, math.pi, (64, 6))
    nominal = arm.nominal.chain().flange_poses(q)[:, :3, 3]
    return float(np.max(np.linalg.norm(chain.flange_poses(q)[:, :3, 3] - nominal, axis=1)))


def read_kinematics_file(text: str) -> dict[str, Any]:
    """The JSON form (``{"deltas": {...}}`` or ``{"kinematics": {...}}``) of a calibration.conf or a
    kinematics YAML's text; ValueError says what the text is not."""
    if "[mounting]" in text:
        return {"deltas": _mounting_deltas(text)}
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"neither a calibration.conf ([mounting]) nor YAML: {yaml_problem(exc)}") from None
    if not isinstance(document, dict) or not isinstance(document.get("kinematics"), dict):
        raise ValueError(
            "neither a calibration.conf (a [mounting] section with delta_theta, delta_a, delta_d, "
            "delta_alpha) nor a kinematics YAML (a 'kinematics:' mapping of shoulder ... wrist_3)"
        )
    return {"kinematics": document["kinematics"]}


def _mounting_deltas(text: str) -> dict[str, list[float]]:
    """The DH deltas of a calibration.conf's [mounting] section; ValueError names the key that is
    missing or holds something else than numbers."""
    parser = configparser.ConfigParser(inline_comment_prefixes=("#",))
    try:
        parser.read_string(text)
    except configparser.Error as exc:  # its text spans lines, one per bad line of the file
        raise ValueError(f"not a calibration.conf: {' '.join(str(exc).split())}") from None
    section = parser["mounting"]
    missing = [key for key in DELTA_KEYS if key not in section]
    if missing:
        raise ValueError(f"calibration.conf's [mounting] lacks {', '.join(missing)}")
    deltas = {}
    for key in DELTA_KEYS:
        try:
            deltas[key] = [float(v) for v in section[key].strip(" []").split(",")]
        except ValueError:
            raise ValueError(
                f"calibration.conf's [mounting] {key} must be a list of numbers, [v1, ..., v6], "
                f"got {section[key][:60]!r}"
            ) from None
    return deltas


def random_deltas(
    seed: int, max_length_m: float = 0.002, max_zero_rad: float = math.radians(0.05)
) -> dict[str, list[float]]:
    """A made-up factory calibration: each a and d off by up to ``max_length_m``, each joint zero by
    up to ``max_zero_rad`` (uniform), the twists exact; for a simulated cell whose arm is not the
    nominal one (it keeps them to itself, as it keeps its camera)."""
    rng = np.random.default_rng(seed)
    return {
        "delta_theta": rng.uniform(-max_zero_rad, max_zero_rad, 6).tolist(),
        "delta_a": rng.uniform(-max_length_m, max_length_m, 6).tolist(),
        "delta_d": rng.uniform(-max_length_m, max_length_m, 6).tolist(),
        "delta_alpha": [0.0] * 6,
    }


def perturbed_arm(
    arm: Arm, seed: int, max_length_m: float = 0.002, max_zero_rad: float = math.radians(0.05)
) -> Arm:
    """``arm`` off its nominal DH by :func:`random_deltas` (a simulated cell's real arm)."""
    deltas = random_deltas(seed, max_length_m, max_zero_rad)
    return arm.calibrated(chain_from_deltas(arm, deltas, f"perturbed (seed {seed})"))
