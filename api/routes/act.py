"""``POST /models/{id}/act``: one closed-loop step for a robot outside the service.

Stateless: the answer depends only on the request and the model, and nothing is written, so it
follows ``/predict``'s key rule. The client carries ``prev_action`` from one answer to the next.
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, HTTPException, status

from api.deps import ModelsDep
from api.errors import invalid, quoted
from api.responses import CORRUPT, INVALID, NOT_FOUND, TOO_LARGE, UNREADABLE, conflict
from api.schemas.act import ActIn, ActOut
from services.calibration.prior import CalibratedCamera
from services.calibration.samples import sample_covariances_m2, tips_base_m
from services.registry.client_calibrations import get_calibration, kinematics_of
from services.serving import closed_loop
from services.serving.arm_choice import ArmRefused, calibration_arm, request_arm
from services.serving.loaded_model import LoadedModel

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
    calibrated = (
        None if body.calibration_id is None else _calibrated(models.session, loaded, body.calibration_id)
    )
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
        calibration=calibrated,
    )
    try:
        move = closed_loop.next_move(loaded, seen)
    except closed_loop.StepRefused as exc:
        raise invalid(("body", exc.field), str(exc), "refused") from exc
    except closed_loop.ModelCannotStep as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    return ActOut(model_id=model_id, **move)


def _calibrated(session, loaded: LoadedModel, calibration_id: str) -> CalibratedCamera:
    """The stored calibration as a predictor of where the camera sees the tip (from its inlier
    samples, as ``POST /calibrations/{id}/check`` weighs them); 422 on ``calibration_id`` when it
    is unknown or of another arm than the model's."""
    calibration = get_calibration(session, calibration_id, with_samples=True)
    if calibration is None:
        raise invalid(
            ("body", "calibration_id"),
            f"no calibration with id {quoted(calibration_id)} is stored (GET /calibrations lists them)",
            "not_found",
        )
    try:
        stored_arm = calibration_arm(loaded.spec, calibration.robot, kinematics_of(calibration))
    except ArmRefused as exc:
        raise invalid(("body", "calibration_id"), f"calibration {calibration_id}: {exc}", "refused") from exc
    stored = [s for s, kept in zip(calibration.samples, calibration.inlier_mask, strict=True) if kept]
    weighted = all("tip_cov_cam_mm2" in s for s in stored)
    covariances_m2 = sample_covariances_m2(
        len(stored),
        np.array([s["tip_cov_cam_mm2"] for s in stored], float) if weighted else None,
        None if weighted else calibration.residual_rms_mm / np.sqrt(3),  # per axis, from the 3-D RMS
    )
    joints_rad = np.array([s["joints_rad"] for s in stored], float)
    return CalibratedCamera.from_samples(
        np.asarray(calibration.T_base_cam, float),
        np.array([s["tip_cam_m"] for s in stored], float),
        tips_base_m(joints_rad, np.asarray(calibration.tool_offset_m, float), stored_arm),
        covariances_m2,
        calibration.kinematic_rotation_sigma_deg,
        calibration.kinematic_translation_sigma_mm,
    )
