"""``/predict``: joint goals for camera-seen targets, from a registered policy run closed-loop
(``mode=policy``) or from the model's stored calibration (``mode=transform``)."""

from __future__ import annotations

import asyncio
import math
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response, status
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool

from api.deps import Models, Serving, ServingDep, SettingsDep
from api.errors import check_count, invalid, quoted, relocated
from api.responses import CORRUPT, INVALID, NOT_FOUND, TOO_LARGE, UNREADABLE, conflict
from api.schemas.common import MAX_SEEN_DISTANCE_M
from api.schemas.predict import (
    CALIBRATION_ID_DESCRIPTION,
    MODE_DESCRIPTION,
    SIM_DESCRIPTION,
    CameraPlacement,
    PredictBatchIn,
    PredictBatchOut,
    PredictMode,
    PredictOut,
    PredictSim,
)
from services.learning.episodes import EvaluatedEpisode
from services.registry.client_calibrations import T_base_cam_of, get_calibration, kinematics_of
from services.registry.model_calibration import CalibrationUnavailable, fitted_T_base_cam
from services.registry.tables import Calibration, Model
from services.robot.arms import Arm
from services.serving import predict as predictor
from services.serving.arm_choice import ArmRefused, calibration_arm
from services.serving.loaded_model import LoadedModel, TargetOutOfReach
from services.task.camera import CameraPose

router = APIRouter(prefix="/predict", tags=["predict"])
_ERRORS = {
    **NOT_FOUND,
    **conflict(
        "the model's job is still training, the model is from a version whose spec "
        "this one cannot read, or mode=transform and the model has no calibration"
    ),
    **INVALID,
    **CORRUPT,
}


# A number of a comma-separated query value: a JSON number, optionally with a leading "+" and spaces
# around it. The OpenAPI states this pattern and _csv reads exactly it (float() alone would also take
# "1_000", "nan" or Unicode digits, which no schema says).
_NUMBER = r"[ \t]*[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?[ \t]*"


def csv_pattern(n: int) -> str:
    """The pattern of ``n`` numbers separated by commas, as the OpenAPI states it."""
    return "^" + ",".join([_NUMBER] * n) + "$"


def _csv(name: str, raw: str, n: int, bound: float | None = None) -> tuple[float, ...]:
    """``raw``'s ``n`` comma-separated numbers, each finite (and within +-``bound``): or a 422 on
    ``name`` saying what it takes."""
    within = "" if bound is None else f", each within +-{bound:g} m"
    expected = f"expected {n} finite numbers separated by commas{within}"
    if not re.fullmatch(csv_pattern(n), raw):
        raise invalid(("query", name), f"{expected}, got {quoted(raw)}")
    values = tuple(float(p) for p in raw.split(","))
    if not all(math.isfinite(v) for v in values):  # the pattern admits 1e999, which is inf
        raise invalid(("query", name), f"{expected}; {quoted(raw)} has one beyond ±{sys.float_info.max:.4g}")
    if bound is not None and any(abs(v) > bound for v in values):
        largest = max(values, key=abs)
        raise invalid(("query", name), f"{expected}; {quoted(raw)} has {largest:.4g}")
    return values


def _csv_query(description: str, n: int, **query: Any) -> Any:
    """A query parameter of ``n`` comma-separated numbers, its pattern in the OpenAPI."""
    return Query(description=description, json_schema_extra={"pattern": csv_pattern(n)}, **query)


def _placement(position: str | None, quaternion: str | None) -> CameraPose | None:
    if position is None and quaternion is None:
        return None
    if position is None or quaternion is None:
        missing = "camera_position_m" if position is None else "camera_quaternion_wxyz"
        raise invalid(
            ("query", missing),
            "a camera placement needs both camera_position_m and camera_quaternion_wxyz",
            "missing",
        )
    try:
        camera = CameraPlacement(
            position_m=_csv("camera_position_m", position, 3),
            quaternion_wxyz=_csv("camera_quaternion_wxyz", quaternion, 4),
        )
    except ValidationError as exc:
        names = {"position_m": "camera_position_m", "quaternion_wxyz": "camera_quaternion_wxyz"}
        raise relocated(exc.errors(), lambda loc: ("query", names.get(str(loc[0]), str(loc[0])))) from exc
    return _pose(camera)


def _pose(camera: CameraPlacement | None) -> CameraPose | None:
    if camera is None:
        return None
    return CameraPose.from_quaternion(camera.position_m, camera.quaternion_wxyz)


def _client_calibration(session, calibration_id: str | None, mode: PredictMode, loc) -> Calibration | None:
    """The stored calibration ``calibration_id`` names (422 on it when unknown, or not for transform)."""
    if calibration_id is None:
        return None
    if mode != "transform":
        raise invalid(
            loc,
            "calibration_id is for mode=transform (the target mapped through that "
            "calibration); mode=policy runs the policy, which uses no calibration",
        )
    calibration = get_calibration(session, calibration_id)
    if calibration is None:
        raise invalid(
            loc,
            f"no calibration with id {calibration_id!r} is stored (GET /calibrations lists them)",
            "not_found",
        )
    return calibration


def _fitted_arm(loaded: LoadedModel, calibration: Calibration, loc) -> Arm:
    """The arm ``calibration`` was fitted on, which its joint goals are solved on: a 422 on
    calibration_id when that is another arm than the model's."""
    try:
        return calibration_arm(loaded.spec, calibration.robot, kinematics_of(calibration))
    except ArmRefused as exc:
        raise invalid(
            loc, f"calibration {calibration.id} was fitted on another arm: {exc}", "refused"
        ) from exc


# Answers for more targets than this are formatted and serialised in a worker thread: 256 of them
# take ~10 ms, which every other request would wait out on the event loop.
LOOP_TARGETS = 16


@dataclass(frozen=True, eq=False)
class _Ask:
    """One /predict request's fields, checked as far as they go on their own."""

    model_id: str
    targets_cam_m: np.ndarray
    camera: CameraPose | None
    mode: PredictMode
    sim: PredictSim
    calibration_id: str | None
    targets_loc: tuple[str, str]  # where a 422 about the targets points: query or body
    calibration_loc: tuple[str, str]


async def _answers(serving: Serving, ask: _Ask, render: Callable[[list[dict]], Response]) -> Response:
    """``render`` of the answers to ``ask``. A warm policy-mode request is prepared on the event
    loop and awaits its batcher round there, holding no thread; everything else (SQL, a model load,
    a calibration, transform mode's physics) runs in a worker thread with a read session of its
    own. Policy mode gives a Prediction whose episodes are still to run, transform mode answers."""
    loaded = serving.warm(ask.model_id) if ask.mode == "policy" and ask.calibration_id is None else None
    answer = _policy(loaded, ask) if loaded is not None else await run_in_threadpool(_cold, serving, ask)
    episodes = None
    if isinstance(answer, predictor.Prediction):
        episodes = await asyncio.wrap_future(answer.pending)
    if len(ask.targets_cam_m) > LOOP_TARGETS:
        return await run_in_threadpool(_render, render, answer, episodes)
    return _render(render, answer, episodes)


def _render(
    render: Callable[[list[dict]], Response],
    answer: list[dict] | predictor.Prediction,
    episodes: list[EvaluatedEpisode] | None,
) -> Response:
    if isinstance(answer, predictor.Prediction):
        assert episodes is not None
        return render(answer.results(episodes))
    return render(answer)


def _cold(serving: Serving, ask: _Ask) -> list[dict] | predictor.Prediction:
    with serving.models() as models:
        return _run(models, ask)


def _policy(loaded: LoadedModel, ask: _Ask) -> predictor.Prediction:
    try:
        return predictor.Prediction(loaded, ask.targets_cam_m, ask.camera, ask.sim)
    except TargetOutOfReach as exc:
        raise _out_of_reach(ask, exc) from exc


def _out_of_reach(ask: _Ask, exc: TargetOutOfReach) -> RequestValidationError:
    return invalid(ask.targets_loc, str(exc), "out_of_reach")


def _run(models: Models, ask: _Ask) -> list[dict] | predictor.Prediction:
    calibration = _client_calibration(models.session, ask.calibration_id, ask.mode, ask.calibration_loc)
    model = models.find(ask.model_id)
    fit: predictor.Fit | None
    if calibration is not None:
        loaded = models.served(model)
        tool_offset_m = np.asarray(calibration.tool_offset_m, float)
        arm = _fitted_arm(loaded, calibration, ask.calibration_loc)
        fit = predictor.Fit(T_base_cam_of(calibration), calibration.id, tool_offset_m, arm)
    else:  # the model's own calibration is checked before its policy is loaded
        fit = _models_own_fit(model) if ask.mode == "transform" else None
        loaded = models.served(model)
    try:
        return predictor.answer(loaded, ask.targets_cam_m, ask.camera, ask.sim, fit)
    except TargetOutOfReach as exc:
        raise _out_of_reach(ask, exc) from exc


def _models_own_fit(model: Model) -> predictor.Fit:
    try:
        return predictor.Fit(fitted_T_base_cam(model))
    except CalibrationUnavailable as exc:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"{exc}. mode=transform maps targets through it; use mode=policy (the default) for this model",
        ) from exc


@router.get("", response_model=PredictOut, responses=_ERRORS)
async def predict_one(
    serving: ServingDep,
    model_id: Annotated[
        str, Query(description="a model id from GET /models", examples=["8a1d71582285ae5cc4d46aae98c7ed5f"])
    ],
    target: Annotated[
        str,
        _csv_query(
            "x,y,z: the target as the camera sees it (camera frame, m; each within "
            f"+-{MAX_SEEN_DISTANCE_M:g} m)",
            3,
            examples=["-0.05,-0.12,1.7"],
        ),
    ],
    camera_position_m: Annotated[
        str | None, _csv_query("x,y,z: a moved camera's position in the base frame, m", 3)
    ] = None,
    camera_quaternion_wxyz: Annotated[
        str | None,
        _csv_query("w,x,y,z: a moved camera's orientation R_base_cam", 4),
    ] = None,
    mode: Annotated[PredictMode, Query(description=MODE_DESCRIPTION)] = "policy",
    sim: Annotated[PredictSim, Query(description=SIM_DESCRIPTION)] = "kinematic",
    calibration_id: Annotated[
        str | None, Query(max_length=64, description=CALIBRATION_ID_DESCRIPTION)
    ] = None,
) -> Response:
    """Six joint goals that bring the needle tip to one camera-seen target."""
    target_cam_m = _csv("target", target, 3, MAX_SEEN_DISTANCE_M)
    ask = _Ask(
        model_id,
        np.array([target_cam_m]),
        _placement(camera_position_m, camera_quaternion_wxyz),
        mode,
        sim,
        calibration_id,
        ("query", "target"),
        ("query", "calibration_id"),
    )
    return await _answers(serving, ask, lambda results: _json(PredictOut(**results[0])))


@router.post("", response_model=PredictBatchOut, responses={**_ERRORS, **UNREADABLE, **TOO_LARGE})
async def predict_batch(body: PredictBatchIn, serving: ServingDep, settings: SettingsDep) -> Response:
    """Joint goals for several camera-seen targets (one closed-loop episode each, or one movej
    each through the calibration with ``"mode": "transform"``)."""
    check_count(
        "targets_cam_m",
        body.targets_cam_m,
        settings.predict_max_targets,
        "targets a request",
        "HANDEYE_PREDICT_MAX_TARGETS",
    )
    ask = _Ask(
        body.model_id,
        np.asarray(body.targets_cam_m, float),
        _pose(body.camera),
        body.mode,
        body.sim,
        body.calibration_id,
        ("body", "targets_cam_m"),
        ("body", "calibration_id"),
    )
    return await _answers(
        serving,
        ask,
        lambda results: _json(
            PredictBatchOut(model_id=body.model_id, results=[PredictOut(**r) for r in results])
        ),
    )


def _json(answer: BaseModel) -> Response:
    """The answer, serialised by pydantic: FastAPI would validate the model built here against
    the response model once more and encode it in Python (the OpenAPI still comes from the
    route's response_model)."""
    return Response(answer.model_dump_json(), media_type="application/json")
