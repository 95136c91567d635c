"""``/experiments``: the paper's grid through the queue; its progress, tables and figures.

Every cell is checked as ``POST /jobs`` checks a job (the spec, the service's limits, the arm's
reach, a warm start) and admitted as an ordinary job; the report comes from the registry
(``services/experiments.py``), so it does not matter which worker on which host ran a cell.
"""

from __future__ import annotations

import json
import logging
from typing import Annotated, Any

from fastapi import APIRouter, Header, HTTPException, Response, status
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from sqlalchemy.orm import Session

from api import job_checks
from api.deps import ApiKeyDep, QueueDep, ReadSessionDep, SessionDep, SettingsDep
from api.errors import field_error, invalid, quoted, relocated
from api.responses import (
    INVALID,
    NOT_FOUND,
    QUEUE_FULL,
    REDIS_DOWN,
    TOO_LARGE,
    UNAUTHORIZED,
    UNREADABLE,
    conflict,
)
from api.schemas.experiments import (
    ExperimentCell,
    ExperimentCreated,
    ExperimentIn,
    ExperimentOut,
    ExperimentProgress,
    FigureLink,
)
from services import experiments
from services.learning.experiment import BUDGETS, Grid, cell_key, grid_json
from services.registry import admission
from services.registry.db import redacted
from services.registry.experiments import (
    ExperimentKeyReused,
    GridExceedsQueue,
    admit_experiment,
    get_experiment,
)
from services.registry.tables import Experiment
from services.settings import Settings
from services.spec import JobSpec
from worker.queue import RQJobQueue

router = APIRouter(prefix="/experiments", tags=["experiments"], responses=INVALID)
log = logging.getLogger("handeye.api")

# Fields of a cell's spec that are grid knobs of the body too: an error in one names the knob.
_KNOBS = ("budget", "eval_episodes", "sim")


def _body_loc(loc: tuple[Any, ...]) -> tuple[Any, ...]:
    """Where in the experiment's body a cell spec's field came from: a knob, else the base spec."""
    return ("body", *loc) if loc[:1] and loc[0] in _KNOBS else ("body", "base_spec", *loc)


def _spec_errors(exc: ValidationError, cell: dict[str, Any] | None) -> RequestValidationError:
    where = f" (in cell {cell_key(cell)})" if cell is not None else ""
    return relocated(exc.errors(), _body_loc, where, model=JobSpec)


def _knob_in_base_spec(grid: Grid, path: tuple[str, ...], source: str | None) -> dict[str, Any]:
    """The 422 entry of a base spec field the grid sets to another value in some cell
    (``Grid.overridden``)."""
    field = ".".join(path)
    if source is None:
        msg = (
            f"the grid sets {field} to null in every cell, so that every run has its whole budget "
            "and the cells compare; base_spec's value would be ignored"
        )
        allowed = "leave it out of base_spec, or send null"
    elif source in BUDGETS:
        value = _shown(getattr(grid, source))
        msg = (
            f"the grid sets {field} in every cell from `budget.{source}` ({value} here), so "
            "base_spec's value would be ignored"
        )
        allowed = (
            f"leave it out of base_spec or send {value}, or send `budget.{source}`: null to keep base_spec's"
        )
    else:
        msg = (
            f"the grid sets {field} in every cell from `{source}` ({_shown(getattr(grid, source))} "
            "here), so base_spec's value would be ignored where it differs"
        )
        allowed = f"leave it out of base_spec and set `{source}`"
    return field_error(("body", "base_spec", *path), msg, "set_by_grid", allowed)


def _shown(value: Any, most: int = 5) -> str:
    """A grid field's value as the body sends it (JSON), a long list cut to its first ``most``."""
    if isinstance(value, tuple | list):
        items = [json.dumps(v) for v in value]
        more = f", ... ({len(items):,} values)" if len(items) > most else ""
        return "[" + ", ".join(items[:most]) + more + "]"
    return json.dumps(value)


def _cells(grid: Grid, session: Session, settings: Settings) -> list[tuple[dict[str, Any], JobSpec]]:
    """Every cell's spec, each passing what POST /jobs would check of it; else a 422 naming the
    body's field (the base spec's on its own first, so its errors are not repeated per cell)."""
    overridden = [_knob_in_base_spec(grid, path, source) for path, source in grid.overridden().items()]
    if overridden:
        raise RequestValidationError(overridden)
    try:
        JobSpec.model_validate(grid.base_spec)
    except ValidationError as exc:
        raise _spec_errors(exc, None) from None
    size = len(grid.cells())
    if size > settings.max_queued_jobs:
        raise invalid(
            ("body", "seeds"),
            f"the grid has {size} cells (algorithms x shapings x dimensions x "
            f"seeds), one job each; this service queues at most {settings.max_queued_jobs} "
            "(HANDEYE_MAX_QUEUED_JOBS)",
            "too_long",
        )
    cells = []
    for cell in grid.cells():
        try:
            spec = grid.spec(cell)
        except ValidationError as exc:
            raise _spec_errors(exc, cell) from None
        try:
            job_checks.check_job(session, spec, settings)
        except RequestValidationError as exc:
            raise relocated(exc.errors(), lambda loc: _body_loc(loc[1:])) from None
        cells.append((cell, spec))
    return cells


def _busy(settings: Settings, status_code: int, detail: str) -> HTTPException:
    return HTTPException(status_code, detail, headers={"Retry-After": str(settings.retry_after_s)})


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=ExperimentCreated,
    dependencies=[ApiKeyDep],
    responses={**UNAUTHORIZED, **UNREADABLE, **TOO_LARGE, **QUEUE_FULL, **REDIS_DOWN},
)
def submit_experiment(
    body: ExperimentIn,
    response: Response,
    session: SessionDep,
    queue: QueueDep,
    settings: SettingsDep,
    idempotency_key: Annotated[str | None, Header(max_length=255)] = None,
) -> ExperimentCreated:
    """Queue every cell of a grid as a job (all or none). The same ``Idempotency-Key`` with the
    same grid returns the same experiment."""
    grid = body.grid()
    cells = _cells(grid, session, settings)
    try:
        admitted = admit_experiment(
            session,
            RQJobQueue(queue, settings),
            grid_json(grid),
            cells,
            idempotency_key,
            settings.max_queued_jobs,
        )
    except admission.QueueUnavailable as exc:
        raise _busy(
            settings,
            status.HTTP_503_SERVICE_UNAVAILABLE,
            f"the job queue (Redis at {redacted(settings.redis_url)}) is unreachable ({exc}); no "
            f"experiment and none of its jobs were created, retry in {settings.retry_after_s} s",
        ) from exc
    except GridExceedsQueue as exc:
        raise _busy(
            settings,
            status.HTTP_429_TOO_MANY_REQUESTS,
            f"{exc.queued} jobs are queued and this grid has {exc.cells}; this service queues at most "
            f"{exc.limit} (HANDEYE_MAX_QUEUED_JOBS); retry once some have started",
        ) from exc
    except admission.QueueFull as exc:
        raise _busy(
            settings,
            status.HTTP_429_TOO_MANY_REQUESTS,
            f"the queue filled ({exc.queued} jobs, HANDEYE_MAX_QUEUED_JOBS={exc.limit}) while this grid "
            "was admitted; none of its jobs were kept, retry once some have started",
        ) from exc
    except ExperimentKeyReused as exc:
        raise invalid(
            ("header", "idempotency-key"),
            f"this Idempotency-Key was used for experiment {exc.experiment_id} with "
            "another grid; use a new key for a new experiment",
            "idempotency_key_reused",
        ) from exc
    experiment = admitted.experiment
    if admitted.created_now:
        log.info("experiment queued", extra={"experiment_id": experiment.id, "cells": experiment.cells})
    response.headers["Location"] = f"/experiments/{experiment.id}"
    return ExperimentCreated(
        id=experiment.id, cells=experiment.cells, job_ids=[link.job_id for link in experiment.jobs]
    )


def _get(session: Session, experiment_id: str) -> Experiment:
    experiment = get_experiment(session, experiment_id)
    if experiment is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no experiment with id {quoted(experiment_id)}")
    return experiment


@router.get("/{experiment_id}", response_model=ExperimentOut, responses=NOT_FOUND)
def get_experiment_report(experiment_id: str, session: ReadSessionDep) -> ExperimentOut:
    """Progress of the cells' jobs; once the last has ended, Tables 2-4 and the figures' links."""
    experiment = _get(session, experiment_id)
    report = experiments.report(session, experiment)
    figures = None
    if report.figures is not None:
        base = f"/experiments/{experiment.id}/figures"
        figures = [FigureLink(name=name, url=f"{base}/{name}.png") for name in report.figures]
    return ExperimentOut(
        id=experiment.id,
        status="finished" if report.finished else "running",
        grid=experiment.grid,
        created_at=experiment.created_at,
        progress=ExperimentProgress(total=experiment.cells, **report.counts),
        cells=[
            ExperimentCell(
                key=cell_key(c.cell),
                **c.cell,
                job_id=c.job_id,
                status=c.status,
                model_id=c.model_id,
                error=c.error,
            )
            for c in report.cells
        ],
        tables_markdown=report.tables_markdown,
        tables=report.tables,
        figures=figures,
    )


@router.get(
    "/{experiment_id}/figures/{name}.png",
    response_class=Response,
    dependencies=[ApiKeyDep],
    responses={
        **UNAUTHORIZED,
        **NOT_FOUND,
        **conflict("the experiment has jobs still queued or running"),
        200: {"content": {"image/png": {}}},
    },
)
def get_figure(experiment_id: str, name: str, session: ReadSessionDep, store: SessionDep) -> Response:
    """One learning-curve figure of a finished experiment (the names are in its ``figures``),
    drawn when first asked for and served from the registry afterwards. A plain ``def``: FastAPI
    runs it in its thread pool, so a figure being drawn never holds up the event loop."""
    experiment = _get(session, experiment_id)
    try:
        # ``store`` writes only when this request draws the figure: a GET that fills the store.
        png = experiments.figure_png(session, experiment, name, store)
    except experiments.StillRunning as exc:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"experiment {experiment_id} is still running ({exc.ended} of {exc.total} jobs ended); "
            "its figures come when the last ends",
        ) from exc
    except experiments.NoSuchFigure as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, _no_figure(experiment_id, name, exc.names)) from exc
    return Response(png, media_type="image/png")


def _no_figure(experiment_id: str, name: str, names: list[str]) -> str:
    if not names:
        return (
            f"experiment {experiment_id} has no figure {quoted(name)}: it has no figures, as none of "
            "its cells succeeded"
        )
    return f"experiment {experiment_id} has no figure {quoted(name)}; its figures are {', '.join(names)}"
