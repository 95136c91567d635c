"""The paper's target boxes and where each UR arm stands among them.

The paper (§V-C) gives the boxes in its V-rep world frame; everything else here works in the UR
DH base frame, so the boxes are mapped through the arm's base pose in the world (``T_world_base``).
"""

import functools
import math

import numpy as np
from numpy.typing import ArrayLike

from services.robot.arms import UR10, Arm
from services.robot.kinematics import Unreachable, ik

# Paper §V-C, metres, world frame, as (lo, hi) per axis. The paper prints some intervals with
# the larger end first; they are normalised to lo < hi. A fixed coordinate has lo == hi.
TARGET_BOX_WORLD_M = {
    1: ((-0.519489, 0.580511), (0.34412, 0.34412), (1.2896, 1.2896)),
    2: ((-0.751959, -0.151959), (0.34487, 0.34487), (0.98946, 1.58946)),
    3: ((-0.752399, -0.151999), (0.09452, 0.59467), (0.98948, 1.5896)),
}

# Base pose in the world, per arm and box (yaw fixed to -90 degrees so the boxes stay axis-aligned
# in the base frame and the arm faces them at shoulder_pan ~ 0: at zero the DH arm points along
# base -x, and the yaw turns base x to world -y).
#
# The UR10's: one pose for all three boxes, chosen by a grid search (2 cm steps, 4 cm in height)
# over base positions on a 9-point-per-axis grid of all three boxes with the needle vertical,
# maximising the worst of: the wrist centre's distance from the shoulder_pan axis beyond d4
# (shoulder singularity), the elbow angle from straight and from folded. The result: the base on a
# 1.4 m pedestal beside the boxes, which lie 0.59-1.09 m in front of it (base -x) and from 0.41 m
# below to 0.19 m above its mounting plate. Margins over all three boxes (21-point grid,
# re-checked by tests/services/robot/test_kinematics_and_sim.py): wrist centre >= 0.59 m from the
# base axis (0.43 m beyond d4), elbow 43..135 degrees, wrist_2 exactly -90 degrees, every point on
# one IK branch (HOME_BRANCH_SEED_RAD) with the nearest other branch >= 1.8 rad away in joint space.
#
# Every other arm: one pose per box, by the same search for that box alone (10 cm, then 2 cm
# around the best; scripts/place_arms.py), maximising min(wrist margin beyond d4 / (|a2| + |a3|),
# elbow margin / pi) on the home branch. A box an arm cannot work with that margin above 0.05
# (the UR3 and UR3e work only the 2-D box: the 1-D line is 1.1 m long, the 3-D box 0.6 m deep)
# has no entry; the arm then stands at its nearest box's placement and a job for the box is
# refused with the arm and the corner (services/task/env.py box_out_of_reach). Normalised margins
# found (1-D, 2-D, 3-D): UR5 0.37 0.41 0.095, UR5e 0.37 0.36 0.099, UR10e 0.44 0.45 0.26,
# UR16e 0.38 0.41 0.093, UR3 - 0.20 -, UR3e - 0.18 -; the UR10's shared pose 0.41 0.25 0.24.
BASE_YAW_WORLD_RAD = -math.pi / 2
_UR10_BASE_M = (-0.30, -0.50, 1.40)
BASE_POSITION_WORLD_M: dict[str, dict[int, tuple[float, float, float]]] = {
    "ur10": {1: _UR10_BASE_M, 2: _UR10_BASE_M, 3: _UR10_BASE_M},
    "ur3": {2: (-0.44, 0.60, 1.36)},
    "ur5": {1: (0.02, -0.20, 1.52), 2: (-0.46, -0.26, 1.44), 3: (-0.36, 0.84, 1.44)},
    "ur3e": {2: (-0.46, 0.08, 1.36)},
    "ur5e": {1: (0.04, -0.22, 1.36), 2: (-0.32, 0.90, 1.40), 3: (-0.38, 0.86, 1.36)},
    "ur10e": {1: (0.04, -0.50, 1.64), 2: (-0.46, -0.58, 1.36), 3: (-0.42, -0.52, 1.40)},
    "ur16e": {1: (0.04, -0.18, 1.68), 2: (-0.46, -0.32, 1.36), 3: (-0.42, -0.24, 1.40)},
}


def base_position_world_m(dimension: int, arm: Arm = UR10) -> np.ndarray:
    """Where ``arm``'s base stands for the paper's ``dimension``-D box (world frame, m): its
    placement for that box, else for the nearest box it works."""
    placements = BASE_POSITION_WORLD_M[arm.name]
    return np.array(placements[min(placements, key=lambda d: abs(d - dimension))])


@functools.cache
def _T_world_base(position_m: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(BASE_YAW_WORLD_RAD), math.sin(BASE_YAW_WORLD_RAD)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = position_m
    T.setflags(write=False)
    return T


def T_world_base(dimension: int, arm: Arm = UR10) -> np.ndarray:
    """The arm's base pose in the world for that box (4x4, read-only)."""
    return _T_world_base(tuple(base_position_world_m(dimension, arm).tolist()))


def base_pose_world(dimension: int, arm: Arm = UR10) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quaternion wxyz (4,)) of the base in the world for that box."""
    half = BASE_YAW_WORLD_RAD / 2
    return base_position_world_m(dimension, arm), np.array([math.cos(half), 0.0, 0.0, math.sin(half)])


# The IK branch every box is worked on: shoulder on the arm's right, elbow up, wrist_2 = -pi/2.
# Seeding IK with these joints selects it; from then on, seeding with the current joints keeps it,
# since the other branches are >= 1.8 rad away everywhere in the boxes.
HOME_BRANCH_SEED_RAD = np.array([0.0, -0.9, 1.8, -2.5, -math.pi / 2, 0.0])


def target_box_base_m(dimension: int, arm: Arm = UR10) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) of the 1-, 2- or 3-D target box in the arm's base frame, lo <= hi."""
    lo_world = np.array([lo for lo, _ in TARGET_BOX_WORLD_M[dimension]])
    hi_world = np.array([hi for _, hi in TARGET_BOX_WORLD_M[dimension]])
    corners_base = [world_to_base(lo_world, dimension, arm), world_to_base(hi_world, dimension, arm)]
    return np.minimum(*corners_base), np.maximum(*corners_base)


def world_to_base(p_world_m: ArrayLike, dimension: int, arm: Arm = UR10) -> np.ndarray:
    T = T_world_base(dimension, arm)
    return T[:3, :3].T @ (np.asarray(p_world_m, float) - T[:3, 3])


def home_tip_base_m(dimension: int, arm: Arm = UR10) -> np.ndarray:
    """Centre of the target box, base frame: where each episode starts."""
    lo, hi = target_box_base_m(dimension, arm)
    return (lo + hi) / 2


def home_joints_rad(dimension: int, arm: Arm = UR10) -> np.ndarray:
    """Joints with the needle vertical at the box centre, on HOME_BRANCH (Unreachable for a box
    the arm cannot work)."""
    return ik(home_tip_base_m(dimension, arm), HOME_BRANCH_SEED_RAD, arm=arm)


def tuning_joints_rad(arm: Arm = UR10) -> np.ndarray:
    """The pose the arm's servos are tuned in (services/robot/model.py): the home of its 3-D box,
    else of the largest box it works, else the branch seed."""
    for dimension in (3, 2, 1):
        try:
            return home_joints_rad(dimension, arm.nominal)
        except Unreachable:
            continue
    return HOME_BRANCH_SEED_RAD.copy()
