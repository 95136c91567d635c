"""Reading models and artifacts back, with the weights checked against their sha256 on every load."""

from __future__ import annotations

import hashlib

from pydantic import ValidationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session, undefer

from services.registry.tables import Artifact, Model
from services.spec import JobSpec


class WeightsCorrupt(RuntimeError):
    """Stored weights no longer hash to the sha256 recorded when they were registered."""


class SpecUnreadable(ValueError):
    """A model's stored spec does not validate against this version's JobSpec (it was trained by
    a version whose spec had other fields or bounds)."""


def get_model(session: Session, model_id: str) -> Model | None:
    return session.get(Model, model_id)


def list_models(session: Session, limit: int, offset: int) -> tuple[list[Model], int]:
    total = session.scalar(select(func.count()).select_from(Model)) or 0
    rows = session.scalars(
        select(Model).order_by(Model.created_at.desc(), Model.id).limit(limit).offset(offset)
    ).all()
    return list(rows), total


def model_spec(model: Model) -> JobSpec:
    """The spec the model was trained with, as this version reads it."""
    try:
        return JobSpec.model_validate(model.spec)
    except ValidationError as exc:
        raise SpecUnreadable(
            f"model {model.id} was trained with a spec this version cannot read; re-train it"
        ) from exc


def load_weights(session: Session, model: Model) -> bytes:
    weights = session.scalar(select(Model.weights).where(Model.id == model.id)) or b""
    actual = hashlib.sha256(weights).hexdigest()
    if actual != model.weights_sha256:
        raise WeightsCorrupt(
            f"weights of model {model.id} hash to sha256 {actual}, not the registered "
            f"{model.weights_sha256}: they were altered or damaged in storage; refusing to load "
            "them. Re-train the job or restore the database from a backup."
        )
    return weights


def get_artifact(session: Session, job_id: str, name: str) -> Artifact | None:
    return session.scalars(
        select(Artifact)
        .where(Artifact.job_id == job_id, Artifact.name == name)
        .options(undefer(Artifact.data))
    ).one_or_none()
