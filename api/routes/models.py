"""``/models``: trained models, their metrics and geometry, calibration, weights and learning curves."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Response, status

from api.deps import ApiKeyDep, ModelDep, ModelsDep, ReadSessionDep
from api.responses import CORRUPT, INVALID, NOT_FOUND, UNAUTHORIZED, conflict
from api.schemas.common import MAX_OFFSET
from api.schemas.models import (
    CalibrationOk,
    CalibrationOut,
    CalibrationUnavailableOut,
    ModelList,
    ModelOut,
    calibration_out,
)
from services.registry.trained_models import get_artifact, list_models

router = APIRouter(prefix="/models", tags=["models"], responses=INVALID)
_STILL_TRAINING = conflict("the id is a job's that is still training")


@router.get("", response_model=ModelList, operation_id="listModels")
def list_all(
    session: ReadSessionDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
) -> ModelList:
    rows, total = list_models(session, limit, offset)
    return ModelList(items=[ModelOut.from_row(m) for m in rows], total=total, limit=limit, offset=offset)


@router.get(
    "/{model_id}",
    response_model=ModelOut,
    responses={**NOT_FOUND, **_STILL_TRAINING},
    operation_id="getModel",
)
def get_one(model: ModelDep) -> ModelOut:
    return ModelOut.from_row(model)


@router.get(
    "/{model_id}/calibration",
    response_model=CalibrationOut,
    responses={**NOT_FOUND, **_STILL_TRAINING},
    operation_id="getModelCalibration",
)
def get_calibration(model: ModelDep) -> CalibrationOk | CalibrationUnavailableOut:
    """The camera pose ``T_base_cam`` the worker fitted from the policy's episodes after training,
    with its accuracy (fit residuals, touch test, errors against the simulator's true camera).

    Always 200 for a registered model: ``status`` is ``ok`` with the report, or ``unavailable``
    with the ``reason`` (a 1-D model, whose targets lie on a line; a calibration that failed; a
    model registered before calibrations were stored). ``/predict?mode=transform`` uses it."""
    return calibration_out(model)


@router.get(
    "/{model_id}/weights",
    response_class=Response,
    dependencies=[ApiKeyDep],
    responses={
        **UNAUTHORIZED,
        **NOT_FOUND,
        **_STILL_TRAINING,
        **CORRUPT,
        200: {"content": {"application/octet-stream": {}}},
    },
)
def get_weights(model: ModelDep, models: ModelsDep) -> Response:
    """The policy as a torch file (``services.learning.learners.load_policy`` reads it), checked against
    its sha256 before it is sent."""
    return Response(
        models.weights(model),
        media_type="application/octet-stream",
        headers={
            "Content-Disposition": f'attachment; filename="{model.id}.pt"',
            "ETag": f'"{model.weights_sha256}"',
            "X-Weights-SHA256": model.weights_sha256,
        },
    )


@router.get(
    "/{model_id}/curve.png",
    response_class=Response,
    dependencies=[ApiKeyDep],
    responses={
        **UNAUTHORIZED,
        **NOT_FOUND,
        **_STILL_TRAINING,
        200: {"content": {"image/png": {}}},
    },
)
def get_curve(model: ModelDep, session: ReadSessionDep) -> Response:
    """Success-rate and return learning curves of the training run."""
    artifact = get_artifact(session, model.job_id, "curve.png")
    if artifact is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"model {model.id} has no learning curve")
    return Response(artifact.data, media_type="image/png", headers={"ETag": f'"{artifact.sha256}"'})
