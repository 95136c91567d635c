import itertools
import math

import mujoco
import numpy as np
import pytest

from services.robot import kinematics as K
from services.robot.arms import UR10
from services.robot.kinematics import (
    Q_LIMIT_RAD,
    R_BASE_TOOL_DOWN,
    TOOL_LENGTH_M,
    Unreachable,
    fk,
    ik,
    ik_solutions,
)
from services.robot.sim import MAX_STEPS, SETTLE_ANGLE_RAD, ArmSim
from services.robot.workspace import (
    TARGET_BOX_WORLD_M,
    T_world_base,
    base_pose_world,
    home_joints_rad,
    home_tip_base_m,
    target_box_base_m,
    world_to_base,
)

DIMENSIONS = (1, 2, 3)
D1_M, _, _, D4_M, D5_M, D6_M = UR10.d_m
_, A2_M, A3_M, _, _, _ = UR10.a_m


def box_grid(dimension, n):
    lo, hi = target_box_base_m(dimension)
    axes = [np.linspace(a, b, n) if b > a else [a] for a, b in zip(lo, hi, strict=True)]
    return [np.array(p) for p in itertools.product(*axes)]


def box_corners(dimension):
    return box_grid(dimension, 2)


def same_angles(q_a, q_b, tol=1e-9):
    return np.all(np.abs(np.remainder(np.asarray(q_a) - q_b + np.pi, 2 * np.pi) - np.pi) < tol)


def test_zero_pose_matches_dh_by_hand():
    # At q = 0 the arm lies stretched along base -x (a2, a3 < 0), the shoulder and wrist offsets
    # d4 and d6 point along -y, d5 points down and the needle continues along -y.
    p, R = fk(np.zeros(6))
    np.testing.assert_allclose(p, [A2_M + A3_M, -(D4_M + D6_M + TOOL_LENGTH_M), D1_M - D5_M], atol=1e-12)
    np.testing.assert_allclose(R[:, 2], [0, -1, 0], atol=1e-12)


def test_joint_directions_follow_right_hand_rule():
    # A small positive shoulder_pan turns the stretched arm (along -x) towards -y; a positive
    # shoulder_lift (axis -y at zero) lowers it, which is why UR's upright arm is at -pi/2.
    dq = 1e-3
    p0, _ = fk(np.zeros(6))
    p_pan, _ = fk([dq, 0, 0, 0, 0, 0])
    p_lift, _ = fk([0, dq, 0, 0, 0, 0])
    assert p_pan[1] - p0[1] < 0
    assert p_lift[2] - p0[2] < 0
    p_up, _ = fk([0, -math.pi / 2, 0, 0, 0, 0])
    assert p_up[2] > D1_M - A2_M - A3_M - D5_M - 1e-9


def test_mjcf_tip_site_matches_fk():
    sim = ArmSim()
    site = sim.model.site("tip").id
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = rng.uniform(-Q_LIMIT_RAD, Q_LIMIT_RAD)
        sim.set_joints(q)
        p, R = fk(q)
        np.testing.assert_allclose(sim.tip_base_m(), p, atol=1e-6)
        np.testing.assert_allclose(sim.data.site_xmat[site].reshape(3, 3), R, atol=1e-6)


def test_mjcf_joint_names_and_limits():
    model = ArmSim().model
    names = tuple(model.joint(i).name for i in range(model.njnt))
    assert names == K.JOINT_NAMES
    np.testing.assert_allclose(model.jnt_range[:, 1], Q_LIMIT_RAD, atol=1e-5)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], [330, 330, 150, 56, 56, 56])


def test_ik_solutions_match_fk_for_any_orientation():
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.uniform(-np.pi, np.pi, 6)
        p, R = fk(q)
        solutions = ik_solutions(p, R)
        assert any(same_angles(s, q, 1e-6) for s in solutions)
        for s in solutions:
            p_s, R_s = fk(s)
            np.testing.assert_allclose(p_s, p, atol=1e-9)
            np.testing.assert_allclose(R_s, R, atol=1e-9)


@pytest.mark.parametrize("dimension", DIMENSIONS)
def test_ik_round_trip_in_box(dimension):
    lo, hi = target_box_base_m(dimension)
    rng = np.random.default_rng(dimension)
    q = home_joints_rad(dimension)
    for _ in range(300):
        p_goal = rng.uniform(lo, hi)
        q = ik(p_goal, q)
        p, R = fk(q)
        assert np.linalg.norm(p - p_goal) <= 1e-4
        np.testing.assert_allclose(R, R_BASE_TOOL_DOWN, atol=1e-9)
        assert np.all(np.abs(q) <= Q_LIMIT_RAD)


@pytest.mark.parametrize("dimension", DIMENSIONS)
def test_box_reachable_on_home_branch_with_margins(dimension):
    home = home_joints_rad(dimension)
    np.testing.assert_allclose(fk(home)[0], home_tip_base_m(dimension), atol=1e-9)
    for p in box_corners(dimension) + box_grid(dimension, 9):
        q = ik(p, home)
        assert np.all(np.abs(q) <= Q_LIMIT_RAD)
        # Same branch as home: the elbow stays up and wrist_2 at -pi/2 ...
        assert math.radians(40) < q[2] < math.radians(140)
        assert abs(q[4] + math.pi / 2) < 1e-9
        # ... and the joints never need to cross a half turn from home.
        assert np.all(np.abs(q - home) < np.pi)
        # Shoulder singularity: the wrist centre stays well off the base axis.
        wrist_m = p + [0.0, 0.0, D6_M + TOOL_LENGTH_M]
        assert math.hypot(wrist_m[0], wrist_m[1]) > D4_M + 0.4
        # The other branches are far, so seeding with the current joints keeps this one.
        others = [s for s in ik_solutions(p) if not same_angles(s, q)]
        assert (
            min(np.linalg.norm(np.remainder(np.subtract(s, q) + np.pi, 2 * np.pi) - np.pi) for s in others)
            > 1.5
        )


def test_unreachable_goal_raises_with_reason():
    home = home_joints_rad(3)
    with pytest.raises(Unreachable, match="out of reach"):
        ik([3.0, 0.0, 0.0], home)
    with pytest.raises(Unreachable, match="singular"):
        ik([0.0, 0.0, 0.5], home)
    assert issubclass(Unreachable, ValueError)


@pytest.mark.parametrize(
    ("tool_offset_m", "problem"),
    [
        ([0.0, 0.0, 0.15], None),
        ([0.0, 0.0, 150.0], "a tool tip 150 m from the flange; at most 0.5 m is allowed"),
        ([0.0, 0.0, 1e300], "a tool tip 1e+300 m from the flange;"),  # hypot: no square overflows
        ([0.0, math.inf, 0.15], "a tool tip over 1.8e+308 m from the flange;"),
        # NaN <= 0.5 is false too; it is no distance, let alone one over the largest float
        ([0.0, math.nan, 0.15], "a tool tip whose offset is not a number; at most 0.5 m is allowed"),
        ([math.inf, math.nan, 0.0], "a tool tip over 1.8e+308 m from the flange;"),
    ],
)
def test_a_tool_offset_that_is_no_tool_says_why(tool_offset_m, problem):
    said = K.tool_offset_problem(tool_offset_m)
    if problem is None:
        assert said is None
    else:
        assert said is not None and said.startswith(problem), said
        assert "check the unit" in said


def test_ik_respects_limits():
    # The elbow is limited to +-pi: a seed far outside cannot pull it past the limit.
    q = ik(home_tip_base_m(3), [0, 0, 10.0, 0, 0, 0])
    assert abs(q[2]) <= math.pi


def test_boxes_and_base_pose():
    for dimension in DIMENSIONS:
        lo, hi = target_box_base_m(dimension)
        assert np.all(lo <= hi)
        assert np.sum(hi > lo) == dimension
        extent_world = [hi_w - lo_w for lo_w, hi_w in TARGET_BOX_WORLD_M[dimension]]
        # The yaw is a quarter turn: world x runs along base y, world y along base -x.
        np.testing.assert_allclose(hi - lo, [extent_world[1], extent_world[0], extent_world[2]])
    # T_world_base and base_pose_world describe the same pose.
    position, quat_wxyz = base_pose_world(3)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat_wxyz)
    np.testing.assert_allclose(R.reshape(3, 3), T_world_base(3)[:3, :3], atol=1e-12)
    np.testing.assert_allclose(position, T_world_base(3)[:3, 3])
    # The paper's 3-D box corner (x lo, y lo, z lo) in the world maps into the base-frame box.
    corner_world = [-0.752399, 0.09452, 0.98948]
    p = world_to_base(corner_world, 3)
    lo, hi = target_box_base_m(3)
    assert np.all(p >= lo - 1e-12) and np.all(p <= hi + 1e-12)


@pytest.mark.parametrize("move_m", [0.17, 0.003])
def test_move_to_settles_at_goal(move_m):
    sim = ArmSim()
    home = home_joints_rad(3)
    sim.reset(home)
    p_goal = home_tip_base_m(3) + move_m * np.array([0.6, -0.48, 0.64])
    q_goal = ik(p_goal, home)
    steps = sim.move_to(q_goal)
    assert steps < 200
    assert np.linalg.norm(sim.tip_base_m() - fk(q_goal)[0]) <= 5e-5
    assert np.linalg.norm(sim.tip_base_m() - p_goal) <= 5e-5


def test_every_move_settles_even_a_servo_limit_cycle():
    """10,000 moves in the three boxes (half box-to-box, half a DASS-sized step from a random
    point) all settle within MAX_STEPS at their goal, among them the moves whose shoulder_pan
    servo falls into a torque-limit cycle on implicitfast (the first one found is pinned)."""
    cycling = (  # start, goal: shoulder_pan flips at +-330 N m every step on implicitfast
        [-0.18412073223156036, -1.5438833386391573, 2.12681188366875, -2.153725215006037,
         -1.5707964008174495, -0.18412079035329815],
        [-0.19894872456703871, -1.5407167217059734, 2.123769948981365, -2.153849554070287,
         -1.5707963267948966, -0.19894872456703871],
    )  # fmt: skip # two pinned 6-joint vectors, one per row, not one float per line
    moves = [tuple(np.array(q) for q in cycling)]
    for dimension in (1, 2, 3):
        rng = np.random.default_rng(dimension)
        lo, hi = target_box_base_m(dimension)
        home = home_joints_rad(dimension)
        for i in range(3333):
            p0 = rng.uniform(lo, hi)
            step = rng.normal(size=3)
            step *= rng.choice([0.1, 0.05, 0.025, 0.0125]) / np.linalg.norm(step)
            p1 = rng.uniform(lo, hi) if i % 2 else np.clip(p0 + step, lo, hi)
            q0 = ik(p0, home)
            moves.append((q0, ik(p1, q0)))
    sim = ArmSim()
    unsettled = 0
    for q0, q1 in moves:
        sim.reset(q0)
        unsettled += sim.move_to(q1) >= MAX_STEPS
        assert np.abs(sim.joints_rad() - q1).max() < SETTLE_ANGLE_RAD
    assert unsettled == 0 and len(moves) == 10_000


def test_kinematic_mode_and_markers():
    sim = ArmSim()
    q = home_joints_rad(2)
    sim.set_joints(q)
    np.testing.assert_allclose(sim.joints_rad(), q)
    np.testing.assert_allclose(sim.tip_base_m(), home_tip_base_m(2), atol=1e-6)
    sim.set_target_marker([0.1, 0.2, 0.3])
    np.testing.assert_allclose(sim.data.site_xpos[sim.model.site("target").id], [0.1, 0.2, 0.3])
    sim.set_camera_pose([1.0, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(sim.data.cam_xpos[sim.model.camera("camera").id], [1.0, 0.0, 0.5])
    # Instances share one compiled model.
    assert ArmSim().model is sim.model
