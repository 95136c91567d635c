"""``HandEye-v0``: the eye-to-hand reaching task of the paper on a simulated UR arm (the spec's robot;
the paper's UR10 by default).

One step: the actor's action becomes a tip goal through the spec's action function, the goal
becomes joint goals through the inverse kinematics (needle kept vertical), the arm's position
servos drive the arm there in MuJoCo until it settles, and the camera measures the tip again.

The observation is what a robot with an uncalibrated camera has: the target-minus-tip error as the
camera sees it (camera frame, optional Gaussian noise on each seen point), divided by the metres
one unit of action moves at that distance (so its size means the same in every DASS tier), and the
previous action. The policy never sees the camera pose. Reward and success use the simulator's
ground-truth tip-target distance (TTD).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from services.robot import arms, kinematics, workspace
from services.robot.geometry import geometry_record
from services.robot.sim import MAX_STEPS, ArmSim
from services.spec import CameraRange, JobSpec
from services.task.camera import CameraPose, R_mujoco_from_opencv, quaternion_from_R, seen_point_noise
from services.task.shaping import ActionFunction, RewardFunction

ENV_ID = "HandEye-v0"


def target_box(spec: JobSpec) -> tuple[np.ndarray, np.ndarray]:
    """The spec's target box in the base frame: its own, or the paper's for its dimension."""
    if spec.target_box_m is not None:
        return np.array(spec.target_box_m.lo), np.array(spec.target_box_m.hi)
    lo, hi = workspace.target_box_base_m(spec.dimension, arms.arm(spec.robot))
    return np.array(lo, dtype=float), np.array(hi, dtype=float)


def free_axes(box_lo_m: np.ndarray, box_hi_m: np.ndarray) -> tuple[int, ...]:
    """The base-frame axes a target box spans: the action's components, in order."""
    return tuple(int(i) for i in np.flatnonzero(box_hi_m > box_lo_m))


def action_function(spec: JobSpec) -> ActionFunction:
    """The spec's action function over its target box's free axes."""
    lo_m, hi_m = target_box(spec)
    return ActionFunction(spec.shaping, lo_m, hi_m, free_axes(lo_m, hi_m))


def home_joints_rad(spec: JobSpec) -> np.ndarray:
    """Where every episode starts: the needle vertical at the centre of the spec's box, on the
    IK branch the workspace was laid out for."""
    lo, hi = target_box(spec)
    arm = spec.arm()
    return kinematics.ik((lo + hi) / 2.0, _branch_seed_rad(spec), arm=arm)


def _branch_seed_rad(spec: JobSpec) -> np.ndarray:
    """The home of the paper's box for the spec's dimension, or the branch seed for a box its arm
    was not placed for."""
    try:
        return workspace.home_joints_rad(spec.dimension, arms.arm(spec.robot))
    except kinematics.Unreachable:
        return workspace.HOME_BRANCH_SEED_RAD


def box_out_of_reach(spec: JobSpec) -> str | None:
    """Why the arm cannot work the spec's target box with the needle vertical, or None: the
    centre, where every episode starts, and every corner must have a joint solution."""
    lo, hi = target_box(spec)
    arm = spec.arm()
    try:
        q_home_rad = home_joints_rad(spec)
    except kinematics.Unreachable as exc:
        return f"its centre {np.round((lo + hi) / 2, 4).tolist()} m, where every episode starts: {exc}"
    for corner in itertools.product(*zip(lo, hi, strict=True)):
        try:
            kinematics.ik(np.array(corner), q_home_rad, arm=arm)
        except kinematics.Unreachable as exc:
            return f"its corner {np.round(corner, 4).tolist()} m: {exc}"
    return None


def model_geometry(spec: JobSpec) -> dict[str, Any]:
    """The geometry record the registry stores with a model trained on this spec: what a client
    needs for its own kinematics of the robot, the camera and the target box."""
    return geometry_record(
        arm=spec.arm(),
        dimension=spec.dimension,
        camera_position_m=spec.camera.position_m,
        camera_quaternion_wxyz=spec.camera.quaternion_wxyz,
        target_box_m=target_box(spec),
        home_joints_rad=home_joints_rad(spec),
    )


def clip_action(action) -> np.ndarray:
    """The actor's output as the environment applies it: float32, clipped to [-1, 1]."""
    return np.minimum(np.maximum(np.asarray(action, dtype=np.float32), -1.0), 1.0)


def observation(
    e_cam_m: np.ndarray, prev_action: np.ndarray, action_fn: ActionFunction
) -> tuple[np.ndarray, float]:
    """The policy's input and the seen distance, from the target-minus-tip error as the camera
    sees it (camera frame, m) and the previous action: the error divided by the metres one unit of
    action moves at the seen distance (so its size means the same in every DASS tier). The
    environment and the closed-loop endpoint (services/serving/closed_loop.py) both build it here."""
    ttd_seen_m = math.sqrt(e_cam_m @ e_cam_m)  # the distance the robot can know
    scale_m = action_fn.scale_m(ttd_seen_m)
    return np.concatenate([e_cam_m / scale_m, prev_action]).astype(np.float32), ttd_seen_m


def observation_batch(
    e_cam_m: np.ndarray, prev_action: np.ndarray, action_fn: ActionFunction
) -> tuple[np.ndarray, np.ndarray]:
    """``observation`` for N rows at once (errors (N, 3), previous actions (N, D)): the
    observations (N, 3 + D) and the seen distances (N,), for /predict's array episodes."""
    ttd_seen_m = np.sqrt(np.einsum("ni,ni->n", e_cam_m, e_cam_m))
    scale_m = action_fn.scale_batch_m(ttd_seen_m)
    obs = np.concatenate([e_cam_m / scale_m[:, None], prev_action], axis=1).astype(np.float32)
    return obs, ttd_seen_m


class HandEyeEnv(gym.Env):
    action_space: gym.spaces.Box
    observation_space: gym.spaces.Box
    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self, spec: JobSpec | dict[str, Any] | None = None, render_mode: str | None = None, **fields: Any
    ):
        """``spec`` is a job spec (or its JSON); ``fields`` are spec fields over it, so that
        ``gym.make("HandEye-v0", dimension=2, sim="kinematic")`` works as well. ``render_mode``
        is gymnasium's: None, or "rgb_array" (what SB3's ``make_vec_env`` asks for): :meth:`render`
        then draws the arm and the target as the episode's camera sees them."""
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"HandEye-v0 renders {self.metadata['render_modes']} or nothing (None), "
                f"got render_mode={render_mode!r}"
            )
        self.render_mode = render_mode
        self._renderer: mujoco.Renderer | None = None
        if isinstance(spec, JobSpec) and not fields:
            self.job = spec
        else:
            raw = spec.model_dump(mode="json") if isinstance(spec, JobSpec) else dict(spec or {})
            self.job = JobSpec.model_validate(raw | fields)
        self.box_lo_m, self.box_hi_m = target_box(self.job)
        self.free_axes = free_axes(self.box_lo_m, self.box_hi_m)
        n_act = len(self.free_axes)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n_act,), dtype=np.float32)
        # The seen error in action units (unbounded: a far target is many units away), then the
        # previous action, which is in [-1, 1].
        bound = np.concatenate([np.full(3, np.inf), np.ones(n_act)]).astype(np.float32)
        self.observation_space = gym.spaces.Box(-bound, bound, dtype=np.float32)

        self.reward_fn = RewardFunction(self.job.shaping, self.job.tolerance_m)
        self.action_fn = action_function(self.job)
        self.nominal_camera = self.job.camera.pose()
        self.camera = self.nominal_camera
        self._camera_pinned = False
        self.noise_m = self.job.camera.noise_mm / 1000.0  # across the line of sight (all axes: isotropic)
        self.along_noise_m = self.job.camera.along_noise_mm / 1000.0
        self.arm = self.job.arm()
        self.sim = ArmSim(arm=self.arm)
        self.q_home_rad = home_joints_rad(self.job)
        self._physics = self.job.sim == "physics"

    # -- gymnasium API -------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode at the home pose. ``options`` may fix ``target_base_m`` and ``camera``
        (a :class:`CameraPose`) for this and later episodes' camera. Without a fixed camera, a
        spec with ``camera.randomise`` draws a new placement around the nominal each episode."""
        super().reset(seed=seed)
        options = options or {}
        if "camera" in options:
            self.camera, self._camera_pinned = options["camera"], True
        elif self.job.camera.randomise is not None and not self._camera_pinned:
            self.camera = random_placement(self.nominal_camera, self.job.camera.randomise, self.np_random)
        if "target_base_m" in options:
            self.target_m = np.asarray(options["target_base_m"], dtype=float)
        else:
            self.target_m = self.np_random.uniform(self.box_lo_m, self.box_hi_m)
        self.sim.reset(self.q_home_rad)
        self.sim.set_target_marker(self.target_m)
        self.tip_m = self.sim.tip_base_m()
        self.ttd_m = _distance(self.target_m, self.tip_m)
        self.prev_action = np.zeros(self.action_space.shape, dtype=np.float32)
        self.steps = 0
        self.unsettled_moves = 0
        return self._observe(), self._info(success=self.ttd_m <= self.job.tolerance_m)

    def step(self, action):
        action = clip_action(action)
        p_goal_m = self.action_fn.goal(action, self.tip_m, self.ttd_seen_m, self.np_random)
        info_extra: dict[str, Any] = {}
        try:
            q_goal = kinematics.ik(p_goal_m, self.sim.joints_rad(), arm=self.arm)
        except kinematics.Unreachable as exc:  # the arm holds still, as a real controller would
            q_goal = self.sim.joints_rad()
            info_extra["ik_error"] = str(exc)
        if self._physics:
            info_extra["substeps"] = self.sim.move_to(q_goal)
            # a move still under way after MAX_STEPS: counted, never a silent residual error
            info_extra["settled"] = info_extra["substeps"] < MAX_STEPS
            self.unsettled_moves += not info_extra["settled"]
        else:
            self.sim.set_joints(q_goal)
        self.tip_m = self.sim.tip_base_m()
        ttd_prev_m, self.ttd_m = self.ttd_m, _distance(self.target_m, self.tip_m)
        reward = self.reward_fn(ttd_prev_m, self.ttd_m)
        self.prev_action = action
        self.steps += 1
        success = self.ttd_m <= self.job.tolerance_m
        truncated = not success and self.steps >= self.job.max_steps
        info = self._info(success) | info_extra
        return self._observe(), float(reward), success, truncated, info

    # -- what the camera sees --------------------------------------------------------------------

    def seen_camera_m(self, p_base_m: np.ndarray) -> np.ndarray:
        """A point as the (noisy) camera measures it, camera frame."""
        p_cam = self.camera.to_camera(p_base_m)
        if self.noise_m > 0 or self.along_noise_m > 0:
            g = self.np_random.normal(0.0, 1.0, 3)
            p_cam = p_cam + seen_point_noise(g, p_cam, self.noise_m, self.along_noise_m)
        return p_cam

    def render(self) -> np.ndarray | None:
        """The cell through the episode's camera (H x W x 3 uint8, 480 x 640) for "rgb_array"; None
        otherwise. Offscreen: set MUJOCO_GL=egl on a machine without a display."""
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.sim.model, 480, 640)
        camera = self.camera
        self.sim.set_camera_pose(
            camera.position_m, quaternion_from_R(R_mujoco_from_opencv(camera.R_base_cam))
        )
        self._renderer.update_scene(self.sim.data, camera="camera")
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()

    def _observe(self) -> np.ndarray:
        # The camera's translation cancels in a difference of two seen points; the noise does not.
        e_cam_m = self.camera.R_base_cam.T @ (self.target_m - self.tip_m)
        if self.noise_m > 0 or self.along_noise_m > 0:
            seen_cam_m = np.stack([self.camera.to_camera(self.target_m), self.camera.to_camera(self.tip_m)])
            g = self.np_random.normal(0.0, 1.0, (2, 3))
            n_target, n_tip = seen_point_noise(g, seen_cam_m, self.noise_m, self.along_noise_m)
            e_cam_m += n_target - n_tip
        obs, self.ttd_seen_m = observation(e_cam_m, self.prev_action, self.action_fn)
        return obs

    def _info(self, success: bool) -> dict[str, Any]:
        return {
            "ttd_m": self.ttd_m,
            "success": bool(success),
            "joints_rad": self.sim.joints_rad(),
            "tip_base_m": self.tip_m.copy(),
            "target_base_m": self.target_m.copy(),
            "steps": self.steps,
            "unsettled_moves": self.unsettled_moves,  # this episode's, so far
        }


def random_placement(nominal: CameraPose, span: CameraRange, rng: np.random.Generator) -> CameraPose:
    """A placement drawn uniformly from the range around ``nominal`` (rotation first, then shift)."""
    rotation_deg = rng.uniform(-span.rotation_deg, span.rotation_deg, 3)
    offset_m = rng.uniform(-span.position_m, span.position_m, 3)
    return nominal.moved(rotation_deg, offset_m)


def _distance(a_m: np.ndarray, b_m: np.ndarray) -> float:
    d = a_m - b_m
    return math.sqrt(d @ d)


# No TimeLimit wrapper: the environment truncates at its own spec's max_steps (Table 1: 16), which
# gym.make(..., max_steps=N) sets; a registered limit would cut every other spec at 16.
gym.register(ENV_ID, entry_point="services.task.env:HandEyeEnv")
