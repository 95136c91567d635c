"""``/predict``: joint goals for camera-seen targets, from a registered policy run closed-loop
(``mode=policy``) or from the model's stored calibration (``mode=transform``)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response, status
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool

from api.deps import Models, Serving, ServingDep, SettingsDep
from api.errors import check_count
from api.responses import CORRUPT, INVALID, NOT_FOUND, TOO_LARGE, UNREADABLE, conflict
from api.schemas import (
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
from services.registry.client_calibrations import T_base_cam_of, get_calibration
from services.registry.model_calibration import CalibrationUnavailable, fitted_T_base_cam
from services.registry.tables import Calibration
from services.serving import predict as predictor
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


def _csv(name: str, raw: str, n: int) -> tuple[float, ...]:
    parts = raw.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise RequestValidationError(
            [
                {
                    "loc": ("query", name),
                    "type": "value_error",
                    "msg": f"expected {n} finite numbers separated by commas, got {raw!r}",
                }
            ]
        )
    return values


def _placement(position: str | None, quaternion: str | None) -> CameraPose | None:
    if position is None and quaternion is None:
        return None
    if position is None or quaternion is None:
        missing = "camera_position_m" if position is None else "camera_quaternion_wxyz"
        raise RequestValidationError(
            [
                {
                    "loc": ("query", missing),
                    "type": "missing",
                    "msg": "a camera placement needs both camera_position_m and camera_quaternion_wxyz",
                }
            ]
        )
    try:
        camera = CameraPlacement(
            position_m=_csv("camera_position_m", position, 3),
            quaternion_wxyz=_csv("camera_quaternion_wxyz", quaternion, 4),
        )
    except ValidationError as exc:
        names = {"position_m": "camera_position_m", "quaternion_wxyz": "camera_quaternion_wxyz"}
        raise RequestValidationError(
            [{**e, "loc": ("query", names.get(str(e["loc"][0]), str(e["loc"][0])))} for e in exc.errors()]
        ) from exc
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
        raise RequestValidationError(
            [
                {
                    "loc": loc,
                    "type": "value_error",
                    "msg": "calibration_id is for mode=transform (the target mapped through that "
                    "calibration); mode=policy runs the policy, which uses no calibration",
                }
            ]
        )
    calibration = get_calibration(session, calibration_id)
    if calibration is None:
        raise RequestValidationError(
            [
                {
                    "loc": loc,
                    "type": "not_found",
                    "msg": f"no calibration with id {calibration_id!r} is stored "
                    "(GET /calibrations lists them)",
                }
            ]
        )
    return calibration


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
    infos = None
    if isinstance(answer, predictor.Prediction):
        infos = await asyncio.wrap_future(answer.pending)
    if len(ask.targets_cam_m) > LOOP_TARGETS:
        return await run_in_threadpool(_render, render, answer, infos)
    return _render(render, answer, infos)


def _render(
    render: Callable[[list[dict]], Response],
    answer: list[dict] | predictor.Prediction,
    infos: list[dict] | None,
) -> Response:
    if isinstance(answer, predictor.Prediction):
        assert infos is not None
        return render(answer.results(infos))
    return render(answer)


def _cold(serving: Serving, ask: _Ask) -> list[dict] | predictor.Prediction:
    with serving.models() as models:
        return _run(models, ask)


def _policy(loaded: predictor.LoadedModel, ask: _Ask) -> predictor.Prediction:
    try:
        return predictor.Prediction(loaded, ask.targets_cam_m, ask.camera, ask.sim)
    except predictor.TargetOutOfReach as exc:
        raise _out_of_reach(ask, exc) from exc


def _out_of_reach(ask: _Ask, exc: predictor.TargetOutOfReach) -> RequestValidationError:
    return RequestValidationError([{"loc": ask.targets_loc, "type": "out_of_reach", "msg": str(exc)}])


def _run(models: Models, ask: _Ask) -> list[dict] | predictor.Prediction:
    calibration = _client_calibration(models.session, ask.calibration_id, ask.mode, ask.calibration_loc)
    model = models.find(ask.model_id)
    T_base_cam = None
    if calibration is not None:
        T_base_cam = T_base_cam_of(calibration)
    elif ask.mode == "transform":
        try:
            T_base_cam = fitted_T_base_cam(model)
        except CalibrationUnavailable as exc:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"{exc}. mode=transform maps targets through it; use mode=policy (the default) "
                "for this model",
            ) from exc
    loaded = models.served(model)
    if T_base_cam is None:
        return _policy(loaded, ask)
    try:
        if calibration is not None:
            return predictor.predict_transform(
                loaded,
                ask.targets_cam_m,
                T_base_cam,
                ask.camera,
                calibration_id=calibration.id,
                tool_offset_m=np.asarray(calibration.tool_offset_m, float),
            )
        return predictor.predict_transform(loaded, ask.targets_cam_m, T_base_cam, ask.camera)
    except predictor.TargetOutOfReach as exc:
        raise _out_of_reach(ask, exc) from exc


@router.get("", response_model=PredictOut, responses=_ERRORS)
async def predict_one(
    serving: ServingDep,
    model_id: Annotated[str, Query(description="a model id from GET /models")],
    target: Annotated[str, Query(description="x,y,z: the target as the camera sees it (camera frame, m)")],
    camera_position_m: Annotated[
        str | None, Query(description="x,y,z: a moved camera's position in the base frame, m")
    ] = None,
    camera_quaternion_wxyz: Annotated[
        str | None, Query(description="w,x,y,z: a moved camera's orientation R_base_cam")
    ] = None,
    mode: Annotated[PredictMode, Query(description=MODE_DESCRIPTION)] = "policy",
    sim: Annotated[PredictSim, Query(description=SIM_DESCRIPTION)] = "kinematic",
    calibration_id: Annotated[
        str | None, Query(max_length=64, description=CALIBRATION_ID_DESCRIPTION)
    ] = None,
) -> Response:
    """Six joint goals that bring the needle tip to one camera-seen target."""
    target_cam_m = _csv("target", target, 3)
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
