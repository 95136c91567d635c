"""Forward and inverse kinematics of the needle tip of a UR arm, in the UR DH base frame.

Pure numpy/math, no MuJoCo: the environment calls `ik` thousands of times a second, and the
API can answer joint goals without a simulator. Angles follow the UR controller (the published
DH convention), so a returned `q_rad` can be sent to a real UR with `movej`. Every function takes
the arm (services/robot/arms.py; default the paper's UR10): all URs share one structure, so one
closed form serves them all.

DH (standard, Craig's "distal" form): T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
"""

import math
import sys
from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike

from services.robot.arms import UR10, Arm
from services.robot.chain import dh_transform

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
# Every UR controller's limits; the elbow is limited to half a turn each way.
Q_LIMIT_RAD = np.array(UR10.q_limit_rad)

# Needle tip in the flange (DH frame 6) frame: a 15 cm needle along the flange z axis.
TOOL_LENGTH_M = 0.15
TOOL_OFFSET_M = np.array([0.0, 0.0, TOOL_LENGTH_M])
# A tool tip farther than this from the flange is no tool for this arm: most likely a unit error.
MAX_TOOL_OFFSET_M = 0.5

# Needle pointing straight down (tool z = -base z), tool x along base y, tool y along base x.
# This is the flange orientation of the UR's usual tool-down poses at wrist_3 = shoulder_pan
# (e.g. q = 0, -pi/2, pi/2, -pi/2, -pi/2, 0), so wrist_3 stays near shoulder_pan.
R_BASE_TOOL_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


_TWO_PI = 2 * math.pi

# Below this |sin| a wrist or elbow angle is treated as singular: joint speeds would blow up.
_SINGULAR_SIN = 1e-6


def tool_offset_problem(tool_offset_m: ArrayLike) -> str | None:
    """Why ``tool_offset_m`` is no tool of a UR arm's (too far from the flange, or not a number),
    or None."""
    # hypot scales as it sums: a component of 1e300 m gives 1e300, where norm's squares were inf.
    length_m = math.hypot(*np.asarray(tool_offset_m, float).tolist())
    if length_m <= MAX_TOOL_OFFSET_M:
        return None
    if math.isnan(length_m):  # NaN <= 0.5 is false: a NaN component is no tool either
        tip = "a tool tip whose offset is not a number"
    elif math.isinf(length_m):
        tip = f"a tool tip over {sys.float_info.max:.3g} m from the flange"
    else:
        tip = f"a tool tip {length_m:.3g} m from the flange"
    return (
        f"{tip}; at most {MAX_TOOL_OFFSET_M} m is allowed: check the unit (metres, flange frame; "
        "the model's needle is [0, 0, 0.15])"
    )


def limit_violation(q_rad: ArrayLike, arm: Arm = UR10) -> str | None:
    """Why ``q_rad`` is no reading of the arm's joints (the first joint outside its limits), or None."""
    # strict=False, as zip always was here: the length of a caller's vector is the caller's to check.
    for i, (angle, limit) in enumerate(zip(np.asarray(q_rad, float).tolist(), arm.q_limit_rad, strict=False)):
        if abs(angle) > limit:
            return (
                f"joint {i} ({JOINT_NAMES[i]}) is {_angle(angle)} rad, outside the {arm.label}'s limits "
                f"[-{limit:.4f}, {limit:.4f}] rad"
            )
    return None


def _angle(rad: float) -> str:
    """An angle as a message shows it: 4 decimals, or 4 digits for one no joint comes near (1e300
    printed with 4 decimals is 300 digits)."""
    return f"{rad:.4f}" if abs(rad) < 1e6 else f"{rad:.4g}"


class Unreachable(ValueError):
    """The tip goal has no joint solution (out of reach, singular, or outside the joint limits)."""


def flange_pose(q_rad: Iterable[float], arm: Arm = UR10) -> np.ndarray:
    """T_base_flange (4x4): the product of the six DH transforms (a calibrated arm: its chain's)."""
    if arm.calibration is not None:
        return arm.calibration.flange_poses(np.asarray(list(q_rad), float)[None])[0]
    T_base_flange = np.eye(4)
    for theta, d, a, alpha in zip(q_rad, arm.d_m, arm.a_m, arm.alpha_rad, strict=False):  # q_rad: 6 angles
        T_base_flange = T_base_flange @ dh_transform(theta, d, a, alpha)
    return T_base_flange


def fk(
    q_rad: Iterable[float], tool_offset_m: ArrayLike = TOOL_OFFSET_M, arm: Arm = UR10
) -> tuple[np.ndarray, np.ndarray]:
    """Tool tip of joint vector `q_rad` (6,): (p_base_m (3,), R_base_tool (3, 3)).

    `tool_offset_m` is the tip in the flange frame (default: the 15 cm needle)."""
    T_base_flange = flange_pose(q_rad, arm)
    R_base_tool = T_base_flange[:3, :3]
    return T_base_flange[:3, 3] + R_base_tool @ np.asarray(tool_offset_m, float), R_base_tool


def ik_solutions(
    p_tip_base_m: ArrayLike,
    R_base_tool: ArrayLike = R_BASE_TOOL_DOWN,
    tool_offset_m: ArrayLike = TOOL_OFFSET_M,
    arm: Arm = UR10,
) -> list[tuple[float, ...]]:
    """All closed-form solutions (up to 8 6-tuples, angles not wrapped) for a tip pose.

    `tool_offset_m` is the tip in the flange frame (default: the 15 cm needle).

    Branches: shoulder left/right (theta1), wrist up/down (theta5), elbow up/down (theta3).
    Raises Unreachable if no branch exists.

    Derivation. The wrist centre p5 = p_flange - d6 z6 lies at distance d4 from the arm plane
    (joints 2-4 are parallel), which fixes theta1. In frame 1 the remaining rotation is
    R16 = Rz(theta2+theta3+theta4) Ry(-theta5) Rz(theta6), a ZYZ Euler set, which gives theta5,
    theta6 and the sum theta234. Subtracting d5 along z4 from p5 leaves a planar two-link problem
    (a2, a3) for theta2 and theta3.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R_base_tool, float).tolist()
    px, py, pz = np.asarray(p_tip_base_m, float).tolist()
    d1, _, _, d4, d5, d6 = arm.d_m
    _, a2, a3, _, _, _ = arm.a_m
    # Flange = tip minus the tool offset; wrist centre = flange minus d6 along tool z. With the
    # tool orientation fixed, the wrist centre sits at a fixed offset (ox, oy, oz + d6) from the tip.
    ox, oy, oz = np.asarray(tool_offset_m, float).tolist()
    oz += d6
    wx = px - (r00 * ox + r01 * oy + r02 * oz)
    wy = py - (r10 * ox + r11 * oy + r12 * oz)
    wz = pz - (r20 * ox + r21 * oy + r22 * oz)

    r_wrist_m = math.hypot(wx, wy)
    if r_wrist_m <= d4 * (1.0 + 1e-9):
        raise Unreachable(
            f"singular: wrist centre {r_wrist_m:.4f} m from the base axis, needs > d4={d4} m "
            f"(shoulder singularity); tip goal {px:.4f}, {py:.4f}, {pz:.4f} m in the base frame"
        )
    psi = math.atan2(wy, wx)
    phi = math.acos(d4 / r_wrist_m)

    solutions: list[tuple[float, ...]] = []
    why_not = ""
    for theta1 in (psi + math.pi / 2 + phi, psi + math.pi / 2 - phi):
        c1, s1 = math.cos(theta1), math.sin(theta1)
        # R1 = Rz(theta1) Rx(pi/2): x1 = (c1, s1, 0), y1 = (0, 0, 1), z1 = (s1, -c1, 0).
        # The entries of R16 = R1^T R that the ZYZ decomposition needs:
        r16_02 = c1 * r02 + s1 * r12
        r16_12 = r22
        r16_20 = s1 * r00 - c1 * r10
        r16_21 = s1 * r01 - c1 * r11
        c5 = max(-1.0, min(1.0, s1 * r02 - c1 * r12))
        s5_abs = math.sqrt(1.0 - c5 * c5)
        if s5_abs < _SINGULAR_SIN:
            why_not = "singular: wrist_2 at 0 or pi aligns wrist_1 and wrist_3 (wrist singularity)"
            continue
        for s5 in (s5_abs, -s5_abs):
            theta5 = math.atan2(s5, c5)
            theta6 = math.atan2(-r16_21 / s5, r16_20 / s5)
            theta234 = math.atan2(-r16_12 / s5, -r16_02 / s5)
            # Wrist centre in frame 1 (origin at the shoulder, height d1); the x1-y1 plane is the
            # arm plane. Joint 4 sits d5 behind it along z4 = (sin theta234, -cos theta234, 0).
            x = c1 * wx + s1 * wy - d5 * math.sin(theta234)
            y = wz - d1 + d5 * math.cos(theta234)
            c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            s3_abs = math.sqrt(max(0.0, 1.0 - c3 * c3))
            if abs(c3) > 1.0 or s3_abs < _SINGULAR_SIN:
                why_not = (
                    f"out of reach: joint 4 would be {math.hypot(x, y):.4f} m from the shoulder, "
                    f"the arm spans {abs(a2) - abs(a3):.4f}..{abs(a2) + abs(a3):.4f} m "
                    "(elbow straight or folded)"
                )
                continue
            for s3 in (s3_abs, -s3_abs):
                theta3 = math.atan2(s3, c3)
                theta2 = math.atan2(y, x) - math.atan2(a3 * s3, a2 + a3 * c3)
                theta4 = theta234 - theta2 - theta3
                solutions.append((theta1, theta2, theta3, theta4, theta5, theta6))
    if not solutions:
        raise Unreachable(f"{why_not}; tip goal {px:.4f}, {py:.4f}, {pz:.4f} m in the base frame")
    return solutions


def ik(
    p_tip_base_m: ArrayLike,
    q_near_rad: ArrayLike,
    R_base_tool: ArrayLike = R_BASE_TOOL_DOWN,
    tool_offset_m: ArrayLike = TOOL_OFFSET_M,
    arm: Arm = UR10,
) -> np.ndarray:
    """Joint vector (6,) placing the tip at `p_tip_base_m` with orientation `R_base_tool`.

    Of all branches, returns the one nearest to `q_near_rad` (sum of squared joint moves),
    each joint wrapped by 2*pi to the representative nearest `q_near_rad` inside the limits.
    Staying near the current joints keeps the arm on its branch. Raises Unreachable.
    """
    q_near = np.asarray(q_near_rad, float).tolist()
    best: list[float] | None = None
    best_cost = math.inf
    for solution in ik_solutions(p_tip_base_m, R_base_tool, tool_offset_m, arm):
        q: list[float] = []
        cost = 0.0
        for theta, near, limit in zip(solution, q_near, arm.q_limit_rad, strict=False):  # 6 each
            theta = near + math.remainder(theta - near, _TWO_PI)
            # The nearest representative may overshoot a limit; the next one in is then nearest.
            if theta > limit:
                theta -= _TWO_PI
            elif theta < -limit:
                theta += _TWO_PI
            cost += (theta - near) ** 2
            # A branch already costlier than the best cannot win: skip its remaining joints.
            if abs(theta) > limit or cost >= best_cost:
                break
            q.append(theta)
        else:
            if cost < best_cost:
                best, best_cost = q, cost
    if best is None:
        raise Unreachable(
            "limits: every IK branch for tip goal "
            f"{np.round(np.asarray(p_tip_base_m, float), 4).tolist()} m puts a joint outside its limit"
        )
    if arm.calibration is not None:
        return refine(np.array(best), p_tip_base_m, R_base_tool, tool_offset_m, arm)
    return np.array(best)


# Newton on a calibrated chain: from the nominal closed form (millimetres and hundredths of a
# degree away) it converges quadratically; a few steps reach 1e-12 m. Tolerances are the floors.
REFINE_TOLERANCE_M = 1e-9
REFINE_TOLERANCE_RAD = 1e-9
REFINE_MAX_STEPS = 12


def refine(
    q_start_rad: np.ndarray,
    p_tip_base_m: ArrayLike,
    R_base_tool: ArrayLike,
    tool_offset_m: ArrayLike,
    arm: Arm,
) -> np.ndarray:
    """Joints near ``q_start_rad`` that put the tip at ``p_tip_base_m`` with ``R_base_tool`` on the
    arm's calibrated chain (Newton steps on the pose error). Raises Unreachable if it does not
    converge or a joint leaves its limits."""
    chain = arm.chain()
    p_goal = np.asarray(p_tip_base_m, float)
    R_goal = np.asarray(R_base_tool, float)
    q = np.array(q_start_rad, float)
    for _ in range(REFINE_MAX_STEPS):
        T, J = chain.jacobian(q, tool_offset_m)
        p_m = T[:3, :3] @ np.asarray(tool_offset_m, float) + T[:3, 3]
        e_p = p_goal - p_m
        R_err = R_goal @ T[:3, :3].T  # the turn still to go, in the base frame
        e_R = 0.5 * np.array(
            [R_err[2, 1] - R_err[1, 2], R_err[0, 2] - R_err[2, 0], R_err[1, 0] - R_err[0, 1]]
        )
        if np.linalg.norm(e_p) < REFINE_TOLERANCE_M and np.linalg.norm(e_R) < REFINE_TOLERANCE_RAD:
            break
        q += np.linalg.lstsq(J, np.concatenate([e_p, e_R]), rcond=None)[0]
    else:
        raise Unreachable(
            f"the calibrated {arm.label} does not reach tip goal {np.round(p_goal, 4).tolist()} m: "
            f"Newton left {np.linalg.norm(e_p) * 1e3:.3g} mm after {REFINE_MAX_STEPS} steps"
        )
    problem = limit_violation(q, arm)
    if problem:
        raise Unreachable(f"limits: on the calibrated chain {problem}")
    return q


# -- many at once ------------------------------------------------------------------------------
# The same maths over arrays of N goals, for the episodes /predict steps together: one numpy pass
# for all rows instead of a Python loop each. Where the scalar functions raise, these mark the row.


def fk_batch(q_rad: np.ndarray, tool_offset_m: ArrayLike = TOOL_OFFSET_M, arm: Arm = UR10) -> np.ndarray:
    """Tool tips (N, 3), base frame, of joint vectors ``q_rad`` (N, 6): ``fk``'s positions.

    The DH product written out, as ``ik_solutions`` reads it backwards: joints 2-4 are parallel,
    so in frame 1 (Rz(q1) Tz(d1) Rx(pi/2)) the arm is a planar chain with angle sums q23 and q234,
    and the wrist adds d5 along z4, then d6 and the tool along the flange axes. Element-wise over
    the rows, a few dozen numpy operations in all: the 4x4 products cost several times more for
    the few dozen rows a /predict round steps."""
    q = np.asarray(q_rad, float)
    if arm.calibration is not None:
        T = arm.calibration.flange_poses(q)
        return T[:, :3, 3] + T[:, :3, :3] @ np.asarray(tool_offset_m, float)
    ox, oy, oz = np.asarray(tool_offset_m, float).tolist()
    d1, _, _, d4, d5, d6 = arm.d_m
    _, a2, a3, _, _, _ = arm.a_m
    q23 = q[:, 1] + q[:, 2]
    q234 = q23 + q[:, 3]
    c1, s1, c2, s2 = np.cos(q[:, 0]), np.sin(q[:, 0]), np.cos(q[:, 1]), np.sin(q[:, 1])
    c23, s23, c234, s234 = np.cos(q23), np.sin(q23), np.cos(q234), np.sin(q234)
    c5, s5, c6, s6 = np.cos(q[:, 4]), np.sin(q[:, 4]), np.cos(q[:, 5]), np.sin(q[:, 5])
    # Frame-1 axes of the flange: z6 = z5 = (-s5 c234, -s5 s234, c5); x5 = (c5 c234, c5 s234, s5) and
    # y5 = (-s234, c234, 0), turned by q6 about z5 into x6 = c6 x5 + s6 y5, y6 = c6 y5 - s6 x5.
    dz = d6 + oz
    kx, ky = ox * c6 - oy * s6, ox * s6 + oy * c6  # the tool's offset along x5 and y5
    w5 = kx * c5 - dz * s5  # along (c234, s234, 0) in the arm plane, from z5 and x5
    u = a2 * c2 + a3 * c23 + d5 * s234 + w5 * c234 - ky * s234
    v = a2 * s2 + a3 * s23 - d5 * c234 + w5 * s234 + ky * c234
    w = d4 + dz * c5 + kx * s5
    # Frame 1 to base: x1 = (c1, s1, 0), y1 = (0, 0, 1), z1 = (s1, -c1, 0), origin d1 up.
    return np.stack([c1 * u + s1 * w, s1 * u - c1 * w, v + d1], axis=1)


def ik_batch(
    p_tip_base_m: np.ndarray,
    q_near_rad: np.ndarray,
    tool_offset_m: ArrayLike = TOOL_OFFSET_M,
    arm: Arm = UR10,
) -> tuple[np.ndarray, np.ndarray]:
    """``ik`` with the needle vertical for N tip goals (N, 3) at once, each nearest its own
    ``q_near_rad`` row (N, 6): (joint vectors (N, 6), reachable (N,) bool). An unreachable row's
    joints are its ``q_near_rad``, where the scalar ``ik`` raises.

    The vertical needle (R_BASE_TOOL_DOWN) takes the Euler decomposition out of ``ik_solutions``:
    wrist_2 is +-pi/2 (never singular), q2 + q3 + q4 is the same +-pi/2, and wrist_3 turns with the
    shoulder (q1 + pi, or q1 on the other wrist branch), so only the shoulder and the planar elbow
    are solved here. Each angle equals ``ik_solutions``' modulo 2 pi, and is wrapped by ``ik``'s
    rule, so the joints are ``ik``'s. (Those consequences are R_BASE_TOOL_DOWN's; the rotation
    enters below only through the wrist centre's offset from the tip.)"""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_BASE_TOOL_DOWN.tolist()
    p = np.asarray(p_tip_base_m, float)
    q_near = np.asarray(q_near_rad, float)
    n = len(p)
    d1, _, _, d4, d5, d6 = arm.d_m
    _, a2, a3, _, _, _ = arm.a_m
    ox, oy, oz = np.asarray(tool_offset_m, float).tolist()
    oz += d6
    wx = p[:, 0] - (r00 * ox + r01 * oy + r02 * oz)
    wy = p[:, 1] - (r10 * ox + r11 * oy + r12 * oz)
    wz = p[:, 2] - (r20 * ox + r21 * oy + r22 * oz)
    r_wrist_m = np.hypot(wx, wy)
    ok_shoulder = r_wrist_m > d4 * (1.0 + 1e-9)
    # Branches in ik_solutions' order, theta1 x s5 x s3: axes (N, 2, 2, 2) below.
    s5 = np.array([[1.0], [-1.0]])  # (2, 1): sin(wrist_2), the wrist branch, on axis 2
    with np.errstate(invalid="ignore", divide="ignore"):  # rows that fail are masked out below
        phi = np.arccos(np.where(ok_shoulder, d4 / r_wrist_m, 1.0))
        theta1 = (np.arctan2(wy, wx) + math.pi / 2)[:, None] + np.stack([phi, -phi], axis=1)  # (N, 2)
        # The wrist centre in the arm plane, joint 4 d5 behind it along z4 = (sin q234, -cos q234).
        reach_m = np.cos(theta1) * wx[:, None] + np.sin(theta1) * wy[:, None]
        x = reach_m[:, :, None] - d5 * s5[:, 0]  # (N, 2, 2)
        y = (wz - d1)[:, None, None]
        c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
        s3_abs = np.sqrt(np.maximum(0.0, 1.0 - c3 * c3))
        ok_elbow = (np.abs(c3) <= 1.0) & (s3_abs >= _SINGULAR_SIN)  # (N, 2, 2)
        s3 = np.stack([s3_abs, -s3_abs], axis=3)  # (N, 2, 2, 2)
        theta3 = np.arctan2(s3, c3[..., None])
        theta2 = np.arctan2(y, x)[..., None] - np.arctan2(a3 * s3, a2 + a3 * c3[..., None])
    branches = np.empty((n, 2, 2, 2, 6))
    branches[..., 0] = theta1[:, :, None, None]
    branches[..., 1] = theta2
    branches[..., 2] = theta3
    branches[..., 3] = s5 * (math.pi / 2) - theta2 - theta3
    branches[..., 4] = s5 * (math.pi / 2)
    branches[..., 5] = theta1[:, :, None, None] + (s5 > 0) * math.pi
    solutions = branches.reshape(n, 8, 6)
    valid = (ok_shoulder[:, None, None, None] & ok_elbow[..., None]).repeat(2, axis=3).reshape(n, 8)
    # Each joint wrapped by 2 pi to the representative nearest q_near, inside the limits (ik's rule).
    near = q_near[:, None, :]
    d = solutions - near
    theta = near + (d - _TWO_PI * np.rint(d / _TWO_PI))
    limit = np.array(arm.q_limit_rad)
    theta = np.where(theta > limit, theta - _TWO_PI, theta)
    theta = np.where(theta < -limit, theta + _TWO_PI, theta)
    valid &= np.all(np.abs(theta) <= limit, axis=-1)
    cost = np.where(valid, np.sum((theta - near) ** 2, axis=-1), np.inf)
    best = np.argmin(cost, axis=1)  # the first of equal costs, as ik keeps the first
    reachable = np.asarray(valid.any(axis=1))
    q = theta[np.arange(n), best]
    if arm.calibration is not None:  # a calibrated chain: each row refined on it
        for i in np.flatnonzero(reachable):
            try:
                q[i] = refine(q[i], p[i], R_BASE_TOOL_DOWN, tool_offset_m, arm)
            except Unreachable:
                reachable[i] = False
    return np.where(reachable[:, None], q, q_near), reachable
