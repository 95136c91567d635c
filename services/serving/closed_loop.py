"""One closed-loop step for a robot outside the service: what its camera and controller measured
now in, the next joint goals out.

A real cell does not know where its camera is, and neither does the policy: it sees only the
target-minus-tip error in the camera frame. So one step needs nothing but what the cell measures
(the target and the needle tip as its camera sees them, the controller's joints) and the previous
action of the episode. The observation and the move are built exactly as the environment builds
them (:func:`services.task.env.observation`, the spec's action function, the IK seeded with the
current joints), so a policy behaves identically in the simulator and on the robot; the endpoint
is stateless and the client carries ``prev_action`` from one answer to the next.

When to stop (``done``). The camera measures both points with noise, so the seen distance is the
true one plus noise. The step is done when the seen distance is within the tolerance less a
margin, ``z * sqrt(2) * sigma``: ``sigma`` is the camera's noise per axis on one seen point, the
error is the difference of two seen points (hence ``sqrt(2)``), and ``z`` is the one-sided normal
quantile of ``DONE_CONFIDENCE``. Near the tolerance the seen distance differs from the true one
mostly by the noise along the error's direction, a normal variable of std ``sqrt(2) * sigma``
(the noise across it only lengthens the seen distance). So one check of a tip whose true distance
is at the tolerance says done with probability at most ``1 - DONE_CONFIDENCE``, and less the
farther out it is; a tip that lingers just outside for several steps gets that chance at each.

Frames: ``_cam`` camera frame (OpenCV axes), ``_base`` the UR base frame; metres and radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

from services.robot import kinematics
from services.serving.predict import LoadedModel
from services.task.env import clip_action, observation

# One check of a tip truly at the tolerance says done with probability 1 - DONE_CONFIDENCE at most.
DONE_CONFIDENCE = 0.99
_DONE_Z = float(norm.ppf(DONE_CONFIDENCE))
# The tip may stand this far outside the trained box: the policy's goals are clipped to the box
# and the arm settles within 0.05 mm of them, so a tip farther out is a robot that is not where
# this model's episodes run (another tool, another model, or an arm moved by hand).
TIP_SLACK_M = 0.02
# The IK keeps the needle vertical; a tool tilted more than this was not put there by the policy.
MAX_TOOL_TILT_DEG = 2.0
# No policy step turns a joint this far (0.18 rad at most in 6,000 random measurements): a larger
# turn is an IK branch change or a wrist flip, which no cell should make between two sightings.
MAX_JOINT_STEP_RAD = 0.5


class StepRefused(ValueError):
    """The measurement describes a state the policy never saw, or a move that is not safe; the
    message says what is wrong with ``field`` and what is allowed."""

    def __init__(self, field: str, msg: str):
        super().__init__(msg)
        self.field = field


class ModelCannotStep(RuntimeError):
    """The model cannot drive a real robot step by step (its action function needs the simulator)."""


@dataclass(frozen=True)
class Measurement:
    """What the cell measured at rest, before the next move."""

    target_cam_m: np.ndarray
    tip_cam_m: np.ndarray
    joints_rad: np.ndarray
    prev_action: np.ndarray | None  # the previous answer's action; None at an episode's start
    tool_offset_m: np.ndarray | None = None  # None: the model's needle
    camera_noise_mm: float | None = None  # None: the noise the model was trained with


def done_threshold_m(tolerance_m: float, camera_noise_mm: float) -> float:
    """The seen distance at or below which the tip is within ``tolerance_m`` by the truth with
    probability ``DONE_CONFIDENCE`` (module docstring)."""
    return tolerance_m - _DONE_Z * math.sqrt(2.0) * camera_noise_mm / 1000.0


def next_move(loaded: LoadedModel, seen: Measurement) -> dict:
    """The policy's next move for what the cell measured; raises StepRefused (a field of the
    measurement is outside what the policy was trained on, or the move is not reachable) or
    ModelCannotStep."""
    spec = loaded.spec
    if spec.shaping.action == "static":
        raise ModelCannotStep(
            f"model {loaded.model_id} uses static action shaping (eq. 4), whose goals carry fresh "
            "exploration noise at every step: it cannot be stepped deterministically; use a model "
            "trained with adaptive or dass action shaping"
        )
    n_act = len(loaded.action_fn.free_axes)
    tool_offset_m = _tool_offset(seen.tool_offset_m)
    noise_mm = spec.camera.noise_mm if seen.camera_noise_mm is None else seen.camera_noise_mm
    threshold_m = done_threshold_m(spec.tolerance_m, noise_mm)
    if threshold_m <= 0:
        raise StepRefused(
            "camera_noise_mm",
            f"with {noise_mm:g} mm of noise per axis the camera cannot tell that the tip is within "
            f"the model's tolerance of {spec.tolerance_m * 1000:g} mm ({DONE_CONFIDENCE:.0%} "
            f"confidence needs noise below {spec.tolerance_m * 1000 / (_DONE_Z * math.sqrt(2)):.3g} mm); "
            "average several sightings per point to lower it, or use a model with a larger tolerance",
        )
    joints_rad = _joints(seen.joints_rad)
    prev_action = _prev_action(seen.prev_action, n_act)
    tip_base_m = _tip_base_m(loaded, joints_rad, tool_offset_m)
    e_cam_m = _seen_error_cam_m(loaded, seen.target_cam_m, seen.tip_cam_m, tip_base_m)

    obs, seen_distance_m = observation(e_cam_m, prev_action, loaded.action_fn)
    move = {
        "seen_distance_m": seen_distance_m,
        "tolerance_m": spec.tolerance_m,
        "done_threshold_m": threshold_m,
        "camera_noise_mm": noise_mm,
        "tip_base_m": tip_base_m.tolist(),
        "tool_offset_m": tool_offset_m.tolist(),
    }
    if seen_distance_m <= threshold_m:  # stop: hold still where the tip is
        return move | {
            "done": True,
            "joint_goals_rad": joints_rad.tolist(),
            "tip_goal_base_m": tip_base_m.tolist(),
            "action": [0.0] * n_act,
            "step_m": 0.0,
        }
    action = clip_action(loaded.policy.act(obs[None])[0])
    tip_goal_base_m = loaded.action_fn.goal(action, tip_base_m, seen_distance_m, rng=None)
    field = "tool_offset_m" if seen.tool_offset_m is not None else "joints_rad"
    try:
        q_goal_rad = kinematics.ik(tip_goal_base_m, joints_rad, tool_offset_m=tool_offset_m)
    except kinematics.Unreachable as exc:
        raise StepRefused(field, f"the next tip goal cannot be reached from these joints: {exc}") from exc
    turn_rad = np.abs(q_goal_rad - joints_rad)
    if turn_rad.max() > MAX_JOINT_STEP_RAD:
        i = int(turn_rad.argmax())
        raise StepRefused(
            field,
            f"the next tip goal {np.round(tip_goal_base_m, 4).tolist()} m turns joint {i} "
            f"({kinematics.JOINT_NAMES[i]}) by {turn_rad[i]:.3f} rad, more than the "
            f"{MAX_JOINT_STEP_RAD} rad a policy step ever needs (an IK branch change or a wrist "
            "flip): start the episode at the model's home_joints_rad",
        )
    return move | {
        "done": False,
        "joint_goals_rad": q_goal_rad.tolist(),
        "tip_goal_base_m": tip_goal_base_m.tolist(),
        "action": action.tolist(),
        "step_m": float(np.linalg.norm(tip_goal_base_m - tip_base_m)),
    }


def _tool_offset(tool_offset_m: np.ndarray | None) -> np.ndarray:
    if tool_offset_m is None:
        return kinematics.TOOL_OFFSET_M
    offset = np.asarray(tool_offset_m, float)
    if np.linalg.norm(offset) > kinematics.MAX_TOOL_OFFSET_M:
        raise StepRefused(
            "tool_offset_m",
            f"a tool tip {np.linalg.norm(offset):.3f} m from the flange; at most "
            f"{kinematics.MAX_TOOL_OFFSET_M} m is allowed: check the unit (metres, flange frame; the "
            "model's needle is [0, 0, 0.15])",
        )
    return offset


def _joints(joints_rad: np.ndarray) -> np.ndarray:
    violation = kinematics.limit_violation(joints_rad)
    if violation:
        raise StepRefused("joints_rad", violation)
    return np.asarray(joints_rad, float)


def _prev_action(prev_action: np.ndarray | None, n_act: int) -> np.ndarray:
    if prev_action is None:
        return np.zeros(n_act, dtype=np.float32)
    a = np.asarray(prev_action, float)
    if a.shape != (n_act,) or np.abs(a).max() > 1.0:
        raise StepRefused(
            "prev_action",
            f"expected the previous answer's action: {n_act} numbers in [-1, 1] for this model "
            f"(its target box spans {n_act} axes), or null at an episode's first step; got {len(a)}"
            + ("" if a.shape != (n_act,) else f" with |max| {np.abs(a).max():.3g}"),
        )
    return a.astype(np.float32)


def _tip_base_m(loaded: LoadedModel, joints_rad: np.ndarray, tool_offset_m: np.ndarray) -> np.ndarray:
    tip_base_m, R_base_tool = kinematics.fk(joints_rad, tool_offset_m)
    tilt_deg = math.degrees(math.acos(max(-1.0, min(1.0, -R_base_tool[2, 2]))))
    if tilt_deg > MAX_TOOL_TILT_DEG:
        raise StepRefused(
            "joints_rad",
            f"the tool is tilted {tilt_deg:.1f} deg from pointing straight down; the policy moves a "
            f"vertical needle (at most {MAX_TOOL_TILT_DEG:g} deg): start the episode at the model's "
            "home_joints_rad",
        )
    below = loaded.box_lo_m - TIP_SLACK_M - tip_base_m
    above = tip_base_m - loaded.box_hi_m - TIP_SLACK_M
    for axis, name in enumerate("xyz"):
        if below[axis] > 0 or above[axis] > 0:
            raise StepRefused(
                "joints_rad",
                f"these joints put the tip at {np.round(tip_base_m, 4).tolist()} m (base frame), "
                f"{max(below[axis], above[axis]) * 1000:.1f} mm beyond the {TIP_SLACK_M * 1000:g} mm "
                f"margin of the model's target box on base {name} "
                f"([{loaded.box_lo_m[axis]:.4f}, {loaded.box_hi_m[axis]:.4f}] m): the policy only "
                "ever moved the tip inside it; start the episode at the model's home_joints_rad",
            )
    return tip_base_m


def _seen_error_cam_m(
    loaded: LoadedModel, target_cam_m: np.ndarray, tip_cam_m: np.ndarray, tip_base_m: np.ndarray
) -> np.ndarray:
    target = np.asarray(target_cam_m, float)
    tip = np.asarray(tip_cam_m, float)
    for field, p in (("target_cam_m", target), ("tip_cam_m", tip)):
        if p[2] <= 0:
            raise StepRefused(
                field,
                f"{field} has depth z = {p[2]:.4f} m: a point the camera sees lies in front of it "
                "(camera frame, OpenCV axes: x right, y down, z forward, metres)",
            )
    e_cam_m = target - tip
    # Distances are the same in every frame: a target inside the box is no farther from this tip
    # than the box's farthest corner (plus the margins of a noisy sighting and of the tip).
    farthest_corner_m = np.maximum(np.abs(tip_base_m - loaded.box_lo_m), np.abs(tip_base_m - loaded.box_hi_m))
    reach_m = float(np.linalg.norm(farthest_corner_m)) + 2 * TIP_SLACK_M
    distance_m = float(np.linalg.norm(e_cam_m))
    if distance_m > reach_m:
        raise StepRefused(
            "target_cam_m",
            f"the camera sees the target {distance_m:.3f} m from the tip; the policy was trained "
            f"on targets inside its box, at most {reach_m:.3f} m from this tip: move the target "
            "into the model's target box (or check the units: metres)",
        )
    return e_cam_m
