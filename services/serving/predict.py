"""Joint goals for camera-seen targets: the registered policy run closed-loop in the simulator,
or (transform mode) the model's stored calibration used the classical way.

A target arrives as the camera sees it (camera frame, metres). The true camera pose (the model's,
or a placement given with the request for a camera that has moved) puts it in the base frame, for
the simulator only; the policy itself sees nothing but camera-frame errors, as on the real robot.
Each target is one deterministic episode from the home pose; the joints it ends at are the goals.
In transform mode the fitted ``T_base_cam`` maps the target to a base-frame goal, IK gives the
joint goals, and one movej in the physics simulator shows where the tip really ends.

The loaded models, their cache and their batchers are services/serving/loaded_model.py.

Policy-mode episodes are stepped together: all targets of a request, and of every request for the
same model that is waiting when a round starts, run as one vectorised episode on the model's
:class:`Batcher` thread, one policy call a step for all of them. ``sim="kinematic"`` (the default)
runs them as arrays (services/learning/kinematic_episodes.py): the arm is at its joint goals after each step,
as a position-controlled UR10 is once it has stopped. ``sim="physics"`` runs each in the MuJoCo
servo simulator, from a pool of environments per model (a MuJoCo state costs more to build than
an episode takes), in the episode runner evaluation uses (services/learning/episodes.py); a servo
settles within 0.05 mm of its goal, so the two answers agree but for the rare target whose episode
ends a step apart.

A policy call is padded to a multiple of ``policy.POLICY_ROWS`` rows: a batched forward pass then
rounds every row the same way whatever else is in the batch, so a target's answer does not depend
on which requests it was coalesced with, and a GET, a POST batch and a coalesced request give the
same answer for it (``tests/services/serving/test_predict_batching.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from services.calibration.fit import transform
from services.calibration.from_policy import movej_from_home
from services.learning.episodes import EvaluatedEpisode
from services.robot import kinematics
from services.robot.arms import Arm
from services.serving.loaded_model import (
    LoadedModel,
    TargetOutOfReach,
    check_reachable,
    placement_report,
)
from services.task.camera import CameraPose


class Prediction:
    """One policy-mode request on its way: its targets checked and submitted to the model's
    :class:`Batcher` (``pending``), and :meth:`results`, the answers from its episodes' records.
    :func:`predict` waits for it on the calling thread; an async route awaits ``pending``."""

    def __init__(
        self, loaded: LoadedModel, targets_cam_m: ArrayLike, camera: CameraPose | None, sim: str
    ) -> None:
        """Raises TargetOutOfReach naming the first target outside the model's box."""
        true_camera = camera or loaded.camera
        self.loaded, self.sim = loaded, sim
        self.placement = loaded.placement(camera)
        self.targets_cam_m = np.asarray(targets_cam_m, float)
        targets_base_m = np.array([true_camera.to_base(p) for p in self.targets_cam_m])
        for i, p_base in enumerate(targets_base_m):
            try:
                check_reachable(loaded, p_base)
            except TargetOutOfReach as exc:
                if len(targets_base_m) == 1:
                    raise
                raise TargetOutOfReach(f"targets[{i}]: {exc}") from exc
        self.pending = loaded.batcher.submit(targets_base_m, true_camera, sim)

    def results(self, episodes: list[EvaluatedEpisode]) -> list[dict[str, Any]]:
        loaded, placement = self.loaded, self.placement
        tolerance_m = loaded.spec.tolerance_m
        results = []
        for p_cam, episode in zip(self.targets_cam_m, episodes, strict=True):
            result = {
                "model_id": loaded.model_id,
                "mode": "policy",
                "sim": self.sim,
                "target_cam_m": p_cam.tolist(),
                "target_base_m": episode["target_base_m"],
                "goal_base_m": None,
                "joint_goals_rad": episode["joints_rad"],
                "tip_base_m": episode["tip_base_m"],
                "steps": episode["steps"],
                "reached": episode["success"],
                "final_error_m": episode["final_error_m"],
                "placement": placement,
                "detail": None,
            }
            if not result["reached"]:
                result["detail"] = (
                    f"the policy ended {result['final_error_m'] * 1000:.2f} mm from the target after "
                    f"{result['steps']} steps, outside the model's tolerance of "
                    f"{tolerance_m * 1000:g} mm (the model's held-out success is in its metrics)"
                )
                if not placement["inside_trained_range"]:
                    result["detail"] += "; the camera placement is outside the range the model was trained on"
            results.append(result)
        return results


def predict(
    loaded: LoadedModel, targets_cam_m: ArrayLike, camera: CameraPose | None = None, sim: str = "kinematic"
) -> list[dict[str, Any]]:
    """One closed-loop episode per camera-frame target (``sim`` one of SIMS), coalesced with the
    other requests for the model (:class:`Batcher`); raises TargetOutOfReach naming the first
    target that is outside the model's box."""
    prediction = Prediction(loaded, targets_cam_m, camera, sim)
    return prediction.results(prediction.pending.result())


@dataclass(frozen=True)
class Fit:
    """What a transform-mode answer maps targets through: the model's own fitted ``T_base_cam``, or
    a client's stored calibration (its id, its tool and the arm it was fitted on), whose true
    camera the service does not know."""

    T_base_cam: np.ndarray
    calibration_id: str | None = None
    tool_offset_m: np.ndarray | None = None
    arm: Arm | None = None  # None: the model's arm


def answer(
    loaded: LoadedModel,
    targets_cam_m: np.ndarray,
    camera: CameraPose | None,
    sim: str,
    fit: Fit | None = None,
) -> list[dict[str, Any]] | Prediction:
    """/predict's answer: without ``fit`` the policy's (a :class:`Prediction` whose episodes are
    still to run), with one the transform's, answered now. Raises TargetOutOfReach."""
    if fit is None:
        return Prediction(loaded, targets_cam_m, camera, sim)
    return predict_transform(
        loaded,
        targets_cam_m,
        fit.T_base_cam,
        camera,
        calibration_id=fit.calibration_id,
        tool_offset_m=fit.tool_offset_m,
        arm=fit.arm,
    )


def predict_transform(
    loaded: LoadedModel,
    targets_cam_m: np.ndarray,
    T_base_cam: np.ndarray,
    camera: CameraPose | None = None,
    *,
    calibration_id: str | None = None,
    tool_offset_m: np.ndarray | None = None,
    arm: Arm | None = None,
) -> list[dict[str, Any]]:
    """Joint goals through the fitted ``T_base_cam``, no policy: goal = R p_cam + t, IK from the
    home pose, one movej in the physics simulator; the error is the settled tip's distance from
    the target where the true camera (the model's, or ``camera``) puts it.

    With ``calibration_id`` the fit is a client's stored calibration of its own camera, whose true
    pose the service does not know: only ``camera`` can say where it is, and without one
    ``reached`` and ``final_error_m`` are None and ``target_base_m`` is the target mapped through
    the fit. ``tool_offset_m`` (the calibration's tool) is the tip IK places and the tip reported;
    None is the model's needle. ``arm`` (the calibration's: its own kinematics, or the nominal DH it
    was fitted with) is the arm IK solves on and the reported tip is of; None is the model's. The
    simulator moves the model's arm to those joints: only their settled angles are used then.

    Every goal is solved before anything moves: raises TargetOutOfReach naming the first target
    whose goal has no joint solution. There is no box check as in policy mode: the arm goes
    wherever IK reaches, though the calibration's accuracy was measured inside the box.
    """
    true_camera = camera if calibration_id is not None else camera or loaded.camera
    fitted_camera = CameraPose(T_base_cam[:3, 3].copy(), T_base_cam[:3, :3].copy())
    placement = placement_report(loaded, true_camera or fitted_camera)
    source = f"calibration {calibration_id}" if calibration_id is not None else "the model's calibration"
    ik_tool_m = kinematics.TOOL_OFFSET_M if tool_offset_m is None else np.asarray(tool_offset_m, float)
    targets_cam_m = np.asarray(targets_cam_m, float)
    goals_base_m = transform(T_base_cam, targets_cam_m)
    tolerance_m = loaded.spec.tolerance_m
    results = []
    with loaded.env() as env:  # only its arm and home pose: no episode runs
        ik_arm = arm or env.arm
        q_goals_rad = []
        for i, goal_base_m in enumerate(goals_base_m):
            try:
                q_goals_rad.append(
                    kinematics.ik(goal_base_m, env.q_home_rad, tool_offset_m=ik_tool_m, arm=ik_arm)
                )
            except kinematics.Unreachable as exc:
                which = f"targets[{i}]: " if len(goals_base_m) > 1 else ""
                raise TargetOutOfReach(
                    f"{which}mapped through {source} the target is "
                    f"{np.round(goal_base_m, 5).tolist()} m (base frame), which the arm cannot reach: {exc}"
                ) from exc
        for p_cam, goal_base_m, q_goal_rad in zip(targets_cam_m, goals_base_m, q_goals_rad, strict=True):
            tip_base_m = movej_from_home(env.sim, env.q_home_rad, q_goal_rad)
            if tool_offset_m is not None or arm is not None:  # the client's tool and arm
                tip_base_m = kinematics.fk(env.sim.joints_rad(), ik_tool_m, arm=ik_arm)[0]
            result = {
                "model_id": loaded.model_id,
                "mode": "transform",
                "sim": "physics",  # the one movej
                "target_cam_m": p_cam.tolist(),
                "goal_base_m": goal_base_m.tolist(),
                "joint_goals_rad": q_goal_rad.tolist(),
                "tip_base_m": tip_base_m.tolist(),
                "kinematics": ik_arm.calibration.source if ik_arm.calibration is not None else "nominal DH",
                "steps": 1,
                "placement": placement,
            }
            if true_camera is None:
                results.append(
                    {
                        **result,
                        "target_base_m": goal_base_m.tolist(),
                        "reached": None,
                        "final_error_m": None,
                        "detail": _no_ground_truth(calibration_id),
                    }
                )
                continue
            target_base_m = true_camera.to_base(p_cam)
            error_m = float(np.linalg.norm(tip_base_m - target_base_m))
            reached = error_m <= tolerance_m
            if calibration_id is not None:
                why = (
                    f"calibration {calibration_id} is that far off for this camera (its sigmas are in "
                    f"GET /calibrations/{calibration_id})"
                )
            else:
                why = (
                    "the camera has moved since training, or the calibration is that far off here (its "
                    f"touch test is in GET /models/{loaded.model_id}/calibration)"
                )
            results.append(
                {
                    **result,
                    "target_base_m": target_base_m.tolist(),
                    "reached": reached,
                    "final_error_m": error_m,
                    "detail": None
                    if reached
                    else (
                        f"through {source} the tip ended {error_m * 1000:.2f} mm from the "
                        f"target, outside the model's tolerance of {tolerance_m * 1000:g} mm: {why}"
                    ),
                }
            )
    return results


def _no_ground_truth(calibration_id: str | None) -> str:
    return (
        f"no ground truth: calibration {calibration_id} is of a client's camera, whose true pose the "
        "service does not know, so reached and final_error_m are null; target_base_m is the target "
        "mapped through the calibration and tip_base_m where the simulated arm's tip settles at the "
        "joint goals (give a camera placement to have the simulator judge them)"
    )
