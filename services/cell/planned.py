"""``handeye drive --mode calibrate``: the cell calibrated by the moves ``POST /calibrations/plan``
chooses, then ``POST /calibrations`` with those samples.

Each round: ask the plan with every sample so far, stop if its sigma goal is met, else one long
movej to its pose, one sighting of the tip, one more sample. The samples carry their covariances
(a marker camera's, or the point camera's noise per axis), so the stored calibration's model
sigmas are the ones the plan aimed at. Nothing here knows the camera: the cell's truth, when it
has one, only scores the result.

The plan is stateless, so a calibration goes on from a :class:`~services.cell.progress.PlanState`
(a session file's, after an interruption) as if it had never stopped: the same samples and unseen
poses give the same next pose.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np

from services.calibration.fit import pose_errors
from services.cell.cells import DriveCell
from services.cell.client import HandEyeClient, Sample
from services.cell.drive_report import within
from services.cell.progress import PlanState, SessionProgress
from services.cell.protocol import NotSeen, Robot, SightingCamera
from services.robot import kinematics

# The plan's goal unless told otherwise: at 0.5 mm of camera noise over the 3-D box, ~25 moves,
# and 0.1 degree / 1 mm of the truth on every one of 20 hidden placements (BENCHMARKS.md).
DEFAULT_SIGMA_DEG = 0.06
DEFAULT_SIGMA_MM = 0.6
DEFAULT_MAX_MOVES = 60
# A noiseless simulated camera is told this much (mm per axis): the plan and the fit need a noise.
_MIN_NOISE_MM = 1e-3


@dataclass(frozen=True)
class CalibrationGoal:
    """Stop when both sigmas are within these, or after ``max_moves`` moves."""

    sigma_deg: float = DEFAULT_SIGMA_DEG
    sigma_mm: float = DEFAULT_SIGMA_MM
    max_moves: int = DEFAULT_MAX_MOVES

    def __post_init__(self) -> None:
        for name, value in (("sigma_deg", self.sigma_deg), ("sigma_mm", self.sigma_mm)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        if not 4 <= self.max_moves <= 1000:
            raise ValueError(f"max_moves must be 4-1000 (4 poses fix a first camera), got {self.max_moves}")


def calibrate_planned(
    client: HandEyeClient,
    model_id: str,
    cell: DriveCell,
    robot: Robot,
    noise_mm: float,
    goal: CalibrationGoal,
    out: TextIO,
    progress: bool = True,
    taken: list[Sample] | None = None,
    state: PlanState | None = None,
    saved: Callable[[], None] = lambda: None,
) -> dict[str, Any]:
    """Plan, move, sight until the goal is met; post the calibration; score it by the cell's truth
    when there is one. ``taken``: samples of this camera already in hand (a check's), which the
    plan starts from. ``state``: the calibration so far, which it goes on from and adds each move
    to (``saved`` called after each). Returns the report's calibration keys
    (``calibration_moves`` the planned moves, those of ``state`` included)."""
    state = state if state is not None else PlanState()
    if not state.samples and not state.moves:
        state.samples.extend(taken or [])
    samples, unseen = state.samples, state.unseen_joints_rad
    while True:
        noise = _sent_noise_mm(cell, noise_mm)
        plan = client.plan(model_id, samples, noise, goal.sigma_deg, goal.sigma_mm, unseen)
        if plan["goal_met"] or state.moves >= goal.max_moves:
            break
        q_rad = np.asarray(plan["next"]["joints_rad"], float)
        try:
            sample = _sample_at(cell, robot, q_rad, noise_mm, target_still=bool(samples))
        except NotSeen as exc:  # the target or the arm in the way: the plan leaves this pose out
            unseen.append(q_rad)
            state.moves += 1
            saved()
            if progress:
                print(f"calibration move {state.moves}: not seen, left out ({exc})", file=out)
            continue
        samples.append(sample)
        state.moves += 1
        saved()
        if progress:
            sigma = plan["translation_sigma_mm"]
            shown = (
                "no fit yet"
                if sigma is None
                else f"sigma {plan['rotation_sigma_deg']:.4f} deg / {sigma:.3f} mm"
            )
            print(f"calibration move {state.moves}: {plan['phase']}, {shown}", file=out)
    answer = client.calibrate(samples, model_id=model_id, tool_offset_m=kinematics.TOOL_OFFSET_M)
    report: dict[str, Any] = {
        "calibration_id": answer["id"],
        "calibration_moves": state.moves,
        "goal_met": bool(plan["goal_met"]),
        "sigma_goal_deg": goal.sigma_deg,
        "sigma_goal_mm": goal.sigma_mm,
        "n_samples": answer["n_samples"],
        "unseen_poses": len(unseen),
        "n_inliers": answer["n_inliers"],
        "residual_rms_mm": answer["residual_rms_mm"],
        "rotation_sigma_deg": answer["rotation_sigma_model_deg"],
        "translation_sigma_mm": answer["translation_sigma_model_mm"],
        "rotation_sigma_bootstrap_deg": answer["rotation_sigma_deg"],
        "translation_sigma_bootstrap_mm": answer["translation_sigma_mm"],
        "rotation_error_deg": None,
        "translation_error_mm": None,
    }
    true_camera = cell.true_camera()
    if true_camera is not None:
        rotation_error_deg, translation_error_mm = pose_errors(
            np.asarray(answer["T_base_cam"], float), true_camera.T_base_cam
        )
        report |= {
            "rotation_error_deg": rotation_error_deg,
            "translation_error_mm": translation_error_mm,
            "rotation_within_3_sigma": within(rotation_error_deg, report["rotation_sigma_deg"]),
            "translation_within_3_sigma": within(translation_error_mm, report["translation_sigma_mm"]),
        }
    return report


def calibration_to_use(
    client: HandEyeClient,
    model_id: str,
    cell: DriveCell,
    robot: Robot,
    target_base_m: np.ndarray,
    noise_mm: float,
    goal: CalibrationGoal,
    calibration_id: str | None,
    out: TextIO,
    progress: bool,
    done: SessionProgress | None = None,
) -> dict[str, Any]:
    """A calibration to go on with: ``calibration_id`` if a check finds the camera where it was,
    else a planned calibration (reported with the check that asked for it). ``target_base_m``:
    where a simulated cell puts its target (the camera sees it with the tip). ``done``: the
    session's progress, whose check and plan this goes on from and adds to."""
    done = done if done is not None else SessionProgress()
    cell.place("the calibration's target", target_base_m if cell.simulated else None)
    checked: dict[str, Any] = {}
    if calibration_id is not None:
        if done.check is None:
            answer = check_stored(client, model_id, calibration_id, cell, robot, noise_mm,
                                  taken=done.check_samples, saved=done.saved)  # fmt: skip
            done.check = {k: v for k, v in answer.items() if k != "samples"}
            done.saved()
        answer = done.check
        keys = ("moved", "statistic", "threshold", "p_value", "rotation_deg", "translation_mm", "check_moves")
        checked = {"check": {k: answer[k] for k in keys}}
        if progress:
            verdict = "moved: calibrating anew" if answer["moved"] else "unmoved: reaching through it"
            print(f"calibration {calibration_id}: {verdict} (chi-square {answer['statistic']:.1f})", file=out)
        if not answer["moved"]:
            return checked | {"calibration_id": calibration_id, "calibration_moves": 0}
        # The check's samples are of the camera as it stands now: the new calibration starts there.
        return checked | calibrate_planned(
            client, model_id, cell, robot, noise_mm, goal, out, progress, done.check_samples, done.plan,
            done.saved,
        )  # fmt: skip
    return checked | calibrate_planned(
        client, model_id, cell, robot, noise_mm, goal, out, progress, None, done.plan, done.saved
    )


def check_stored(
    client: HandEyeClient, model_id: str, calibration_id: str, cell: DriveCell, robot: Robot, noise_mm: float,
    samples: int = 3, taken: list[Sample] | None = None, saved: Callable[[], None] = lambda: None,
) -> dict[str, Any]:  # fmt: skip
    """``POST /calibrations/{id}/check`` with ``samples`` new samples at the plan's first (spread)
    poses: the answer, with ``check_moves`` and the ``samples`` themselves. ``taken``: the check's
    samples so far, which it goes on from and adds each new one to (``saved`` called after each)."""
    taken = taken if taken is not None else []
    while len(taken) < samples:
        plan = client.plan(model_id, taken, _sent_noise_mm(cell, noise_mm), 1.0, 10.0)
        taken.append(_sample_at(cell, robot, plan["next"]["joints_rad"], noise_mm, target_still=bool(taken)))
        saved()
    answer = client.check(calibration_id, taken, _sent_noise_mm(cell, noise_mm))
    return answer | {"check_moves": samples, "samples": list(taken)}


def _sent_noise_mm(cell: DriveCell, noise_mm: float) -> float | None:
    """What the service is told of the noise: nothing for a camera whose sightings carry their
    covariances, else the point camera's noise per axis (a floor keeps a noiseless one valid)."""
    return None if isinstance(cell.camera, SightingCamera) else max(noise_mm, _MIN_NOISE_MM)


def _sample_at(cell: DriveCell, robot: Robot, joints_rad: Any, noise_mm: float, target_still: bool) -> Sample:
    """One long movej, then the tip's sighting there with its covariance (a marker camera told the
    tool's orientation there, and whether the target has stayed put since the last sample)."""
    robot.movej(np.asarray(joints_rad, float), long_move=True)
    q_rad = np.asarray(robot.joints_rad(), float)
    if isinstance(cell.camera, SightingCamera):
        tip = cell.camera.sight(
            tool_rotation_base=cell.tool_rotation_base(q_rad), target_still=target_still
        ).tip
        return Sample(tip.p_cam_m, q_rad, tip.cov_cam_m2 * 1e6)
    _, tip_cam_m = cell.camera.see()
    return Sample(np.asarray(tip_cam_m, float), q_rad, np.eye(3) * max(noise_mm, _MIN_NOISE_MM) ** 2)
