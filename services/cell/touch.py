"""The touch test of ``handeye drive``: new camera-seen targets moved to in one ``movej`` each
through a stored calibration, scored by the cell's truth (a simulation) and by what the camera
sees after the move."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from services.cell.cells import DriveCell
from services.cell.client import HandEyeClient
from services.cell.model_geometry import ModelGeometry
from services.cell.protocol import NotSeen, Robot
from services.cell.reach import transform_goal


def touch_test(
    client: HandEyeClient,
    model_id: str,
    cell: DriveCell,
    robot: Robot,
    geometry: ModelGeometry,
    calibration_id: str,
    touches: int,
    seed: int,
    done: list[dict[str, Any]] | None = None,
    saved: Callable[[], None] = lambda: None,
) -> dict[str, Any]:
    """New targets, each seen by the camera from home, mapped through the stored calibration by
    ``/predict?mode=transform`` and moved to in one movej; the error is the cell's truth, and the
    seen distance after the move what the camera says of it. A target the service refuses (422 on
    ``target``: outside the box or out of reach through this calibration) counts as unreachable;
    one the camera cannot see is skipped and counted. ``done``: the first touches' outcomes (a
    session's before an interruption), to which each new one is added (``saved`` called after
    each)."""
    drawn = geometry.draw_targets(touches, [seed, 2]) if cell.simulated else [None] * touches
    done = done if done is not None else []
    for i, target_base_m in enumerate(drawn):
        if i < len(done):
            continue
        cell.place(f"touch target {i + 1} of {touches}", target_base_m)
        done.append(_touch(client, model_id, calibration_id, cell, robot, geometry.home_joints_rad))
        saved()
    errors = np.array([t["error_mm"] for t in done if t["error_mm"] is not None])
    seen_mm = [t["seen_mm"] for t in done if t["seen_mm"] is not None]
    return {
        "touches": touches,
        "touches_unreachable": sum(t["unreachable"] for t in done),
        "touches_unseen": sum(t["unseen"] for t in done),
        "touch_median_error_mm": float(np.median(errors)) if len(errors) else None,
        "touch_p95_error_mm": float(np.percentile(errors, 95)) if len(errors) else None,
        "touch_max_error_mm": float(errors.max()) if len(errors) else None,
        "touch_seen_median_mm": float(np.median(seen_mm)) if seen_mm else None,
    }


def _touch(
    client: HandEyeClient,
    model_id: str,
    calibration_id: str,
    cell: DriveCell,
    robot: Robot,
    home_joints_rad: Any,
) -> dict[str, Any]:
    """One touch of the target placed now: ``unseen`` (from home), ``unreachable`` (refused through
    the calibration), else the true error (a simulation) and the seen distance after the move."""
    outcome: dict[str, Any] = {"unseen": False, "unreachable": False, "error_mm": None, "seen_mm": None}
    robot.movej(home_joints_rad, long_move=True)
    try:
        target_cam_m, _ = cell.camera.see()
    except NotSeen:
        return outcome | {"unseen": True}
    goal_rad = transform_goal(client, model_id, target_cam_m, calibration_id)
    if goal_rad is None:  # a refused target is a miss of the calibration
        return outcome | {"unreachable": True}
    robot.movej(goal_rad, long_move=True)
    truth = cell.truth()
    if truth is not None:
        outcome["error_mm"] = float(np.linalg.norm(truth[1] - truth[0]) * 1e3)
    try:
        after_target_m, after_tip_m = cell.camera.see()
        outcome["seen_mm"] = float(np.linalg.norm(after_target_m - after_tip_m) * 1e3)
    except NotSeen:  # the tool on the target may hide it: the truth (if any) still scores the touch
        pass
    return outcome
