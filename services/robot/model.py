"""The MuJoCo model of any UR arm, built from its table (services/robot/arms.py).

``ur_arm.xml`` holds the structure every UR shares (options, defaults, the six bodies, the needle,
the camera and target mocaps, the servos), written out with the UR10's numbers. ``arm_spec`` sets
every arm-specific number from the arm's table, so the UR10 built here is that file and a UR5e is
the same model with its own geometry, inertia and drives:

- body k sits at the chain's joint origin O_k (services/robot/chain.py): the nominal DH's fixed
  part of transform k-1, or a calibrated arm's measured one; the flange and tip sites at the
  chain's flange pose, so the model's FK is the arm's FK;
- link inertials: UR's masses and centres of mass (given in DH frame k, moved into body k by the
  fixed part of DH transform k), inertias of solid cylinders of the link's size;
- the motor model (damping, armature, torque limits) from the table; the servo gains from the
  joint-space inertia I (mass matrix diagonal, armature included) in the arm's home pose:
  kp = omega^2 I and kv = 2 omega I - damping (critically damped together with the motor
  damping; kv 0 where the damping alone exceeds it), omega 60 rad/s for the big joints and 100 for
  the wrists, as tuned on the UR10 (the file's comments say how).
"""

from __future__ import annotations

import functools
from pathlib import Path

import mujoco
import numpy as np

from services.robot import kinematics, workspace
from services.robot.arms import UR10, Arm
from services.robot.chain import dh_transform

TEMPLATE_PATH = Path(__file__).with_name("ur_arm.xml")
BODIES = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
# The servos' natural frequencies (rad/s): big joints, wrists.
OMEGA_RAD_S = (60.0, 60.0, 60.0, 100.0, 100.0, 100.0)
# The UR10's link radii (m); ``Arm.size`` scales them for the others.
_RADIUS_M = (0.075, 0.06, 0.045, 0.045, 0.045, 0.045)
# Cylinder lengths of the links without a DH length of their own (m, the UR10's; scaled by size).
_SHOULDER_LENGTH_M, _WRIST_LENGTH_M, _FLANGE_LENGTH_M = 0.18, 0.12, 0.04


def _round_inertia(value: float) -> float:
    """The hand-written UR10 model's precision: 0.1 g m^2, two figures below 1 g m^2."""
    return round(value, 4) if value >= 1e-3 else float(f"{value:.2g}")


def _cylinder_inertia(mass_kg: float, radius_m: float, length_m: float, axis: int) -> list[float]:
    """Principal inertias (kg m^2) of a solid cylinder along body axis ``axis`` (0: x, 2: z)."""
    along = mass_kg * radius_m**2 / 2
    across = mass_kg * (3 * radius_m**2 + length_m**2) / 12
    inertia = [across, across, across]
    inertia[axis] = along
    return [_round_inertia(v) for v in inertia]


def _quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, float).reshape(9))
    return q


def _set_pose(element: mujoco.MjsBody, T: np.ndarray) -> None:
    element.pos = T[:3, 3]
    element.quat = _quaternion_wxyz(T[:3, :3])


def _geometry(spec: mujoco.MjSpec, arm: Arm, tool_offset_m: np.ndarray) -> None:
    """Body poses, the flange and tip sites, the visual capsules and the link inertials."""
    chain = arm.chain()
    for name, T in zip(BODIES, chain.origin_matrices(), strict=True):
        _set_pose(spec.body(name), T)
    flange = np.array(chain.flange)
    s = arm.size
    d1, a2, a3 = arm.d_m[0], arm.a_m[1], arm.a_m[2]
    p_flange, p_tip = flange[:3, 3], flange[:3, 3] + flange[:3, :3] @ tool_offset_m
    # Visual capsules, as (from, to) in each body, the UR10's offsets scaled by size.
    capsules: dict[str, list[tuple[tuple[float, ...], tuple[float, ...]]]] = {
        "shoulder_link": [((0, 0, 0.06 * s), (0, 0, d1))],
        "upper_arm_link": [((0, 0, 0), (0, 0, 0.22 * s)), ((0, 0, 0.176 * s), (a2, 0, 0.176 * s))],
        "forearm_link": [((0, 0, 0.03 * s), (0, 0, 0.2 * s)), ((0, 0, 0.04 * s), (a3, 0, 0.04 * s))],
        "wrist_1_link": [((0, 0, 0), (0, 0, 0.2 * s))],
        "wrist_2_link": [((0, 0, 0.04 * s), (0, 0, 0.14 * s))],
        "wrist_3_link": [((0, 0, 0.04 * s), tuple(p_flange)), (tuple(p_flange), tuple(p_tip))],
    }
    r = [radius * s for radius in _RADIUS_M]
    radii: dict[str, list[float | None]] = {
        "shoulder_link": [r[0]],
        "upper_arm_link": [r[0], r[1]],
        "forearm_link": [r[1], r[2]],
        "wrist_1_link": [r[3]],
        "wrist_2_link": [r[4]],
        "wrist_3_link": [r[5], None],  # the needle keeps its 3 mm
    }
    for name in BODIES:
        for geom, (start, end), radius in zip(
            spec.body(name).geoms, capsules[name], radii[name], strict=True
        ):
            geom.fromto = [*start, *end]
            if radius is not None:
                geom.size = [radius, 0.0, 0.0]
    spec.geom("base").size = [0.075 * s, 0.04 * s, 0.0]
    spec.geom("base").pos = [0.0, 0.0, 0.04 * s]
    spec.site("flange").pos, spec.site("tip").pos = p_flange, p_tip
    spec.site("flange").quat = spec.site("tip").quat = _quaternion_wxyz(flange[:3, :3])

    lengths = (
        _SHOULDER_LENGTH_M * s,
        abs(a2),
        abs(a3),
        _WRIST_LENGTH_M * s,
        _WRIST_LENGTH_M * s,
        _FLANGE_LENGTH_M * s,
    )
    axes = (2, 0, 0, 2, 2, 2)  # the upper arm and forearm lie along their body x, the rest along z
    for k, name in enumerate(BODIES):
        body = spec.body(name)
        fixed = dh_transform(0.0, arm.d_m[k], arm.a_m[k], arm.alpha_rad[k])  # body k -> DH frame k
        body.mass = arm.link_mass_kg[k]
        body.ipos = fixed[:3, :3] @ np.array(arm.link_com_m[k]) + fixed[:3, 3]
        body.inertia = _cylinder_inertia(arm.link_mass_kg[k], _RADIUS_M[k] * s, lengths[k], axes[k])


def _drives(spec: mujoco.MjSpec, arm: Arm) -> None:
    """The motor model and the torque limits, before the gains."""
    for k, actuator in enumerate(spec.actuators):
        joint = spec.joint(actuator.target)
        joint.damping = [arm.damping[k], 0.0, 0.0]
        joint.armature = arm.armature[k]
        joint.range = [-arm.q_limit_rad[k], arm.q_limit_rad[k]]
        actuator.forcerange = [-arm.torque_limit_nm[k], arm.torque_limit_nm[k]]
        actuator.ctrlrange = [-arm.q_limit_rad[k], arm.q_limit_rad[k]]


def _servo_gains(spec: mujoco.MjSpec, arm: Arm, q_home_rad: np.ndarray) -> None:
    """kp, kv from the joint-space inertia at ``q_home_rad`` (3 figures, as tuned on the UR10)."""
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:] = q_home_rad
    mujoco.mj_forward(model, data)
    inertia = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, inertia)
    for k, actuator in enumerate(spec.actuators):
        i_kg_m2 = float(f"{inertia[k, k]:.3g}")
        kp = round(OMEGA_RAD_S[k] ** 2 * i_kg_m2, 1)
        kv = round(max(0.0, 2 * OMEGA_RAD_S[k] * i_kg_m2 - arm.damping[k]), 1)
        actuator.gainprm[0] = kp
        actuator.biasprm[1], actuator.biasprm[2] = -kp, -kv


def arm_spec(arm: Arm = UR10) -> mujoco.MjSpec:
    """The model of ``arm`` (its calibrated chain, if it has one) with the 15 cm needle, servos
    tuned in its home pose; an MjSpec, so a caller can add to it (the rendered cell's plates)."""
    spec = mujoco.MjSpec.from_file(str(TEMPLATE_PATH))
    spec.modelname = arm.name
    _geometry(spec, arm, kinematics.TOOL_OFFSET_M)
    _drives(spec, arm)
    _servo_gains(spec, arm, workspace.tuning_joints_rad(arm))
    return spec


@functools.cache
def compiled_model(arm: Arm = UR10) -> mujoco.MjModel:
    """The arm's compiled model, built once per process and arm and shared by every ArmSim."""
    return arm_spec(arm).compile()
