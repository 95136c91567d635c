"""The geometry a client needs to do its own kinematics for a model: the arm's DH parameters and
joint limits, the needle's tool offset, where the base stands, and the model's camera, target box
and home joints.

The registry stores this record with every model (``GET /models/{id}`` serves it), so a client
never has to know this package's constants; it is plain JSON (lists, no numpy) for that reason.
The model's own parts come in already resolved, so the robot package stays below the task and
the job spec: ``services.task.env.model_geometry(spec)`` resolves them from a spec.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from services.robot import kinematics, workspace
from services.robot.arms import Arm


def geometry_record(
    *,
    arm: Arm,
    dimension: int,
    camera_position_m: Sequence[float],
    camera_quaternion_wxyz: Sequence[float],
    target_box_m: tuple[np.ndarray, np.ndarray],
    home_joints_rad: np.ndarray,
) -> dict[str, Any]:
    """The record for a model of ``arm`` on the paper's ``dimension``-D placement, whose camera
    stands at this pose in the base frame, whose targets lie in the box ``target_box_m`` = (lo, hi)
    (base frame) and whose episodes start at ``home_joints_rad``. ``dh`` is the arm's nominal table;
    ``kinematics`` says whether a calibrated chain was given with the model."""
    box_lo_m, box_hi_m = target_box_m
    base_position_world_m, base_quaternion_world = workspace.base_pose_world(dimension, arm)
    return {
        "robot": arm.name,
        "kinematics": arm.calibration.source if arm.calibration is not None else "nominal DH",
        "camera_pose_base": {
            "position_m": list(camera_position_m),
            "quaternion_wxyz": list(camera_quaternion_wxyz),
        },
        "target_box_base_m": {"lo": box_lo_m.tolist(), "hi": box_hi_m.tolist()},
        "tool_offset_m": kinematics.TOOL_OFFSET_M.tolist(),
        "base_pose_world": {
            "position_m": base_position_world_m.tolist(),
            "quaternion_wxyz": base_quaternion_world.tolist(),
        },
        "dh": arm.dh_record(),
        "joint_limits_rad": list(arm.q_limit_rad),
        "home_joints_rad": home_joints_rad.tolist(),
    }
