"""Search each UR arm's base position for each of the paper's boxes (services/robot/workspace.py's
BASE_POSITION_WORLD_M; the UR10's shared pose is kept as it was found).

    python scripts/place_arms.py [ARM ...]

Yaw fixed at -90 degrees; a 10 cm grid, then 2 cm (4 cm in height) around the best, maximising
the box's margin: the worst over a 9-point-per-axis grid of the box, on the home IK branch with
the needle vertical, of min(wrist centre beyond d4 / (|a2| + |a3|), elbow from straight or folded
/ pi). Prints one line per arm and box: the margin and the position (world, m). ~25 s per box.
"""

import itertools
import math
import sys

import numpy as np

from services.robot import kinematics, workspace
from services.robot.arms import ARMS, Arm


def box_grid_world_m(dimension: int, n: int = 9) -> np.ndarray:
    axes = [np.linspace(lo, hi, n) if hi > lo else [lo] for lo, hi in workspace.TARGET_BOX_WORLD_M[dimension]]
    return np.array(list(itertools.product(*axes)))


def margin(arm: Arm, base_world_m: np.ndarray, points_world_m: np.ndarray) -> float:
    """The box's margin with the base at ``base_world_m`` (-1: some point off the home branch)."""
    c, s = math.cos(workspace.BASE_YAW_WORLD_RAD), math.sin(workspace.BASE_YAW_WORLD_RAD)
    R_world_base = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p_base_m = (points_world_m - base_world_m) @ R_world_base
    try:
        q_home = kinematics.ik(p_base_m.mean(axis=0), workspace.HOME_BRANCH_SEED_RAD, arm=arm)
    except kinematics.Unreachable:
        return -1.0
    q, reachable = kinematics.ik_batch(p_base_m, np.tile(q_home, (len(p_base_m), 1)), arm=arm)
    same_branch = (np.sign(q[:, 2]) == np.sign(q_home[2])) & (np.abs(q[:, 4] - q_home[4]) < 1e-6)
    if not (reachable.all() and same_branch.all()):
        return -1.0
    wrist_m = p_base_m + [0.0, 0.0, arm.d_m[5] + kinematics.TOOL_LENGTH_M]
    beyond_d4_m = np.hypot(wrist_m[:, 0], wrist_m[:, 1]) - arm.d_m[3]
    elbow_rad = np.minimum(np.abs(q[:, 2]), math.pi - np.abs(q[:, 2]))
    return float(min(beyond_d4_m.min() / (abs(arm.a_m[1]) + abs(arm.a_m[2])), elbow_rad.min() / math.pi))


def search(arm: Arm, dimension: int) -> tuple[float, tuple[float, ...]]:
    points = box_grid_world_m(dimension)
    coarse = itertools.product(np.arange(-1.5, 1.01, 0.1), np.arange(-1.6, 1.01, 0.1), np.arange(0.6, 2.21, 0.2))
    best = max(((margin(arm, np.array(b), points), b) for b in coarse), key=lambda mb: mb[0])
    bx, by, bz = best[1]
    fine = itertools.product(
        np.arange(bx - 0.12, bx + 0.121, 0.02), np.arange(by - 0.12, by + 0.121, 0.02), np.arange(bz - 0.12, bz + 0.121, 0.04)
    )
    best = max([best, *((margin(arm, np.array(b), points), b) for b in fine)], key=lambda mb: mb[0])
    return best[0], tuple(round(float(v), 3) for v in best[1])


if __name__ == "__main__":
    for name in sys.argv[1:] or [n for n in ARMS if n != "ur10"]:
        for dimension in (1, 2, 3):
            found_margin, position = search(ARMS[name], dimension)
            print(f"{name} {dimension}-D margin {found_margin:.3f} base {position}", flush=True)
