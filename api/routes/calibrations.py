"""``/calibrations``: ``T_base_cam`` fitted from samples a client collected on its own robot,
stored, listed, and exported for ROS (easy_handeye2's file, static_transform_publisher's arguments)."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from sqlalchemy.orm import Session
from starlette.convertors import StringConvertor, register_url_convertor

from api.bounded import bounded
from api.deps import ApiKeyDep, ReadSessionDep, SessionDep, SettingsDep
from api.driver_frames import CAMERA_ROOT_FRAME, ROOT_TO_OPTICAL, driver_transform
from api.errors import check_count, field_error, invalid, quoted
from api.responses import INVALID, NOT_FOUND, TOO_LARGE, UNAUTHORIZED, UNREADABLE, Responses
from api.schemas.calibration_plan import (
    CalibrationCheckIn,
    CalibrationCheckOut,
    CalibrationPlanIn,
    CalibrationPlanOut,
)
from api.schemas.calibrations import (
    CalibrationFormat,
    CalibrationFromSamplesIn,
    CalibrationRecordList,
    CalibrationRecordOut,
)
from api.schemas.common import MAX_OFFSET
from api.schemas.models import ModelOut
from services.calibration import export
from services.calibration.arm_allowance import ArmUncertainty, allow_for_arm
from services.calibration.check import check_samples
from services.calibration.fit import (
    ARM_SIGMA_MM,
    BOOTSTRAP_RESAMPLES,
    MIN_BOOTSTRAP_INLIERS,
    DegeneratePoints,
)
from services.calibration.plan import PlanError, SigmaGoal, plan_from_samples
from services.calibration.samples import fit_samples
from services.registry.client_calibrations import (
    create_calibration,
    get_calibration,
    kinematics_of,
    list_calibrations,
)
from services.registry.tables import Calibration
from services.registry.trained_models import get_model, model_spec
from services.robot.arms import Arm
from services.serving.arm_choice import ArmRefused, request_arm
from services.settings import Settings
from services.spec import ArmKinematics

router = APIRouter(prefix="/calibrations", tags=["calibrations"], responses=INVALID)

# Paths under /calibrations/ that are operations, not calibration ids.
_OPERATIONS = ("plan",)


class CalibrationIdConvertor(StringConvertor):
    """A path segment that may be a calibration id: any but an operation's name. Starlette matches
    routes on the path alone, so ``/{calibration_id}`` also matched ``/calibrations/plan``: GET
    there was a 404 "no calibration with id 'plan'" and OPTIONS said GET was allowed. Any other
    segment still reaches the route, whose 404 names the id."""

    regex = "(?!(?:" + "|".join(_OPERATIONS) + ")(?:/|$))[^/]+"


register_url_convertor("calibration_id", CalibrationIdConvertor())
# The schema says the same, so no client (nor fuzzer) takes "plan" for an id.
_CALIBRATION_ID = Path(
    description="a calibration id from GET /calibrations",
    json_schema_extra={"pattern": "^(?!(?:" + "|".join(_OPERATIONS) + ")$)[^/]+$"},
)

_FIT = (
    "Each sample is one settled pose: the needle tip as the client's camera saw it (camera frame, "
    "OpenCV axes) and the controller's joints. The service computes the tip in the base frame from "
    "the joints (the arm's kinematics: `kinematics` when sent, else the model's, else the published "
    "DH parameters of `robot`; and `tool_offset_m`), fits `T_base_cam` to the "
    "pairs with outlier rejection (least median of squares, then refits on the inliers; "
    "`inlier_mask` says which were kept), and gives its uncertainty **by bootstrap**: the inlier "
    f"samples are resampled with replacement {BOOTSTRAP_RESAMPLES} times (fixed seed: the same samples "
    "give the same answer), each resample is fitted as the samples were, and `rotation_sigma_deg` / "
    "`translation_sigma_mm` are the RMS over resamples of the rotation angle and of the camera-position "
    "distance between the resample's fit and the full fit (3-D totals, not per axis; null below "
    f"{MIN_BOOTSTRAP_INLIERS} inliers).\n\n"
    "**With `tip_cov_cam_mm2` on every sample** (the covariance of its sighting; on some samples "
    "only: 422), the fit weighs each sample by its noise: it minimises sum r_i^T W_i r_i, r_i the "
    "sample's residual in the base frame and W_i = (R Sigma_i R^T + sigma_arm^2 I)^-1, sigma_arm = "
    f"{ARM_SIGMA_MM:g} mm an allowance for the joints and the arm's repeatability, by Gauss-Newton "
    "from the robust Kabsch fit; outliers are judged by the residual in each sample's own noise "
    "(Mahalanobis, the 99.9 % chi-square quantile with 3 degrees of freedom), and the bootstrap refits "
    "every resample the same way. A camera whose depth is much noisier than its image (one camera "
    "and markers) then calibrates several times closer to the truth than Kabsch, which weighs every "
    "direction alike. `rotation_sigma_model_deg` / `translation_sigma_model_mm` are the weighted "
    "fit's own sigmas, from its normal matrix: as right as the covariances sent. "
    "There is no ground truth: the camera is the client's.\n\n"
    "**Without the arm's kinematics** the tips come from the nominal DH, which no real UR matches: "
    "every sample carries the same joint-dependent error, the residuals do not show it and neither "
    "does the bootstrap. The reported sigmas then add, in quadrature, the spread of the fits of the "
    "same samples on 64 arms drawn within HANDEYE_ARM_LENGTH_UNCERTAINTY_MM (each a and d, default "
    "2) and HANDEYE_ARM_ZERO_UNCERTAINTY_DEG (each joint zero, default 0.05): "
    "`kinematic_rotation_sigma_deg` / `kinematic_translation_sigma_mm` (0 with kinematics; "
    'docs/robot.md, "Any UR arm")'
)
_XYZ = {"type": "object", "required": ["x", "y", "z"], "properties": {k: {"type": "number"} for k in "xyz"}}
_EASY_HANDEYE_SCHEMA = {
    "type": "object",
    "description": "easy_handeye2's calibration file: its parameters and the transform (eye on base: "
    "robot_base_frame to tracking_base_frame)",
    "required": ["parameters", "transform"],
    "properties": {
        "parameters": {
            "type": "object",
            "required": ["calibration_type", "robot_base_frame", "tracking_base_frame"],
        },
        "transform": {
            "type": "object",
            "required": ["translation", "rotation"],
            "properties": {
                "translation": _XYZ,
                "rotation": {
                    "type": "object",
                    "required": ["x", "y", "z", "w"],
                    "properties": {k: {"type": "number"} for k in "xyzw"},
                },
            },
        },
    },
}
_FORMATS: Responses = {
    200: {
        "description": "the record (format=json), easy_handeye2's calibration file (format=easy_handeye) "
        "or the arguments of `ros2 run tf2_ros static_transform_publisher` (format=ros2)",
        "content": {
            # The YAML file is an object (clients and schemathesis read it as one), the arguments text.
            "application/yaml": {"schema": _EASY_HANDEYE_SCHEMA},
            "text/plain": {"schema": {"type": "string"}},
        },
    }
}
_FRAMES = export.DEFAULT_FRAMES
_FORMAT = Query(
    description="json: the record; easy_handeye: the YAML easy_handeye2 saves (eye_on_base); "
    "ros2: the arguments of ros2 run tf2_ros static_transform_publisher"
)


def _named(description: str, pattern: str) -> Any:
    """A query parameter checked by ``_check_names``: the OpenAPI states its rule, the check's
    own messages say what is wrong (FastAPI's pattern error would only repeat the regex)."""
    return Query(
        description=description,
        json_schema_extra={"pattern": f"^(?:{pattern})$", "maxLength": export.MAX_NAME_LENGTH},
    )


def _frame(description: str) -> Any:
    return _named(f"{description}; a ROS frame name (e.g. ur/base)", export.FRAME_PATTERN)


_NAME = _named(
    "easy_handeye2's calibration name (its file is <name>.calib); default handeye_rl_<id>",
    export.NAME_PATTERN,
)


def _find(session, calibration_id: str, with_samples: bool = False) -> Calibration:
    calibration = get_calibration(session, calibration_id, with_samples)
    if calibration is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"no calibration with id {quoted(calibration_id)} (GET /calibrations lists them)",
        )
    return calibration


def _check_names(name: str | None, **frames: str) -> None:
    """422 naming every frame query parameter that is not a ROS frame name, and a bad ``name``."""
    problems = [(param, export.frame_name_problem(value)) for param, value in frames.items()]
    if name is not None:
        problems.append(("name", export.calibration_name_problem(name)))
    errors = [field_error(("query", param), msg) for param, msg in problems if msg]
    if errors:
        raise RequestValidationError(errors)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=CalibrationRecordOut,
    dependencies=[ApiKeyDep],
    responses={**UNAUTHORIZED, **UNREADABLE, **TOO_LARGE},
    summary="Fit and store T_base_cam from samples of the client's robot and camera",
    description=_FIT,
    operation_id="createCalibration",
)
async def create(
    body: CalibrationFromSamplesIn,
    request: Request,
    response: Response,
    session: SessionDep,
    settings: SettingsDep,
) -> CalibrationRecordOut:
    """The OpenAPI description is ``_FIT``: how the samples become ``T_base_cam`` and its sigmas."""
    return await bounded(request, settings, _fit_and_store, body, response, session, settings)


def _fit_and_store(
    body: CalibrationFromSamplesIn, response: Response, session: Session, settings: Settings
) -> CalibrationRecordOut:
    check_count(
        "samples",
        body.samples,
        settings.calibration_max_samples,
        "samples a calibration",
        "HANDEYE_CALIBRATION_MAX_SAMPLES",
    )
    model = None if body.model_id is None else get_model(session, body.model_id)
    if body.model_id is not None and model is None:
        raise invalid(
            ("body", "model_id"),
            f"no model with id {body.model_id!r} is registered (GET /models lists them); "
            "leave model_id out to store the calibration on its own",
            "not_found",
        )
    arm, kinematics = _arm(None if model is None else model_spec(model), body.robot, body.kinematics)
    samples = [s.model_dump(mode="json") for s in body.samples]
    weighted = body.samples[0].tip_cov_cam_mm2 is not None  # the body's validator: all or none
    tip_cam_m = np.array([s["tip_cam_m"] for s in samples])
    joints_rad = np.array([s["joints_rad"] for s in samples])
    tool_offset_m = np.asarray(body.tool_offset_m, float)
    try:
        fit = fit_samples(
            tip_cam_m,
            joints_rad,
            tool_offset_m,
            tip_cov_cam_mm2=np.array([s["tip_cov_cam_mm2"] for s in samples]) if weighted else None,
            arm=arm,
        )
    except DegeneratePoints as exc:
        raise invalid(("body", "samples"), str(exc), "degenerate") from exc
    fit = allow_for_arm(fit, arm, joints_rad, tool_offset_m, tip_cam_m, arm_uncertainty(settings))
    calibration = create_calibration(session, fit, samples, body.tool_offset_m, body.model_id, kinematics)
    session.commit()
    response.headers["Location"] = f"/calibrations/{calibration.id}"
    return CalibrationRecordOut.from_row(calibration)


def arm_uncertainty(settings: Settings) -> ArmUncertainty:
    return ArmUncertainty(settings.arm_length_uncertainty_mm, settings.arm_zero_uncertainty_deg)


def _arm(trained, robot: str | None, kinematics: ArmKinematics | None) -> tuple[Arm, dict | None]:
    """The request's arm (services/serving/arm_choice.py) and the kinematics to record with it."""
    try:
        arm = request_arm(trained, robot, kinematics)
    except ArmRefused as exc:
        raise invalid(("body", exc.field), str(exc), "refused") from exc
    used = kinematics if kinematics is not None else None if trained is None else trained.kinematics
    return arm, None if used is None else used.model_dump(mode="json")


_PLAN = (
    "Where the arm should go next so that `T_base_cam` is known to `goal` in the fewest moves; "
    "stateless: send every sample so far (none at first), move to `next.joints_rad`, sight the tip, "
    "append the sample and ask again, until `goal_met`; then POST the samples to /calibrations. "
    "The first 4 poses spread over the box (the camera is unknown: each the grid point farthest "
    "from the tips so far); from then on, the grid point whose sample leaves the smallest "
    "max(rotation sigma / goal, translation sigma / goal), the sigmas from the weighted fit's normal "
    "matrix (as POST /calibrations' `*_sigma_model_*`: as right as the noise sent). The poses stay "
    "in the box: the model's trained box, which its camera placements were trained to see, or "
    "`box_base_m`, a box the client vouches its camera sees. Needle vertical, joints on the branch "
    'of `home_joints_rad`; each answer is one long movej (docs/robot.md, "Calibration in 30 moves").'
)


@router.post(
    "/plan",
    response_model=CalibrationPlanOut,
    dependencies=[ApiKeyDep],
    responses={**UNAUTHORIZED, **UNREADABLE, **TOO_LARGE, **NOT_FOUND},
    summary="The next pose of a planned calibration, and whether its sigma goal is met",
    description=_PLAN,
    operation_id="planCalibration",
)
async def plan(
    body: CalibrationPlanIn, request: Request, session: ReadSessionDep, settings: SettingsDep
) -> CalibrationPlanOut:
    return await bounded(request, settings, _plan, body, session, settings)


def _plan(body: CalibrationPlanIn, session: Session, settings: Settings) -> CalibrationPlanOut:
    check_count(
        "samples",
        body.samples,
        settings.calibration_max_samples,
        "samples a calibration",
        "HANDEYE_CALIBRATION_MAX_SAMPLES",
    )
    box, home = body.box_base_m, body.home_joints_rad
    trained = None
    if body.model_id is not None:
        model = get_model(session, body.model_id)
        if model is None:
            missing = f"no model with id {body.model_id!r} is registered (GET /models lists them)"
            raise invalid(("body", "model_id"), missing, "not_found")
        out = ModelOut.from_row(model)
        trained = model_spec(model)
        lo, hi = (box.lo, box.hi) if box is not None else (out.target_box_base_m.lo, out.target_box_base_m.hi)
        home = home if home is not None else out.home_joints_rad
    else:
        assert box is not None
        lo, hi = box.lo, box.hi
    arm, _ = _arm(trained, body.robot, body.kinematics)
    weighted = bool(body.samples) and body.samples[0].tip_cov_cam_mm2 is not None
    try:
        step, candidates = plan_from_samples(
            np.array([s.tip_cam_m for s in body.samples], float).reshape(-1, 3),
            np.array([s.joints_rad for s in body.samples], float).reshape(-1, 6),
            np.array([s.tip_cov_cam_mm2 for s in body.samples], float) if weighted else None,
            body.camera_noise_mm,
            np.asarray(lo, float),
            np.asarray(hi, float),
            np.asarray(home, float),
            np.asarray(body.tool_offset_m, float),
            SigmaGoal(body.goal.rotation_sigma_deg, body.goal.translation_sigma_mm),
            arm,
            np.array(body.unseen_joints_rad, float).reshape(-1, 6),
        )
    except PlanError as exc:
        field = "box_base_m" if body.box_base_m is not None else "model_id"
        raise invalid(("body", field), str(exc)) from exc
    return CalibrationPlanOut.from_step(step, {"lo": list(lo), "hi": list(hi)}, candidates)


def _stored_arm(calibration: Calibration, kinematics: ArmKinematics | None) -> Arm:
    """The arm a stored calibration was fitted on, or the same arm with the request's kinematics."""
    arm, _ = _arm(None, calibration.robot, kinematics or kinematics_of(calibration))
    return arm


@router.get("", response_model=CalibrationRecordList, operation_id="listCalibrations")
def list_all(
    session: ReadSessionDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
    model_id: Annotated[
        str | None, Query(max_length=64, description="only this model's calibrations")
    ] = None,
) -> CalibrationRecordList:
    """Stored calibrations, newest first, without their samples (GET one for those)."""
    rows, total = list_calibrations(session, limit, offset, model_id)
    items = [CalibrationRecordOut.from_row(c, with_samples=False) for c in rows]
    return CalibrationRecordList(items=items, total=total, limit=limit, offset=offset)


@router.get(
    "/{calibration_id:calibration_id}",
    response_model=CalibrationRecordOut,
    responses={**NOT_FOUND, **_FORMATS},
    operation_id="getCalibration",
)
def get_one(
    calibration_id: Annotated[str, _CALIBRATION_ID],
    session: ReadSessionDep,
    format: Annotated[CalibrationFormat, _FORMAT] = "json",
    robot_base_frame: Annotated[
        str, _frame("the UR controller's base frame (ur_description calls it base)")
    ] = _FRAMES["robot_base_frame"],
    robot_effector_frame: Annotated[str, _frame("the flange frame")] = _FRAMES["robot_effector_frame"],
    tracking_base_frame: Annotated[str, _frame("the camera (optical) frame")] = _FRAMES[
        "tracking_base_frame"
    ],
    tracking_marker_frame: Annotated[str, _frame("what the camera tracked")] = _FRAMES[
        "tracking_marker_frame"
    ],
    name: Annotated[str | None, _NAME] = None,
    camera_root_frame: Annotated[str | None, _frame(CAMERA_ROOT_FRAME)] = None,
    root_to_optical: Annotated[str | None, ROOT_TO_OPTICAL] = None,
) -> CalibrationRecordOut | Response:
    """One calibration with its samples; ``format`` exports it for ROS. Both exports publish
    ``robot_base_frame`` -> ``tracking_base_frame``: the camera's pose in the base frame
    (``T_base_cam``); or, with ``camera_root_frame`` and ``root_to_optical``, ``robot_base_frame``
    -> ``camera_root_frame`` (a camera driver that publishes its own frames). Use: ``ros2 run
    tf2_ros static_transform_publisher $(curl -s '.../calibrations/{id}?format=ros2')``, or save
    the easy_handeye YAML as ``~/.ros2/easy_handeye2/calibrations/<name>.calib`` and ``ros2 launch
    easy_handeye2 publish.launch.py name:=<name>``."""
    roots = {"camera_root_frame": camera_root_frame} if camera_root_frame is not None else {}
    _check_names(
        name,
        robot_base_frame=robot_base_frame,
        robot_effector_frame=robot_effector_frame,
        tracking_base_frame=tracking_base_frame,
        tracking_marker_frame=tracking_marker_frame,
        **roots,
    )
    driver = driver_transform(camera_root_frame, root_to_optical, tracking_base_frame)
    calibration = _find(session, calibration_id, with_samples=format == "json")
    name = name if name is not None else f"handeye_rl_{calibration.id}"
    if format == "json":
        return CalibrationRecordOut.from_row(calibration)
    text = export.calibration_export(
        format,
        {key: getattr(calibration, key) for key in export.RECORD_KEYS},
        name=name,
        robot_base_frame=robot_base_frame,
        robot_effector_frame=robot_effector_frame,
        tracking_base_frame=tracking_base_frame,
        tracking_marker_frame=tracking_marker_frame,
        driver=driver,
    )
    if format == "ros2":
        return Response(text, media_type="text/plain")
    return Response(
        text,
        media_type="application/yaml",
        headers={"Content-Disposition": f'attachment; filename="{name}.calib"'},
    )


@router.post(
    "/{calibration_id:calibration_id}/check",
    response_model=CalibrationCheckOut,
    dependencies=[ApiKeyDep],
    responses={**UNAUTHORIZED, **UNREADABLE, **TOO_LARGE, **NOT_FOUND},
    summary="Has the camera moved? New samples against a stored calibration",
    operation_id="checkCalibration",
)
async def check(
    calibration_id: Annotated[str, _CALIBRATION_ID],
    body: CalibrationCheckIn,
    request: Request,
    session: ReadSessionDep,
    settings: SettingsDep,
) -> CalibrationCheckOut:
    """Each new sample's residual through the stored `T_base_cam`, in its noise (the sighting's,
    the arm's and the stored fit's own, common to all of them): their chi-square against its
    quantile at `1 - false_alarm`. An unmoved camera is called moved in `false_alarm` of the
    checks (6 of 1,000 at the default 1 % and 0.5 mm of noise, `benchmarks/bench_calibrate.py`); a
    camera turned 1 degree or shifted 5 mm is found from one sample (BENCHMARKS.md). With 3 or more
    samples the answer says how far it moved, from their own fit."""
    return await bounded(request, settings, _check, calibration_id, body, session, settings)


def _check(
    calibration_id: str, body: CalibrationCheckIn, session: Session, settings: Settings
) -> CalibrationCheckOut:
    check_count("samples", body.samples, settings.calibration_max_samples, "samples a check",
                "HANDEYE_CALIBRATION_MAX_SAMPLES")  # fmt: skip
    calibration = _find(session, calibration_id, with_samples=True)
    stored = [s for s, kept in zip(calibration.samples, calibration.inlier_mask, strict=True) if kept]
    weighted = all("tip_cov_cam_mm2" in s for s in stored)
    new_weighted = body.samples[0].tip_cov_cam_mm2 is not None  # the body's validator: all or none
    result = check_samples(
        np.asarray(calibration.T_base_cam, float),
        np.array([s["tip_cam_m"] for s in stored], float),
        np.array([s["tip_cov_cam_mm2"] for s in stored], float) if weighted else None,
        calibration.residual_rms_mm,
        np.asarray(calibration.tool_offset_m, float),
        np.array([s.tip_cam_m for s in body.samples], float),
        np.array([s.joints_rad for s in body.samples], float),
        np.array([s.tip_cov_cam_mm2 for s in body.samples], float) if new_weighted else None,
        body.camera_noise_mm,
        body.false_alarm,
        _stored_arm(calibration, body.kinematics),
    )
    return CalibrationCheckOut(calibration_id=calibration.id, **vars(result))
