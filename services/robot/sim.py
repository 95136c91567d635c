"""MuJoCo simulation of a UR arm with its needle, in the UR DH base frame (the model's world)."""

import copy
import functools
from collections.abc import Callable

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from services.robot.arms import UR10, Arm
from services.robot.model import compiled_model

# Settled: every joint within this angle of its goal and slower than SETTLE_SPEED_RAD_S.
# The tip moves at most sum_i |J_i| * angle; the joints' lever arms to the tip add up to < 3.85 m
# over the task boxes, so 1.2e-5 rad keeps the tip within 0.046 mm of fk(q_goal).
SETTLE_ANGLE_RAD = 1.2e-5
# A servo this slow still coasts speed/omega ~ 1e-5 rad: the tip is at rest, not passing through.
SETTLE_SPEED_RAD_S = 4e-4
# Steps per mj_step call between settle checks: the loop stays in C, the overshoot past the
# settle instant stays below 4 steps.
STEPS_PER_CHECK = 4
# Even a 0.3 mm move needs ~10 steps to settle: checking earlier only costs Python time.
MIN_STEPS = 8
# Gives up after 4 s of simulated time; a corner-to-corner move across a box takes ~70 steps.
MAX_STEPS = 250
# A move not settled by then is caught in a limit cycle: a servo at its torque limit on every
# step, its sign flipping each step (0.2 % of moves: implicitfast integrates a clamped actuator's
# kv damping explicitly, and at 16 ms that overshoots). The rest of the move then runs at half the
# step, where the cycle dies out: over 10,000 random moves in the three boxes, 20 never settled
# without the switch, none with it, the slowest after 109 steps' time
# (tests/services/robot/test_kinematics_and_sim.py).
# The full implicit integrator at 16 ms was tried too: it only lets the cycle drift, for ~150 steps.
SETTLE_FALLBACK_STEPS = 96


# The settling model's step is the model's divided by this.
SETTLING_SUBSTEPS = 2


def settling_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """The same model at a finer time step, for moves caught in a limit cycle; the same sizes,
    so it steps any MjData of ``model``."""
    fine = copy.deepcopy(model)
    fine.opt.timestep /= SETTLING_SUBSTEPS
    return fine


@functools.cache
def _settling_model(arm: Arm) -> mujoco.MjModel:
    return settling_model(compiled_model(arm))


def _at_rest(q_rad: list[float], q_goal_rad: list[float], qvel_rad_s: list[float]) -> bool:
    """Settled (see SETTLE_ANGLE_RAD). Plain floats: for six joints, a third of the time of numpy's
    reductions, and the settle check runs a few times every env step. A NaN is never at rest."""
    return all([abs(q - g) < SETTLE_ANGLE_RAD for q, g in zip(q_rad, q_goal_rad, strict=True)]) and all(
        [abs(v) < SETTLE_SPEED_RAD_S for v in qvel_rad_s]
    )


class ArmSim:
    """One arm state (MjData) on the arm's shared model. All positions are in the base frame.

    ``model`` replaces the shared one with a model of the same arm that carries more to look at
    (the rendered cell's marker plates: visual geoms on bodies with explicit inertials, so the
    dynamics are the same); it needs its own settling twin (:func:`settling_model`)."""

    def __init__(self, model: mujoco.MjModel | None = None, arm: Arm = UR10) -> None:
        self.arm = arm
        self.model = compiled_model(arm) if model is None else model
        self._settling = _settling_model(arm) if model is None else settling_model(model)
        self.data = mujoco.MjData(self.model)
        self._tip_site = self.model.site("tip").id
        self._target_mocap = self.model.body("target").mocapid[0]
        self._camera_mocap = self.model.body("camera").mocapid[0]

    def reset(self, q_rad: ArrayLike) -> None:
        """Place the arm at rest at `q_rad`, servos holding it there."""
        self._place_at_rest(q_rad, mujoco.mj_forward)

    def move_to(self, q_goal_rad: ArrayLike) -> int:
        """Command joint goals and integrate the dynamics until the arm settles; returns substeps.

        Stops after MAX_STEPS even if not settled (then the return value is MAX_STEPS or more); the
        caller compares joints_rad() with the goal.
        """
        m, d = self.model, self.data
        d.ctrl[:] = q_goal_rad
        goal = d.ctrl.tolist()
        mujoco.mj_step(m, d, nstep=MIN_STEPS)
        steps, substeps = MIN_STEPS, 1
        while steps < MAX_STEPS:
            if _at_rest(d.qpos.tolist(), goal, d.qvel.tolist()):
                break
            if steps >= SETTLE_FALLBACK_STEPS and substeps == 1:
                m, substeps = self._settling, SETTLING_SUBSTEPS
            mujoco.mj_step(m, d, nstep=STEPS_PER_CHECK * substeps)
            steps += STEPS_PER_CHECK
        # mj_step leaves site positions one step behind qpos: bring them up to date.
        mujoco.mj_kinematics(m, d)
        return steps

    def set_joints(self, q_rad: ArrayLike) -> None:
        """Kinematic mode: teleport the arm to `q_rad` at rest, no dynamics."""
        self._place_at_rest(q_rad, mujoco.mj_kinematics)

    def _place_at_rest(
        self, q_rad: ArrayLike, propagate: Callable[[mujoco.MjModel, mujoco.MjData], None]
    ) -> None:
        """The arm at `q_rad`, still, its servos commanded to hold it; then `propagate` updates
        what follows from the joints: mj_forward all of it, as the dynamics will step from here;
        mj_kinematics only the poses, all that kinematic mode reads."""
        self.data.qpos[:] = q_rad
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = q_rad
        propagate(self.model, self.data)

    def tip_base_m(self) -> np.ndarray:
        """Needle tip position (3,), metres, base frame."""
        return self.data.site_xpos[self._tip_site].copy()

    def joints_rad(self) -> np.ndarray:
        return self.data.qpos.copy()

    def set_target_marker(self, p_base_m: ArrayLike, quaternion_wxyz: ArrayLike | None = None) -> None:
        """The target body at ``p_base_m``, turned by ``quaternion_wxyz`` (a rendered cell's target
        marker faces its camera; the default target is a sphere, whose turn nobody sees)."""
        self.data.mocap_pos[self._target_mocap] = p_base_m
        if quaternion_wxyz is not None:
            self.data.mocap_quat[self._target_mocap] = quaternion_wxyz
        # Mocap poses reach the body and site frames (and a renderer) only through kinematics.
        mujoco.mj_kinematics(self.model, self.data)

    def set_camera_pose(self, position_m: ArrayLike, quaternion_wxyz: ArrayLike) -> None:
        """Pose of the MuJoCo camera frame (looks along -z, y up) in the base frame."""
        self.data.mocap_pos[self._camera_mocap] = position_m
        self.data.mocap_quat[self._camera_mocap] = quaternion_wxyz
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
