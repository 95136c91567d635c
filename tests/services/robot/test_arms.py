"""Every UR arm of services/robot/arms.py: its MuJoCo model against its DH, its IK, its boxes, its
servos; and a real arm's own kinematics (the controller's deltas and ur_calibration's YAML)
against an independent product of UR's delta convention."""

import itertools
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.robot import kinematics, workspace
from services.robot.arm_calibration import (
    chain_from_deltas,
    chain_from_yaml_joints,
    departure_m,
    perturbed_arm,
    random_deltas,
    read_kinematics_file,
)
from services.robot.arms import ARMS, UR10, UR10E
from services.robot.model import compiled_model
from services.robot.sim import MAX_STEPS, ArmSim
from services.spec import ArmKinematics, JobSpec
from services.task.env import box_out_of_reach

ROBOTS = tuple(ARMS)

# ur_calibration's third test calibration (Universal_Robots_ROS2_Driver, ur_calibration/test/
# calibration_test.cpp, on a UR10e; also the real robot of its doc/algorithm.rst), as calibration.conf
# deltas, and the kinematics YAML ur_calibration writes from it (its calibration.cpp, run on these).
UR10E_DELTAS = {
    "delta_d": [
        -0.000160188285741325043,
        439.140974079900957,
        -446.027059806332147,
        6.88618689642360149,
        -3.86588496858186748e-05,
        -0.00087908274257374186,
    ],
    "delta_a": [
        2.12234865571205891e-05,
        0.632017132627700651,
        0.00229833638891230319,
        -4.61409023720933908e-05,
        -6.39280053471801522e-05,
        0.0,
    ],
    "delta_theta": [
        -2.41478068943590252e-07,
        1.60233952386694556,
        -1.68607190752171299,
        0.0837331147700118711,
        -1.01260355871157781e-07,
        3.91986209186123702e-08,
    ],
    "delta_alpha": [
        -0.000650246557584166496,
        0.00139416666825590402,
        0.00693818880325995126,
        -0.000811641562390219562,
        0.000411120504570705592,
        0.0,
    ],
}
UR10E_YAML = """
kinematics:
  shoulder:  {x: 0, y: 0, z: 0.18053981171425867, roll: -0, pitch: 0, yaw: -2.414780689435903e-07}
  upper_arm: {x: 2.1223486557120589e-05, y: 0, z: 0, roll: 1.5701460804424159, pitch: 0, yaw: 1.8911545096818167e-06}
  forearm:   {x: -0.61254077444927835, y: 0, z: 0, roll: 3.141548687014847, pitch: 3.1401991803606228, yaw: 3.1415877613168126}
  wrist_1:   {x: -0.57135416827041818, y: -0.0012065472712251624, z: 0.1745080134426083, roll: 0.0069138833359296522, pitch: -0.00058024688848003832, yaw: 5.7687545358446516e-06}
  wrist_2:   {x: -4.6140902372093391e-05, y: -0.11981130168675538, z: 9.7243828872839387e-05, roll: 1.5699846854376098, pitch: 0, yaw: -1.0126035587115778e-07}
  wrist_3:   {x: -6.3928005347180152e-05, y: 0.11567090748208292, z: 4.7554660802913675e-05, roll: 1.5712074470943638, pitch: 3.1415926535897931, yaw: -3.1415926143911723}
  hash: calib_12345
"""  # noqa: E501


def ur_delta_fk(arm, deltas, q):
    """UR's delta convention written out independently: the product over the joints of
    Rz(theta + dtheta + q) Tz(d + dd) Tx(a + da) Rx(alpha + dalpha), by scipy's rotations."""
    T = np.eye(4)
    for i in range(6):
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_euler("z", deltas["delta_theta"][i] + q[i]).as_matrix()
        shift = np.eye(4)
        shift[:3, 3] = [arm.a_m[i] + deltas["delta_a"][i], 0.0, arm.d_m[i] + deltas["delta_d"][i]]
        twist = np.eye(4)
        twist[:3, :3] = Rotation.from_euler("x", arm.alpha_rad[i] + deltas["delta_alpha"][i]).as_matrix()
        T = T @ turn @ shift @ twist
    return T


def reachable_boxes(arm):
    found = []
    for dimension in (1, 2, 3):
        if not _box_problem(arm.name, dimension):
            found.append(dimension)
    return found


def _box_problem(robot, dimension):
    return box_out_of_reach(JobSpec(robot=robot, dimension=dimension))


@pytest.mark.parametrize("robot", ROBOTS)
def test_mjcf_fk_equals_dh_fk(robot):
    arm = ARMS[robot]
    sim = ArmSim(arm=arm)
    tip = sim.model.site("tip").id
    q = np.random.default_rng(0).uniform(-np.array(arm.q_limit_rad), arm.q_limit_rad, (1000, 6))
    p_dh = kinematics.fk_batch(q, arm=arm)
    p_mj = np.empty_like(p_dh)
    for i, qi in enumerate(q):
        sim.set_joints(qi)
        p_mj[i] = sim.data.site_xpos[tip]
    assert np.abs(p_mj - p_dh).max() < 1e-9
    # The scalar FK (4x4 products) agrees with the batch's closed form.
    assert np.abs(kinematics.fk(q[7], arm=arm)[0] - p_dh[7]).max() < 1e-12


@pytest.mark.parametrize("robot", ROBOTS)
def test_ik_round_trip_in_every_box_it_works(robot):
    arm = ARMS[robot]
    boxes = reachable_boxes(arm)
    assert boxes, f"{robot} works none of the paper's boxes"
    for dimension in boxes:
        lo, hi = workspace.target_box_base_m(dimension, arm)
        axes = [np.linspace(a, b, 5) if b > a else [a] for a, b in zip(lo, hi, strict=True)]
        q_home = workspace.home_joints_rad(dimension, arm)
        for p in itertools.product(*axes):
            q = kinematics.ik(np.array(p), q_home, arm=arm)
            p_back, R = kinematics.fk(q, arm=arm)
            assert np.linalg.norm(p_back - p) < 1e-6
            np.testing.assert_allclose(R, kinematics.R_BASE_TOOL_DOWN, atol=1e-9)


def test_which_arms_work_which_boxes():
    # The UR10, UR10e, UR16e, UR5 and UR5e work all three of the paper's boxes; the UR3s (0.5 m of
    # reach) only the 2-D square: the 1.1 m line and the 0.6 m deep 3-D box are beyond them.
    assert {robot: reachable_boxes(arm) for robot, arm in ARMS.items()} == {
        "ur3": [2],
        "ur5": [1, 2, 3],
        "ur10": [1, 2, 3],
        "ur3e": [2],
        "ur5e": [1, 2, 3],
        "ur10e": [1, 2, 3],
        "ur16e": [1, 2, 3],
    }
    assert "out of reach" in _box_problem("ur3", 3)


def test_the_ur10_model_is_the_tuned_one():
    # The table reproduces the hand-tuned UR10 model's servos (ur_arm.xml's own numbers).
    model = compiled_model(UR10)
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], [22428, 23832, 10116, 1370, 1040, 1000])
    np.testing.assert_allclose(-model.actuator_biasprm[:, 2], [557.6, 604.4, 251.2, 6.9, 0.3, 0.0], atol=1e-9)


@pytest.mark.parametrize("robot", ["ur3e", "ur5e", "ur10e", "ur16e", "ur5"])
def test_every_arm_settles_its_moves(robot):
    arm = ARMS[robot]
    dimension = max(reachable_boxes(arm))
    lo, hi = workspace.target_box_base_m(dimension, arm)
    sim = ArmSim(arm=arm)
    q = workspace.home_joints_rad(dimension, arm)
    sim.reset(q)
    rng = np.random.default_rng(1)
    for _ in range(60):
        goal = kinematics.ik(rng.uniform(lo, hi), q, arm=arm)
        assert sim.move_to(goal) < MAX_STEPS
        q = sim.joints_rad()
        assert np.linalg.norm(sim.tip_base_m() - kinematics.fk(goal, arm=arm)[0]) < 1e-4


def test_calibrated_fk_equals_ur_delta_convention():
    q = np.random.default_rng(2).uniform(-2 * math.pi, 2 * math.pi, (1000, 6))
    for arm, deltas in ((UR10E, UR10E_DELTAS), (UR10, random_deltas(3)), (ARMS["ur5"], random_deltas(4))):
        calibrated = arm.calibrated(chain_from_deltas(arm, deltas))
        expected = np.array([ur_delta_fk(arm, deltas, qi)[:3, 3] for qi in q])
        assert np.abs(calibrated.chain().flange_poses(q)[:, :3, 3] - expected).max() < 1e-9
        tips = kinematics.fk_batch(q, arm=calibrated)
        flange_to_tip = np.array(
            [ur_delta_fk(arm, deltas, qi)[:3, :3] @ kinematics.TOOL_OFFSET_M for qi in q]
        )
        assert np.abs(tips - (expected + flange_to_tip)).max() < 1e-9


def test_nominal_ur10_matches_ur_calibrations_reference_pose():
    # ur_calibration's ur10_fw_kinematics_real: these joints put the flange here on the nominal UR10.
    q = [
        -1.6007002035724,
        -1.7271001974689,
        -2.2029998938190,
        -0.8079999128925,
        1.5951000452042,
        -0.0309999624835,
    ]
    np.testing.assert_allclose(
        kinematics.flange_pose(q)[:3, 3],
        [-0.179925914147547, -0.606869755162764, 0.230789102067257],
        atol=1e-9,
    )


def test_the_yaml_and_the_deltas_are_the_same_arm():
    joints = read_kinematics_file(UR10E_YAML)["kinematics"]
    from_yaml = chain_from_yaml_joints({k: v for k, v in joints.items() if k != "hash"})
    from_deltas = chain_from_deltas(UR10E, UR10E_DELTAS)
    q = np.random.default_rng(5).uniform(-2 * math.pi, 2 * math.pi, (500, 6))
    # 6e-10 m: ur_calibration's nominal alpha is 1.570796327, ours pi/2 exactly.
    assert np.abs(from_yaml.flange_poses(q) - from_deltas.flange_poses(q)).max() < 1e-9
    # Read as URDF (ROS's reading of the same file) the calibrated arm is off by micrometres.
    as_urdf = chain_from_yaml_joints({k: v for k, v in joints.items() if k != "hash"}, "urdf")
    off_m = np.abs(as_urdf.flange_poses(q)[:, :3, 3] - from_deltas.flange_poses(q)[:, :3, 3]).max()
    assert 1e-7 < off_m < 1e-4


def test_calibration_conf_is_read():
    text = "[mounting]\n" + "\n".join(f"{k} = [ {', '.join(map(repr, v))}]" for k, v in UR10E_DELTAS.items())
    text += "\ncalibration_status = 2 # 0 == notInitialized / 1 == notLinearised / 2 == Linearised\n"
    assert read_kinematics_file(text) == {"deltas": UR10E_DELTAS}
    with pytest.raises(ValueError, match="neither a calibration.conf"):
        read_kinematics_file("hello: world")


def test_calibrated_ik_refines_to_a_micrometre():
    arm = perturbed_arm(UR10E, seed=7)
    lo, hi = workspace.target_box_base_m(3, UR10E)
    q_home = workspace.home_joints_rad(3, UR10E)
    p = np.random.default_rng(8).uniform(lo, hi, (50, 3))
    for goal in p:
        q = kinematics.ik(goal, q_home, arm=arm)
        p_back, R = kinematics.fk(q, arm=arm)
        assert np.linalg.norm(p_back - goal) < 1e-6
        np.testing.assert_allclose(R, kinematics.R_BASE_TOOL_DOWN, atol=1e-9)
        # The nominal closed form alone misses by the arm's error, millimetres.
        assert np.linalg.norm(kinematics.fk(kinematics.ik(goal, q_home, arm=UR10E), arm=arm)[0] - goal) > 1e-4
    q_batch, ok = kinematics.ik_batch(p, np.tile(q_home, (len(p), 1)), arm=arm)
    assert ok.all() and np.abs(kinematics.fk_batch(q_batch, arm=arm) - p).max() < 1e-6


def test_a_perturbed_arms_model_is_its_chain():
    arm = perturbed_arm(UR10, seed=11)
    sim = ArmSim(arm=arm)
    q = np.random.default_rng(12).uniform(-math.pi, math.pi, (200, 6))
    for qi in q:
        sim.set_joints(qi)
        assert np.linalg.norm(sim.tip_base_m() - kinematics.fk(qi, arm=arm)[0]) < 1e-9
    assert 1e-4 < departure_m(UR10, arm.chain()) < 0.02


def test_kinematics_of_another_arm_are_refused():
    # The YAML is the whole chain: a UR10e's is no UR10's. (Deltas are relative to whichever arm's
    # nominal DH they are added to: the request's robot says which.)
    ur10e_yaml = ArmKinematics.model_validate(read_kinematics_file(UR10E_YAML))
    with pytest.raises(ValueError, match="from the nominal UR10's"):
        ur10e_yaml.arm("ur10")
    assert ur10e_yaml.arm("ur10e").calibration is not None
    with pytest.raises(ValueError, match="exactly one"):
        ArmKinematics()
