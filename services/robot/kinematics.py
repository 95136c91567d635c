"""UR10 forward and inverse kinematics of the needle tip, in the UR DH base frame.

Pure numpy/math, no MuJoCo: the environment calls `ik` thousands of times a second, and the
API can answer joint goals without a simulator. Angles follow the UR controller (the published
DH convention), so a returned `q_rad` can be sent to a real UR10 with `movej`.

DH (standard, Craig's "distal" form): T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
"""

import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike

# Published UR10 (CB3, not UR10e) DH parameters, metres and radians.
D1_M = 0.1273
A2_M = -0.612
A3_M = -0.5723
D4_M = 0.163941
D5_M = 0.1157
D6_M = 0.0922
DH_D_M = np.array([D1_M, 0.0, 0.0, D4_M, D5_M, D6_M])
DH_A_M = np.array([0.0, A2_M, A3_M, 0.0, 0.0, 0.0])
DH_ALPHA_RAD = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
# The UR10 controller's limits; the elbow is mechanically limited to half a turn each way.
Q_LIMIT_RAD = np.array([2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi])

# Needle tip in the flange (DH frame 6) frame: a 15 cm needle along the flange z axis.
TOOL_LENGTH_M = 0.15
TOOL_OFFSET_M = np.array([0.0, 0.0, TOOL_LENGTH_M])
# A tool tip farther than this from the flange is no tool for this arm: most likely a unit error.
MAX_TOOL_OFFSET_M = 0.5

# Needle pointing straight down (tool z = -base z), tool x along base y, tool y along base x.
# This is the flange orientation of the UR's usual tool-down poses at wrist_3 = shoulder_pan
# (e.g. q = 0, -pi/2, pi/2, -pi/2, -pi/2, 0), so wrist_3 stays near shoulder_pan.
R_BASE_TOOL_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


# Plain floats for the scalar IK loop: numpy scalars are several times slower there.
_Q_LIMIT_RAD = Q_LIMIT_RAD.tolist()
_TWO_PI = 2 * math.pi

# Below this |sin| a wrist or elbow angle is treated as singular: joint speeds would blow up.
_SINGULAR_SIN = 1e-6


def limit_violation(q_rad: ArrayLike) -> str | None:
    """Why ``q_rad`` is no reading of a UR10's joints (the first joint outside its limits), or None."""
    # strict=False, as zip always was here: the length of a caller's vector is the caller's to check.
    for i, (angle, limit) in enumerate(zip(np.asarray(q_rad, float).tolist(), _Q_LIMIT_RAD, strict=False)):
        if abs(angle) > limit:
            return (
                f"joint {i} ({JOINT_NAMES[i]}) is {angle:.4f} rad, outside the UR10's limits "
                f"[-{limit:.4f}, {limit:.4f}] rad"
            )
    return None


class Unreachable(ValueError):
    """The tip goal has no joint solution (out of reach, singular, or outside the joint limits)."""


def _dh(theta_rad: float, d_m: float, a_m: float, alpha_rad: float) -> np.ndarray:
    ct, st = math.cos(theta_rad), math.sin(theta_rad)
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    return np.array(
        [
            [ct, -st * ca, st * sa, a_m * ct],
            [st, ct * ca, -ct * sa, a_m * st],
            [0.0, sa, ca, d_m],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def flange_pose(q_rad: Iterable[float]) -> np.ndarray:
    """T_base_flange (4x4): the product of the six DH transforms."""
    T_base_flange = np.eye(4)
    for theta, d, a, alpha in zip(q_rad, DH_D_M, DH_A_M, DH_ALPHA_RAD, strict=False):  # q_rad: 6 angles
        T_base_flange = T_base_flange @ _dh(theta, d, a, alpha)
    return T_base_flange


def fk(q_rad: Iterable[float], tool_offset_m: ArrayLike = TOOL_OFFSET_M) -> tuple[np.ndarray, np.ndarray]:
    """Tool tip of joint vector `q_rad` (6,): (p_base_m (3,), R_base_tool (3, 3)).

    `tool_offset_m` is the tip in the flange frame (default: the 15 cm needle)."""
    T_base_flange = flange_pose(q_rad)
    R_base_tool = T_base_flange[:3, :3]
    return T_base_flange[:3, 3] + R_base_tool @ np.asarray(tool_offset_m, float), R_base_tool


def ik_solutions(
    p_tip_base_m: ArrayLike,
    R_base_tool: ArrayLike = R_BASE_TOOL_DOWN,
    tool_offset_m: ArrayLike = TOOL_OFFSET_M,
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
    # Flange = tip minus the tool offset; wrist centre = flange minus d6 along tool z. With the
    # tool orientation fixed, the wrist centre sits at a fixed offset (ox, oy, oz + d6) from the tip.
    ox, oy, oz = np.asarray(tool_offset_m, float).tolist()
    oz += D6_M
    wx = px - (r00 * ox + r01 * oy + r02 * oz)
    wy = py - (r10 * ox + r11 * oy + r12 * oz)
    wz = pz - (r20 * ox + r21 * oy + r22 * oz)

    r_wrist_m = math.hypot(wx, wy)
    if r_wrist_m <= D4_M * (1.0 + 1e-9):
        raise Unreachable(
            f"singular: wrist centre {r_wrist_m:.4f} m from the base axis, needs > d4={D4_M} m "
            f"(shoulder singularity); tip goal {px:.4f}, {py:.4f}, {pz:.4f} m in the base frame"
        )
    psi = math.atan2(wy, wx)
    phi = math.acos(D4_M / r_wrist_m)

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
            x = c1 * wx + s1 * wy - D5_M * math.sin(theta234)
            y = wz - D1_M + D5_M * math.cos(theta234)
            c3 = (x * x + y * y - A2_M * A2_M - A3_M * A3_M) / (2.0 * A2_M * A3_M)
            s3_abs = math.sqrt(max(0.0, 1.0 - c3 * c3))
            if abs(c3) > 1.0 or s3_abs < _SINGULAR_SIN:
                why_not = (
                    f"out of reach: joint 4 would be {math.hypot(x, y):.4f} m from the shoulder, "
                    f"the arm spans {abs(A2_M) - abs(A3_M):.4f}..{abs(A2_M) + abs(A3_M):.4f} m "
                    "(elbow straight or folded)"
                )
                continue
            for s3 in (s3_abs, -s3_abs):
                theta3 = math.atan2(s3, c3)
                theta2 = math.atan2(y, x) - math.atan2(A3_M * s3, A2_M + A3_M * c3)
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
) -> np.ndarray:
    """Joint vector (6,) placing the tip at `p_tip_base_m` with orientation `R_base_tool`.

    Of all branches, returns the one nearest to `q_near_rad` (sum of squared joint moves),
    each joint wrapped by 2*pi to the representative nearest `q_near_rad` inside the limits.
    Staying near the current joints keeps the arm on its branch. Raises Unreachable.
    """
    q_near = np.asarray(q_near_rad, float).tolist()
    best: list[float] | None = None
    best_cost = math.inf
    for solution in ik_solutions(p_tip_base_m, R_base_tool, tool_offset_m):
        q: list[float] = []
        cost = 0.0
        for theta, near, limit in zip(solution, q_near, _Q_LIMIT_RAD, strict=False):  # 6 each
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
    return np.array(best)


# -- many at once ------------------------------------------------------------------------------
# The same maths over arrays of N goals, for the episodes /predict steps together: one numpy pass
# for all rows instead of a Python loop each. Where the scalar functions raise, these mark the row.


def fk_batch(q_rad: np.ndarray, tool_offset_m: ArrayLike = TOOL_OFFSET_M) -> np.ndarray:
    """Tool tips (N, 3), base frame, of joint vectors ``q_rad`` (N, 6): ``fk``'s positions.

    The DH product written out, as ``ik_solutions`` reads it backwards: joints 2-4 are parallel,
    so in frame 1 (Rz(q1) Tz(d1) Rx(pi/2)) the arm is a planar chain with angle sums q23 and q234,
    and the wrist adds d5 along z4, then d6 and the tool along the flange axes. Element-wise over
    the rows, a few dozen numpy operations in all: the 4x4 products cost several times more for
    the few dozen rows a /predict round steps."""
    q = np.asarray(q_rad, float)
    ox, oy, oz = np.asarray(tool_offset_m, float).tolist()
    q23 = q[:, 1] + q[:, 2]
    q234 = q23 + q[:, 3]
    c1, s1, c2, s2 = np.cos(q[:, 0]), np.sin(q[:, 0]), np.cos(q[:, 1]), np.sin(q[:, 1])
    c23, s23, c234, s234 = np.cos(q23), np.sin(q23), np.cos(q234), np.sin(q234)
    c5, s5, c6, s6 = np.cos(q[:, 4]), np.sin(q[:, 4]), np.cos(q[:, 5]), np.sin(q[:, 5])
    # Frame-1 axes of the flange: z6 = z5 = (-s5 c234, -s5 s234, c5); x5 = (c5 c234, c5 s234, s5) and
    # y5 = (-s234, c234, 0), turned by q6 about z5 into x6 = c6 x5 + s6 y5, y6 = c6 y5 - s6 x5.
    dz = D6_M + oz
    kx, ky = ox * c6 - oy * s6, ox * s6 + oy * c6  # the tool's offset along x5 and y5
    w5 = kx * c5 - dz * s5  # along (c234, s234, 0) in the arm plane, from z5 and x5
    u = A2_M * c2 + A3_M * c23 + D5_M * s234 + w5 * c234 - ky * s234
    v = A2_M * s2 + A3_M * s23 - D5_M * c234 + w5 * s234 + ky * c234
    w = D4_M + dz * c5 + kx * s5
    # Frame 1 to base: x1 = (c1, s1, 0), y1 = (0, 0, 1), z1 = (s1, -c1, 0), origin d1 up.
    return np.stack([c1 * u + s1 * w, s1 * u - c1 * w, v + D1_M], axis=1)


def ik_batch(
    p_tip_base_m: np.ndarray, q_near_rad: np.ndarray, tool_offset_m: ArrayLike = TOOL_OFFSET_M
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
    ox, oy, oz = np.asarray(tool_offset_m, float).tolist()
    oz += D6_M
    wx = p[:, 0] - (r00 * ox + r01 * oy + r02 * oz)
    wy = p[:, 1] - (r10 * ox + r11 * oy + r12 * oz)
    wz = p[:, 2] - (r20 * ox + r21 * oy + r22 * oz)
    r_wrist_m = np.hypot(wx, wy)
    ok_shoulder = r_wrist_m > D4_M * (1.0 + 1e-9)
    # Branches in ik_solutions' order, theta1 x s5 x s3: axes (N, 2, 2, 2) below.
    s5 = np.array([[1.0], [-1.0]])  # (2, 1): sin(wrist_2), the wrist branch, on axis 2
    with np.errstate(invalid="ignore", divide="ignore"):  # rows that fail are masked out below
        phi = np.arccos(np.where(ok_shoulder, D4_M / r_wrist_m, 1.0))
        theta1 = (np.arctan2(wy, wx) + math.pi / 2)[:, None] + np.stack([phi, -phi], axis=1)  # (N, 2)
        # The wrist centre in the arm plane, joint 4 d5 behind it along z4 = (sin q234, -cos q234).
        reach_m = np.cos(theta1) * wx[:, None] + np.sin(theta1) * wy[:, None]
        x = reach_m[:, :, None] - D5_M * s5[:, 0]  # (N, 2, 2)
        y = (wz - D1_M)[:, None, None]
        c3 = (x * x + y * y - A2_M * A2_M - A3_M * A3_M) / (2.0 * A2_M * A3_M)
        s3_abs = np.sqrt(np.maximum(0.0, 1.0 - c3 * c3))
        ok_elbow = (np.abs(c3) <= 1.0) & (s3_abs >= _SINGULAR_SIN)  # (N, 2, 2)
        s3 = np.stack([s3_abs, -s3_abs], axis=3)  # (N, 2, 2, 2)
        theta3 = np.arctan2(s3, c3[..., None])
        theta2 = np.arctan2(y, x)[..., None] - np.arctan2(A3_M * s3, A2_M + A3_M * c3[..., None])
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
    theta = np.where(theta > Q_LIMIT_RAD, theta - _TWO_PI, theta)
    theta = np.where(theta < -Q_LIMIT_RAD, theta + _TWO_PI, theta)
    valid &= np.all(np.abs(theta) <= Q_LIMIT_RAD, axis=-1)
    cost = np.where(valid, np.sum((theta - near) ** 2, axis=-1), np.inf)
    best = np.argmin(cost, axis=1)  # the first of equal costs, as ik keeps the first
    reachable = np.asarray(valid.any(axis=1))
    q = theta[np.arange(n), best]
    return np.where(reachable[:, None], q, q_near), reachable
