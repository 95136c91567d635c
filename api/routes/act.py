"""``POST /models/{id}/act``: one closed-loop step for a robot outside the service.

Stateless: the answer depends only on the request and the model, and nothing is written, so it
follows ``/predict``'s key rule. The client carries ``prev_action`` from one answer to the next.
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, HTTPException, status

from api.deps import ModelsDep
from api.errors import invalid
from api.responses import CORRUPT, INVALID, NOT_FOUND, TOO_LARGE, UNREADABLE, conflict
from api.schemas.act import ActIn, ActOut
from services.serving import closed_loop
from services.serving.arm_choice import ArmRefused, request_arm

router = APIRouter(prefix="/models", tags=["robot"])


@router.post(
    "/{model_id}/act",
    response_model=ActOut,
    responses={
        **NOT_FOUND,
        **INVALID,
        **CORRUPT,
        **UNREADABLE,
        **TOO_LARGE,
        **conflict(
            "the model's job is still training, its spec is from another version, or its "
            "action shaping is static (goals with fresh noise every step)"
        ),
    },
)
def act(model_id: str, body: ActIn, models: ModelsDep) -> ActOut:
    """The next joint goals for what the robot's camera and controller measured now.

    An episode: move the arm to the model's ``home_joints_rad``, then repeat: look (target and
    needle tip in the camera frame), read the joints, post them here with the previous answer's
    ``action``; stop when ``done``, else movej to ``joint_goals_rad`` and wait until the arm
    settles. At most the model's ``spec.max_steps`` steps an episode (docs/robot.md)."""
    loaded = models.served(models.find(model_id))  # not a dependency: a bad body's 422 comes first
    try:
        arm = request_arm(loaded.spec, body.robot, body.kinematics)
    except ArmRefused as exc:
        raise invalid(("body", exc.field), str(exc), "refused") from exc
    seen = closed_loop.Measurement(
        target_cam_m=np.array(body.target_cam_m),
        tip_cam_m=np.array(body.tip_cam_m),
        joints_rad=np.array(body.joints_rad),
        prev_action=None if body.prev_action is None else np.array(body.prev_action),
        tool_offset_m=None if body.tool_offset_m is None else np.array(body.tool_offset_m),
        camera_noise_mm=body.camera_noise_mm,
        target_cov_cam_mm2=None if body.target_cov_cam_mm2 is None else np.array(body.target_cov_cam_mm2),
        tip_cov_cam_mm2=None if body.tip_cov_cam_mm2 is None else np.array(body.tip_cov_cam_mm2),
        arm=arm,
    )
    try:
        move = closed_loop.next_move(loaded, seen)
    except closed_loop.StepRefused as exc:
        raise invalid(("body", exc.field), str(exc), "refused") from exc
    except closed_loop.ModelCannotStep as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    return ActOut(model_id=model_id, **move)
