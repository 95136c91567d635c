"""The paper's target boxes and where the UR10 stands among them.

The paper (§V-C) gives the boxes in its V-rep world frame; everything else here works in the UR
DH base frame, so the boxes are mapped through T_WORLD_BASE once, below.
"""

import math

import numpy as np
from numpy.typing import ArrayLike

from services.robot.kinematics import ik

# Paper §V-C, metres, world frame, as (lo, hi) per axis. The paper prints some intervals with
# the larger end first; they are normalised to lo < hi. A fixed coordinate has lo == hi.
TARGET_BOX_WORLD_M = {
    1: ((-0.519489, 0.580511), (0.34412, 0.34412), (1.2896, 1.2896)),
    2: ((-0.751959, -0.151959), (0.34487, 0.34487), (0.98946, 1.58946)),
    3: ((-0.752399, -0.151999), (0.09452, 0.59467), (0.98948, 1.5896)),
}

# Base pose in the world. Chosen once by a grid search (2 cm steps, 4 cm in height) over base
# positions, yaw fixed to a multiple of 90 degrees so the boxes stay axis-aligned in the base
# frame, on a 9-point-per-axis grid of all three boxes with the needle vertical, maximising the
# worst of: the wrist centre's distance from the shoulder_pan axis beyond d4 (shoulder
# singularity), the elbow angle from straight and from folded, over the eight IK branches.
# The result: the base on a 1.4 m pedestal beside the boxes, which lie 0.59-1.09 m in front of
# it (base -x) and from 0.41 m below to 0.19 m above its mounting plate.
# Margins over all three boxes (21-point grid, re-checked by tests/test_robot.py): wrist centre
# >= 0.59 m from the base axis (0.43 m beyond d4), elbow 43..135 degrees, wrist_2 exactly
# -90 degrees (the vertical needle keeps the wrist far from its singularity), every point on one
# IK branch (HOME_BRANCH_SEED_RAD) with the nearest other branch >= 1.8 rad away in joint space.
# The yaw (-90 degrees) turns the base x axis to world -y, so the arm faces the boxes at
# shoulder_pan ~ 0 (at zero the DH arm points along base -x).
BASE_POSITION_WORLD_M = np.array([-0.30, -0.50, 1.40])
BASE_YAW_WORLD_RAD = -math.pi / 2

T_WORLD_BASE = np.eye(4)
T_WORLD_BASE[:3, :3] = [
    [math.cos(BASE_YAW_WORLD_RAD), -math.sin(BASE_YAW_WORLD_RAD), 0.0],
    [math.sin(BASE_YAW_WORLD_RAD), math.cos(BASE_YAW_WORLD_RAD), 0.0],
    [0.0, 0.0, 1.0],
]
T_WORLD_BASE[:3, 3] = BASE_POSITION_WORLD_M
T_WORLD_BASE.setflags(write=False)
BASE_POSE_WORLD = (
    BASE_POSITION_WORLD_M,
    np.array([math.cos(BASE_YAW_WORLD_RAD / 2), 0.0, 0.0, math.sin(BASE_YAW_WORLD_RAD / 2)]),
)

# The IK branch every box is worked on: shoulder on the arm's right, elbow up, wrist_2 = -pi/2.
# Seeding IK with these joints selects it; from then on, seeding with the current joints keeps it,
# since the other branches are >= 1.8 rad away everywhere in the boxes.
HOME_BRANCH_SEED_RAD = np.array([0.0, -0.9, 1.8, -2.5, -math.pi / 2, 0.0])


def target_box_base_m(dimension: int) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) of the 1-, 2- or 3-D target box in the base frame, lo <= hi."""
    lo_world = np.array([lo for lo, _ in TARGET_BOX_WORLD_M[dimension]])
    hi_world = np.array([hi for _, hi in TARGET_BOX_WORLD_M[dimension]])
    corners_base = [world_to_base(lo_world), world_to_base(hi_world)]
    return np.minimum(*corners_base), np.maximum(*corners_base)


def world_to_base(p_world_m: ArrayLike) -> np.ndarray:
    R_world_base, p_world_base = T_WORLD_BASE[:3, :3], T_WORLD_BASE[:3, 3]
    return R_world_base.T @ (np.asarray(p_world_m, float) - p_world_base)


def home_tip_base_m(dimension: int) -> np.ndarray:
    """Centre of the target box, base frame: where each episode starts."""
    lo, hi = target_box_base_m(dimension)
    return (lo + hi) / 2


def home_joints_rad(dimension: int) -> np.ndarray:
    """Joints with the needle vertical at the box centre, on HOME_BRANCH."""
    return ik(home_tip_base_m(dimension), HOME_BRANCH_SEED_RAD)
