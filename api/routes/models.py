"""``/models``: trained models, their metrics and geometry, calibration, weights and learning curves."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Response, status
from sqlalchemy.orm import Session

from api.deps import ApiKeyDep, ReadSessionDep
from api.responses import CORRUPT, INVALID, NOT_FOUND, UNAUTHORIZED, conflict
from api.schemas import (
    MAX_OFFSET,
    CalibrationOk,
    CalibrationOut,
    CalibrationUnavailableOut,
    ModelList,
    ModelOut,
    calibration_out,
)
from services.serving.predict import LoadedModel, ModelIncompatible, PolicyCache
from services.registry.trained_models import WeightsCorrupt, get_artifact, get_model, list_models, load_weights
from services.registry.tables import Job, JobStatus, Model

router = APIRouter(prefix="/models", tags=["models"], responses=INVALID)
_STILL_TRAINING = conflict("the id is a job's that is still training")


def find_model(session: Session, model_id: str) -> Model:
    """The model, or 404; given the id of a job still training, 409 (its model is not made yet)."""
    model = get_model(session, model_id)
    if model is not None:
        return model
    job = session.get(Job, model_id)
    if job is not None and job.status in (JobStatus.queued, JobStatus.running):
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"{model_id} is a job that is still {job.status}; its model is registered when it "
            "succeeds (poll GET /jobs/{id} for model_id)",
        )
    if job is not None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {model_id} {job.status}; it has no model")
    raise HTTPException(status.HTTP_404_NOT_FOUND, f"no model with id {model_id!r}")


def checked_weights(session: Session, model: Model) -> bytes:
    try:
        return load_weights(session, model)
    except WeightsCorrupt as exc:
        raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, str(exc)) from exc


def served_model(session: Session, cache: PolicyCache, model: Model) -> LoadedModel:
    """The model's policy, loaded (or from the cache); 409 for a spec this version cannot read."""
    try:
        return cache.get(model.id, model.weights_sha256, lambda: checked_weights(session, model))
    except ModelIncompatible as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


@router.get("", response_model=ModelList)
def list_all(
    session: ReadSessionDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
) -> ModelList:
    rows, total = list_models(session, limit, offset)
    return ModelList(items=[ModelOut.from_row(m) for m in rows], total=total, limit=limit, offset=offset)


@router.get("/{model_id}", response_model=ModelOut, responses={**NOT_FOUND, **_STILL_TRAINING})
def get_one(model_id: str, session: ReadSessionDep) -> ModelOut:
    return ModelOut.from_row(find_model(session, model_id))


@router.get(
    "/{model_id}/calibration", response_model=CalibrationOut, responses={**NOT_FOUND, **_STILL_TRAINING}
)
def get_calibration(model_id: str, session: ReadSessionDep) -> CalibrationOk | CalibrationUnavailableOut:
    """The camera pose ``T_base_cam`` the worker fitted from the policy's episodes after training,
    with its accuracy (fit residuals, touch test, errors against the simulator's true camera).

    Always 200 for a registered model: ``status`` is ``ok`` with the report, or ``unavailable``
    with the ``reason`` (a 1-D model, whose targets lie on a line; a calibration that failed; a
    model registered before calibrations were stored). ``/predict?mode=transform`` uses it."""
    return calibration_out(find_model(session, model_id))


@router.get(
    "/{model_id}/weights",
    response_class=Response,
    dependencies=[ApiKeyDep],
    responses={
        **UNAUTHORIZED, **NOT_FOUND, **_STILL_TRAINING, **CORRUPT,
        200: {"content": {"application/octet-stream": {}}},
    },
)  # fmt: skip
def get_weights(model_id: str, session: ReadSessionDep) -> Response:
    """The policy as a torch file (``services.learning.ppo.Policy.load`` reads it), checked against
    its sha256 before it is sent."""
    model = find_model(session, model_id)
    return Response(
        checked_weights(session, model),
        media_type="application/octet-stream",
        headers={
            "Content-Disposition": f'attachment; filename="{model_id}.pt"',
            "ETag": f'"{model.weights_sha256}"',
            "X-Weights-SHA256": model.weights_sha256,
        },
    )


@router.get(
    "/{model_id}/curve.png",
    response_class=Response,
    dependencies=[ApiKeyDep],
    responses={
        **UNAUTHORIZED, **NOT_FOUND, **_STILL_TRAINING, 200: {"content": {"image/png": {}}},
    },
)  # fmt: skip
def get_curve(model_id: str, session: ReadSessionDep) -> Response:
    """Success-rate and return learning curves of the training run."""
    model = find_model(session, model_id)
    artifact = get_artifact(session, model.job_id, "curve.png")
    if artifact is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"model {model_id} has no learning curve")
    return Response(artifact.data, media_type="image/png", headers={"ETag": f'"{artifact.sha256}"'})
