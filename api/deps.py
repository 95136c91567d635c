"""Request-scoped dependencies: a database session (read-only for GETs), the settings, the queue,
the policy cache, the registered models as the routes answer for them (404, 409, 500 for damaged
weights), and the API-key guard on mutating endpoints and downloads (and, if the settings say so,
on ``/predict`` and ``/act``)."""

from __future__ import annotations

import hashlib
import hmac
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyHeader
from rq import Queue
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker
from starlette.datastructures import State

from api.errors import quoted
from services.registry.tables import Job, JobStatus, Model
from services.registry.trained_models import ModelRows, WeightsCorrupt, WeightsGuard
from services.serving.loaded_model import LoadedModel, ModelIncompatible, PolicyCache
from services.settings import Settings

log = logging.getLogger("handeye.api")


def _session(sessions: sessionmaker[Session]) -> Iterator[Session]:
    session = sessions()
    try:
        yield session
    finally:
        # This runs once the answer is on its way. A connection cut since the session's last
        # statement fails the rollback in close(); the pool drops that connection and the client
        # has its answer, so it is a warning, not an error with a traceback after a 200.
        try:
            session.close()
        except SQLAlchemyError as exc:
            log.warning("database connection lost after the answer was sent: %s", type(exc).__name__)


def get_session(request: Request) -> Iterator[Session]:
    yield from _session(request.app.state.sessions)


def get_read_session(request: Request) -> Iterator[Session]:
    yield from _session(request.app.state.read_sessions)


# The dependencies that only read app.state are async: FastAPI runs a plain def dependency in its
# thread pool, a thread hand-off each, and /predict had five of them.


async def app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_queue(request: Request) -> Queue:
    return request.app.state.queue


SessionDep = Annotated[Session, Depends(get_session)]
ReadSessionDep = Annotated[Session, Depends(get_read_session)]
SettingsDep = Annotated[Settings, Depends(app_settings)]
QueueDep = Annotated[Queue, Depends(get_queue)]


class Models:
    """The registered models of this request's read session, with the answers the routes give for
    them: 404 for an unknown id, 409 for the id of a job still training or a spec this version
    cannot read, 500 for damaged weights (altered after registration, or not a policy file).

    A route that checks its own query or body first (``/predict``, ``/act``) looks its model up
    through this, when it is ready to: a dependency that resolved the model itself would run before
    FastAPI validates the body, and answer 404 where those routes answer 422.
    """

    def __init__(self, session: Session, cache: PolicyCache, guard: WeightsGuard, rows: ModelRows) -> None:
        self.session, self.cache, self.guard, self.rows = session, cache, guard, rows

    @classmethod
    def of(cls, session: Session, state: State) -> Models:
        """The app's serving state (``create_app``'s lifespan) seen through ``session``."""
        return cls(session, state.policies, state.weights_guard, state.model_rows)

    def find(self, model_id: str) -> Model:
        """The model, or 404; given the id of a job still training, 409 (its model is not made yet)."""
        model = self.rows.get(self.session, model_id)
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
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no model with id {quoted(model_id)}")

    def weights(self, model: Model) -> bytes:
        """The model's weights, checked against their sha256 now and as a policy file (once per
        sha256); 500 if they were damaged."""
        try:
            return self.guard.load(self.session, model)
        except WeightsCorrupt as exc:
            raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, str(exc)) from exc

    def served(self, model: Model) -> LoadedModel:
        """The model's policy, loaded (or from the cache); 409 for a spec this version cannot read,
        500 if its stored weights are damaged, even when the policy is already loaded (they are
        re-checked at most every HANDEYE_WEIGHTS_RECHECK_S, see WeightsGuard)."""
        try:
            read = self.guard.verified(self.session, model)
        except WeightsCorrupt as exc:
            raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, str(exc)) from exc
        try:
            return self.cache.get(
                model.id, model.weights_sha256, lambda: self.weights(model) if read is None else read
            )
        except ModelIncompatible as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


async def get_models(request: Request, session: ReadSessionDep) -> Models:
    return Models.of(session, request.app.state)


ModelsDep = Annotated[Models, Depends(get_models)]


class Serving:
    """The serving state /predict answers from, with no session of its own: the async route asks
    :meth:`warm` on the event loop, and only when that says no does it open :meth:`models` (a read
    session) in a worker thread, for the SQL, the loading and the physics a cold answer needs."""

    def __init__(self, state: State) -> None:
        self._state = state

    def warm(self, model_id: str) -> LoadedModel | None:
        """The model's loaded policy when everything that vouches for it is fresh in memory (its
        row, its weights' last check, the loaded policy): what ``Models.served(Models.find(id))``
        would answer without a query or a load. None otherwise."""
        model = self._state.model_rows.fresh(model_id)
        if model is None or not self._state.weights_guard.fresh(model):
            return None
        return self._state.policies.peek(model.id, model.weights_sha256)

    @contextmanager
    def models(self) -> Iterator[Models]:
        with self._state.read_sessions() as session:
            yield Models.of(session, self._state)


async def get_serving(request: Request) -> Serving:
    return Serving(request.app.state)


ServingDep = Annotated[Serving, Depends(get_serving)]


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


def key_problem(settings: Settings, x_api_key: str | None) -> str | None:
    """Why ``x_api_key`` does not open the service's keyed endpoints, or None (also when the
    service has no key)."""
    if settings.api_key is None:
        return None
    if not x_api_key:
        return "this endpoint needs the service's API key in the X-API-Key header"
    # compare_digest on fixed-length digests: the time taken reveals neither how much of a guessed
    # key was right nor how long the real key is.
    if not hmac.compare_digest(_digest(x_api_key), _digest(settings.api_key)):
        return "the X-API-Key header does not match the service's API key"
    return None


async def require_api_key(
    settings: SettingsDep, x_api_key: Annotated[str | None, Depends(_api_key_header)] = None
) -> None:
    """The key on an operation: the OpenAPI declares it; api/key_first.py checks it before the
    body is read."""
    problem = key_problem(settings, x_api_key)
    if problem is not None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, problem)


ApiKeyDep = Depends(require_api_key)
