"""The FastAPI application: ``create_app()`` wires settings, database, queue and routes.

``handeye serve`` runs it under uvicorn; the schema is migrated at start-up, and a reaper thread
fails the jobs of dead workers even when no worker is left alive to do it. The serving routes
(``/predict``, ``/act``) get the API key and the per-client limits as router dependencies when the
settings ask for them, so the OpenAPI declares exactly what each operation checks.
"""

from __future__ import annotations

import gc
import logging
import os
from contextlib import asynccontextmanager
from typing import Any

# Before torch starts its thread pool: request threads (and /predict's batcher) each run one small
# MLP, so every one of them gets one compute thread; set_num_threads() would reach only the
# thread that calls it.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import torch  # noqa: E402
from fastapi import Depends, FastAPI  # noqa: E402
from fastapi.params import Depends as Dependency  # noqa: E402
from fastapi.routing import APIRoute  # noqa: E402

from api import errors  # noqa: E402
from api.deps import ApiKeyDep  # noqa: E402
from api.key_first import KeyBeforeBody  # noqa: E402
from api.limits import BodySizeLimit, Limit  # noqa: E402
from api.rate_limits import ClientLimits  # noqa: E402
from api.redirects import RelativeRedirects  # noqa: E402
from api.responses import RATE_LIMITED, UNAUTHORIZED, Responses  # noqa: E402
from api.routes import act, calibrations, experiments, health, jobs, models, predict, recipes  # noqa: E402
from services.learning.policy import policy_file_problem  # noqa: E402
from services.registry.db import make_engine, make_sessionmaker, redacted  # noqa: E402
from services.registry.migrate import upgrade  # noqa: E402
from services.registry.trained_models import ModelRows, WeightsGuard  # noqa: E402
from services.runtime import freeze_start_up_heap  # noqa: E402
from services.serving.loaded_model import PolicyCache  # noqa: E402
from services.settings import Settings, get_settings  # noqa: E402
from worker.queue import job_queue, redis_connection  # noqa: E402
from worker.reaper import Reaper  # noqa: E402

log = logging.getLogger("handeye.api")


# The most a sample of POST /calibrations takes in JSON (joints, tip and its covariance, at full
# precision: ~430 bytes), rounded up: HANDEYE_CALIBRATION_MAX_SAMPLES, not the body, binds first.
CALIBRATION_SAMPLE_BYTES = 1024


def larger_body_limits(settings: Settings) -> dict[str, Limit]:
    """Paths whose bodies may pass HANDEYE_MAX_BODY_BYTES: /calibrations, up to its samples limit."""
    samples = settings.calibration_max_samples * CALIBRATION_SAMPLE_BYTES
    if samples <= settings.max_body_bytes:
        return {}
    return {
        "/calibrations": Limit(
            samples, f"HANDEYE_CALIBRATION_MAX_SAMPLES x {CALIBRATION_SAMPLE_BYTES:,} bytes"
        )
    }


def operation_id(route: APIRoute) -> str:
    """The OpenAPI operationId of a route without an explicit one: its function's name in camel
    case (``submit_job`` -> ``submitJob``), for client generators' method names;
    tests/api/test_openapi_fuzz.py holds them unique."""
    first, *rest = route.name.split("_")
    return first + "".join(word.title() for word in rest)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # /predict runs a small MLP per step: more torch threads only contend with request threads.
        torch.set_num_threads(1)
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        engine = make_engine(settings.database_url, settings.sqlite_busy_timeout_s)
        upgrade(engine)
        app.state.settings = settings
        app.state.engine = engine
        app.state.sessions = make_sessionmaker(engine)
        app.state.read_sessions = make_sessionmaker(engine, read_only=True)
        app.state.queue = job_queue(settings, redis_connection(settings, settings.redis_timeout_s))
        app.state.policies = PolicyCache(settings.predict_cache_models)
        app.state.weights_guard = WeightsGuard(settings.weights_recheck_s, policy_file_problem)
        app.state.model_rows = ModelRows(settings.weights_recheck_s)
        if settings.api_key is None:
            log.warning(
                "HANDEYE_API_KEY is not set: anyone who reaches the API can submit and cancel jobs "
                "and download weights and recordings"
            )
            if settings.predict_requires_key:
                log.warning(
                    "HANDEYE_PREDICT_REQUIRES_KEY is set without HANDEYE_API_KEY: /predict and /act stay open"
                )
        reaper = Reaper(app.state.sessions, app.state.queue, settings)
        reaper.start()
        freeze_start_up_heap()
        log.info(
            "api ready",
            extra={"database": redacted(settings.database_url), "queue": settings.queue_name},
        )
        try:
            yield
        finally:
            gc.unfreeze()  # what the app made is collectable again (tests start many apps)
            reaper.stop()
            engine.dispose()

    app = FastAPI(
        generate_unique_id_function=operation_id,
        title="handeye-rl calibration service",
        description="Train eye-to-hand calibration policies (PPO with DASS shaping) for a UR arm "
        "(the paper's UR10 by default), "
        "and ask them for joint goals that reach camera-seen targets.",
        version="0.1.0",
        lifespan=lifespan,
    )
    errors.install(app)
    app.add_middleware(
        BodySizeLimit,
        default=Limit(settings.max_body_bytes, "HANDEYE_MAX_BODY_BYTES"),
        by_prefix=larger_body_limits(settings),
    )
    app.add_middleware(RelativeRedirects)
    app.add_middleware(KeyBeforeBody, api=app, settings=settings)  # outermost: before the body's size
    app.state.predict_limits = ClientLimits.from_settings(settings)
    serving, serving_responses = _serving_guards(settings, app.state.predict_limits)
    routers = (
        jobs.router,
        experiments.router,
        models.router,
        act.router,
        predict.router,
        calibrations.router,
        recipes.router,
        health.router,
    )
    for router in routers:
        if router in (act.router, predict.router):  # act.router holds POST /models/{id}/act only
            app.include_router(router, dependencies=serving, responses=serving_responses)
        else:
            app.include_router(router)
    # Every operation, for a 405's Allow header (api/errors.py): the app keeps included routers whole.
    app.state.api_routes = [route for router in routers for route in router.routes]
    if settings.api_key is None:
        _schema_without_the_key(app)
    return app


def _serving_guards(settings: Settings, limits: ClientLimits | None) -> tuple[list[Dependency], Responses]:
    """The dependencies of /predict and /act, and the answers they add: the API key (if the
    service has one and HANDEYE_PREDICT_REQUIRES_KEY), then the per-client limits (if set)."""
    guards: list[Dependency] = []
    responses: Responses = {}
    if settings.api_key is not None and settings.predict_requires_key:
        guards.append(ApiKeyDep)
        responses |= UNAUTHORIZED
    if limits is not None:
        guards.append(Depends(limits.guard))
        responses |= RATE_LIMITED
    return guards, responses


def _schema_without_the_key(app: FastAPI) -> None:
    """With no HANDEYE_API_KEY no operation asks for X-API-Key nor answers 401: the OpenAPI says
    so, so generated clients and fuzzers are told the truth."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = build()  # FastAPI caches it in app.openapi_schema: adapt it once
            schema.get("components", {}).pop("securitySchemes", None)
            for operations in schema["paths"].values():
                for operation in operations.values():
                    operation.pop("security", None)
                    operation.get("responses", {}).pop("401", None)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to adapt the schema
