"""``handeye drive --mode reach``: each target through the calibration first, the closed loop
only where that misses.

Per target: one sighting where the arm stands, ``/predict?mode=transform`` through the calibration
(the target in the base frame, IK from home), one long movej there, and an episode of ``/act``
from that pose: its first call is the verifying sighting (``done`` there: one move for the
target), and only if it is not done does the policy take over. Every step of it sends the
calibration, so ``/act`` judges the tip by the camera and by the arm's joints through the
calibration: near the calibration's samples the joints know the tip far better than the camera's
depth does, and ``done`` then waits on the target's sighting alone. A target the calibration puts
out of the box or out of reach is driven by the closed loop from home, as in ``--mode episodes``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TextIO

import numpy as np

from services.cell.cells import DriveCell
from services.cell.client import HandEyeClient, ServiceError
from services.cell.drive_report import episode_row, episode_summary, target_line
from services.cell.episode import Episode, SightingRecorder, run_episode
from services.cell.model_geometry import ModelGeometry
from services.cell.protocol import NotSeen, Robot, SightingCamera
from services.robot import kinematics


def reach_session(
    client: HandEyeClient,
    model_id: str,
    calibration_id: str,
    cell: DriveCell,
    robot: Robot,
    geometry: ModelGeometry,
    targets: int,
    seed: int,
    noise_mm: float,
    out: TextIO,
    progress: bool,
    recorder: SightingRecorder | None = None,
    done: list[tuple[Episode, dict[str, Any]]] | None = None,
    saved: Callable[[], None] = lambda: None,
) -> dict[str, Any]:
    """``targets`` targets (drawn from ``seed`` on a simulated cell) reached through the
    calibration: the report's episode keys, ``reach_moves_per_target`` and the rows. ``recorder``
    gets each episode's sightings with ``/act``'s answers (``handeye drive --record``); ``done``
    and ``saved`` as :func:`reach_targets`'."""
    drawn = list(geometry.draw_targets(targets, [seed, 1])) if cell.simulated else [None] * targets
    episodes, rows = reach_targets(
        client, model_id, calibration_id, cell, robot, geometry.home_joints_rad, geometry.max_steps,
        geometry.tolerance_m, drawn, noise_mm, out, progress, recorder, done, saved,
    )  # fmt: skip
    return episode_summary(episodes, rows) | {
        "reach_moves_per_target": float(np.mean([r["steps"] for r in rows])),
        "through_calibration": int(sum(r["transform_moves"] for r in rows)),
        "episodes": rows,
    }


def reach_targets(
    client: HandEyeClient,
    model_id: str,
    calibration_id: str,
    cell: DriveCell,
    robot: Robot,
    home_joints_rad: np.ndarray,
    max_steps: int,
    tolerance_m: float,
    targets_base_m: Sequence[Any],
    noise_mm: float,
    out: TextIO,
    progress: bool = True,
    recorder: SightingRecorder | None = None,
    done: list[tuple[Episode, dict[str, Any]]] | None = None,
    saved: Callable[[], None] = lambda: None,
) -> tuple[list[Episode], list[dict[str, Any]]]:
    """The targets reached through ``calibration_id`` (module docstring). Each row's ``steps`` is
    every move the target cost, the transform's included; ``transform_moves`` says whether it
    went through the calibration (1) or from home (0). ``done``: the first targets' episodes and
    rows, already reached (a session's before an interruption), to which each new one is added
    (``saved`` called after each)."""
    camera_noise_mm = None if isinstance(cell.camera, SightingCamera) else noise_mm
    done = done if done is not None else []
    n = len(targets_base_m)
    for i, target_base_m in enumerate(targets_base_m):
        if i < len(done):
            continue
        cell.place(f"target {i + 1} of {n}", target_base_m)
        through = _through_calibration(client, model_id, calibration_id, cell, robot)
        episode = run_episode(
            client, model_id, robot, cell.camera, home_joints_rad, max_steps, kinematics.TOOL_OFFSET_M,
            camera_noise_mm, index=i, go_home=not through, tool_rotation=cell.tool_rotation_base,
            recorder=recorder,
            target_still=True,  # the target has not moved since the sighting the transform used
            calibration_id=calibration_id,  # the verifying step judges the tip by the joints too
        )  # fmt: skip
        episode.moves += int(through)
        row = episode_row(cell, tolerance_m, target_base_m, episode) | {"transform_moves": int(through)}
        done.append((episode, row))
        saved()
        if progress:
            print(target_line(i, n, row), file=out)
    return [e for e, _ in done], [r for _, r in done]


def _through_calibration(
    client: HandEyeClient, model_id: str, calibration_id: str, cell: DriveCell, robot: Robot
) -> bool:
    """Move to the calibration's goal for the target the camera sees now; False (no move) when the
    camera cannot see it from here or the service refuses the target."""
    try:
        target_cam_m, _ = cell.camera.see()
    except NotSeen:
        return False
    goal_rad = transform_goal(client, model_id, target_cam_m, calibration_id)
    if goal_rad is None:
        return False
    robot.movej(goal_rad, long_move=True)
    return True


def transform_goal(
    client: HandEyeClient, model_id: str, target_cam_m: np.ndarray, calibration_id: str
) -> np.ndarray | None:
    """The joint goals for a camera-seen target through the calibration, or None when the service
    refuses the target (outside the box or out of reach through it); any other 422 is a bad
    request, and raised."""
    try:
        answer = client.predict_transform(model_id, target_cam_m, calibration_id)
    except ServiceError as exc:
        if exc.status != 422 or {f for f, _ in exc.fields} != {"target"}:
            raise
        return None
    return np.asarray(answer["joint_goals_rad"], float)
