"""The touch test of ``handeye drive``: new camera-seen targets moved to in one ``movej`` each
through a stored calibration, scored by the cell's truth (a simulation) and by what the camera
sees after the move."""

from __future__ import annotations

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
) -> dict[str, Any]:
    """New targets, each seen by the camera from home, mapped through the stored calibration by
    ``/predict?mode=transform`` and moved to in one movej; the error is the cell's truth, and the
    seen distance after the move what the camera says of it. A target the service refuses (422 on
    ``target``: outside the box or out of reach through this calibration) counts as unreachable;
    one the camera cannot see is skipped and counted."""
    drawn = geometry.draw_targets(touches, [seed, 2]) if cell.simulated else [None] * touches
    errors_mm: list[float] = []
    seen_mm: list[float] = []
    unreachable = unseen = 0
    for i, target_base_m in enumerate(drawn):
        cell.place(f"touch target {i + 1} of {touches}", target_base_m)
        robot.movej(geometry.home_joints_rad, long_move=True)
        try:
            target_cam_m, _ = cell.camera.see()
        except NotSeen:
            unseen += 1
            continue
        goal_rad = transform_goal(client, model_id, target_cam_m, calibration_id)
        if goal_rad is None:  # a refused target is a miss of the calibration
            unreachable += 1
            continue
        robot.movej(goal_rad, long_move=True)
        truth = cell.truth()
        if truth is not None:
            errors_mm.append(float(np.linalg.norm(truth[1] - truth[0]) * 1e3))
        try:
            after_target_m, after_tip_m = cell.camera.see()
            seen_mm.append(float(np.linalg.norm(after_target_m - after_tip_m) * 1e3))
        except NotSeen:  # the tool on the target may hide it: the truth (if any) still scores the touch
            pass
    errors = np.array(errors_mm)
    return {
        "touches": touches,
        "touches_unreachable": unreachable,
        "touches_unseen": unseen,
        "touch_median_error_mm": float(np.median(errors)) if len(errors) else None,
        "touch_p95_error_mm": float(np.percentile(errors, 95)) if len(errors) else None,
        "touch_max_error_mm": float(errors.max()) if len(errors) else None,
        "touch_seen_median_mm": float(np.median(seen_mm)) if seen_mm else None,
    }
