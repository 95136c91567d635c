"""The simulated cell in its own process (services/cell/simulated.py): it is a robot and a camera,
its moves settle, its camera sees the truth with the asked noise, the child's errors and its death
reach the caller; and the dry-run robot (services/cell/dry_run.py), which never moves."""

from __future__ import annotations

import io
import os
import signal

import numpy as np
import pytest

from services.cell.dry_run import DryRunRobot
from services.cell.protocol import Camera, Robot
from services.cell.simulated import CellError, SimulatedCell
from services.robot import kinematics
from services.spec import JobSpec
from services.task.env import home_joints_rad, target_box

SPEC_3D = JobSpec()
CAMERA = SPEC_3D.camera.pose()
BOX_LO_M, BOX_HI_M = target_box(SPEC_3D)
HOME_RAD = home_joints_rad(SPEC_3D)


@pytest.fixture(scope="module")
def cell():
    """One noiseless cell for the tests that only read it (starting a child costs ~1.5 s)."""
    with SimulatedCell(CAMERA, noise_mm=0.0, seed=0) as c:
        yield c


def test_cell_runs_in_its_own_process_and_is_a_robot_and_a_camera(cell):
    assert cell.pid != os.getpid()
    assert isinstance(cell, Robot) and isinstance(cell, Camera)


@pytest.mark.parametrize("corner", [0.5, 0.0, 1.0, 0.25])
def test_movej_returns_settled_at_fk_of_the_goal(cell, corner):
    q_goal = kinematics.ik(BOX_LO_M + corner * (BOX_HI_M - BOX_LO_M), HOME_RAD)
    cell.movej(HOME_RAD)
    cell.movej(q_goal)
    cell.place_target(BOX_LO_M)
    _, tip_base_m = cell.truth()
    assert np.linalg.norm(tip_base_m - kinematics.fk(q_goal)[0]) < 1e-4  # 0.1 mm
    np.testing.assert_allclose(cell.joints_rad(), q_goal, atol=1e-4)


def test_see_without_noise_is_the_truth_in_the_camera_frame(cell):
    cell.movej(HOME_RAD)
    cell.place_target(BOX_LO_M + 0.3 * (BOX_HI_M - BOX_LO_M))
    target_cam_m, tip_cam_m = cell.see()
    target_base_m, tip_base_m = cell.truth()
    np.testing.assert_allclose(target_cam_m, CAMERA.to_camera(target_base_m), atol=1e-12)
    np.testing.assert_allclose(tip_cam_m, CAMERA.to_camera(tip_base_m), atol=1e-12)
    np.testing.assert_array_equal(cell.camera_pose().T_base_cam, CAMERA.T_base_cam)


def test_camera_noise_has_the_asked_std_per_axis_independent_and_seeded():
    noise_mm, n = 0.5, 2000
    target_base_m = (BOX_LO_M + BOX_HI_M) / 2
    with SimulatedCell(CAMERA, noise_mm=noise_mm, seed=7) as noisy:
        noisy.movej(HOME_RAD)
        noisy.place_target(target_base_m)
        true_target_base_m, true_tip_base_m = noisy.truth()
        seen = np.array([np.concatenate(noisy.see()) for _ in range(n)])
    truth_cam = np.concatenate([CAMERA.to_camera(true_target_base_m), CAMERA.to_camera(true_tip_base_m)])
    noise = (seen - truth_cam) * 1e3  # mm, 6 columns: target x y z, tip x y z
    # With n = 2000 the std of one axis is known to 1.6 %; its mean to 0.011 mm.
    np.testing.assert_allclose(noise.std(axis=0), noise_mm, rtol=0.06)
    assert np.abs(noise.mean(axis=0)).max() < 0.05
    correlation = np.corrcoef(noise.T) - np.eye(6)  # every axis of every point on its own draw
    assert np.abs(correlation).max() < 0.1
    with SimulatedCell(CAMERA, noise_mm=noise_mm, seed=7) as again:
        again.movej(HOME_RAD)
        again.place_target(target_base_m)
        np.testing.assert_array_equal(np.concatenate(again.see()), seen[0])


def test_child_errors_surface_with_the_childs_message_and_the_cell_keeps_serving():
    with SimulatedCell(CAMERA) as fresh:
        with pytest.raises(CellError, match="place one first") as info:
            fresh.see()
        assert info.value.child_traceback is not None and "Traceback" in info.value.child_traceback
        with pytest.raises(CellError, match="must be 6 finite joint angles"):
            fresh.movej([0.0] * 5)
        with pytest.raises(CellError, match=r"q_rad: joint 2 \(elbow\) is 4.0000 rad, outside"):
            fresh.movej([0.0, -1.0, 4.0, -1.5, -1.5, 0.0])
        with pytest.raises(CellError, match="3 finite numbers"):
            fresh.place_target([0.0, float("nan"), 0.0])
        assert fresh.joints_rad().shape == (6,)  # a refused call leaves the child answering
    with pytest.raises(CellError, match="closed"):
        fresh.joints_rad()
    with pytest.raises(ProcessLookupError):
        os.kill(fresh.pid, 0)  # close() waited for the child to exit


def test_a_bad_cell_config_surfaces_from_the_child():
    with pytest.raises(CellError, match="noise_mm must be a finite number >= 0"):
        SimulatedCell(CAMERA, noise_mm=-1.0)


def test_a_dead_child_is_reported_with_its_exit_code():
    with SimulatedCell(CAMERA) as doomed:
        os.kill(doomed.pid, signal.SIGKILL)
        with pytest.raises(CellError, match=f"pid {doomed.pid}\\) exited with code -9 during joints_rad"):
            doomed.joints_rad()


def test_dry_run_robot_prints_goals_and_never_moves(cell):
    cell.movej(HOME_RAD)
    out = io.StringIO()
    dry = DryRunRobot(cell, out)
    assert isinstance(dry, Robot)
    goal = kinematics.ik(BOX_HI_M, HOME_RAD)
    dry.movej(goal)
    np.testing.assert_allclose(dry.joints_rad(), HOME_RAD, atol=1e-4)
    assert "dry run: movej" in out.getvalue() and "not sent" in out.getvalue()
    assert len(dry.goals_rad) == 1 and np.array_equal(dry.goals_rad[0], goal)
