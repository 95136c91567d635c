"""Request-scoped dependencies: a database session (read-only for GETs), the settings, the queue,
the policy cache, the registered models as the routes answer for them (404, 409), and the API-key
guard on mutating endpoints and downloads."""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyHeader
from rq import Queue
from sqlalchemy.orm import Session

from services.registry.tables import Job, JobStatus, Model
from services.registry.trained_models import WeightsCorrupt, get_model, load_weights
from services.serving.predict import LoadedModel, ModelIncompatible, PolicyCache
from services.settings import Settings


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.sessions() as session:
        yield session


def get_read_session(request: Request) -> Iterator[Session]:
    with request.app.state.read_sessions() as session:
        yield session


def app_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_queue(request: Request) -> Queue:
    return request.app.state.queue


def get_cache(request: Request) -> PolicyCache:
    return request.app.state.policies


SessionDep = Annotated[Session, Depends(get_session)]
ReadSessionDep = Annotated[Session, Depends(get_read_session)]
SettingsDep = Annotated[Settings, Depends(app_settings)]
QueueDep = Annotated[Queue, Depends(get_queue)]
CacheDep = Annotated[PolicyCache, Depends(get_cache)]


class Models:
    """The registered models of this request's read session, with the answers the routes give for
    them: 404 for an unknown id, 409 for the id of a job still training or a spec this version
    cannot read, 500 for damaged weights.

    A route that checks its own query or body first (``/predict``, ``/act``) looks its model up
    through this, when it is ready to: a dependency that resolved the model itself would run before
    FastAPI validates the body, and answer 404 where those routes answer 422.
    """

    def __init__(self, session: Session, cache: PolicyCache) -> None:
        self.session, self.cache = session, cache

    def find(self, model_id: str) -> Model:
        """The model, or 404; given the id of a job still training, 409 (its model is not made yet)."""
        model = get_model(self.session, model_id)
        if model is not None:
            return model
        job = self.session.get(Job, model_id)
        if job is not None and job.status in (JobStatus.queued, JobStatus.running):
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"{model_id} is a job that is still {job.status}; its model is registered when it "
                "succeeds (poll GET /jobs/{id} for model_id)",
            )
        if job is not None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {model_id} {job.status}; it has no model")
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no model with id {model_id!r}")

    def weights(self, model: Model) -> bytes:
        """The model's weights, checked against their sha256; 500 if they were damaged."""
        try:
            return load_weights(self.session, model)
        except WeightsCorrupt as exc:
            raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, str(exc)) from exc

    def served(self, model: Model) -> LoadedModel:
        """The model's policy, loaded (or from the cache); 409 for a spec this version cannot read."""
        try:
            return self.cache.get(model.id, model.weights_sha256, lambda: self.weights(model))
        except ModelIncompatible as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


def get_models(session: ReadSessionDep, cache: CacheDep) -> Models:
    return Models(session, cache)


ModelsDep = Annotated[Models, Depends(get_models)]


def path_model(model_id: str, models: ModelsDep) -> Model:
    """The model the path's ``{model_id}`` names (404, 409), for routes that check nothing first."""
    return models.find(model_id)


ModelDep = Annotated[Model, Depends(path_model)]


# auto_error=False: a missing key is answered below, with the service's own 401 message.
_api_key_header = APIKeyHeader(
    name="X-API-Key", auto_error=False, description="the service's key (HANDEYE_API_KEY)"
)


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


def require_api_key(
    settings: SettingsDep, x_api_key: Annotated[str | None, Depends(_api_key_header)] = None
) -> None:
    if settings.api_key is None:
        return
    if not x_api_key:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this endpoint needs the service's API key in the X-API-Key header",
        )
    # compare_digest on fixed-length digests: the time taken reveals neither how much of a guessed
    # key was right nor how long the real key is.
    if not hmac.compare_digest(_digest(x_api_key), _digest(settings.api_key)):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED, "the X-API-Key header does not match the service's API key"
        )


ApiKeyDep = Depends(require_api_key)
