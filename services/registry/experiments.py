"""Experiments in the registry: a grid whose cells are ordinary jobs, admitted together.

An experiment is its resolved grid (JSON) and one :class:`ExperimentJob` link per cell; the jobs
are the ones ``POST /jobs`` makes, admitted by :func:`services.registry.admission.admit`, so they
share its queue limit, its Redis check and its withdrawal of a job the queue refused. A grid is
admitted whole or not at all: if the queue fails or fills part-way, the cells admitted so far
are withdrawn (or cancelled, had a worker already taken one) and the experiment is deleted.

Storage knows no learning: the caller passes each cell's validated spec, and reads results back
as :class:`Run` records (the cell, the model's spec, metrics and curve) to aggregate itself; the
figures it drew from them it keeps here (:func:`store_figure`), each with the runs it was drawn
from, so that any API replica serves them without drawing them again.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.registry import admission, jobs
from services.registry.tables import (
    Experiment,
    ExperimentFigure,
    ExperimentJob,
    Job,
    JobStatus,
    Model,
)
from services.spec import JobSpec


class ExperimentKeyReused(Exception):
    """The idempotency key was first used for another experiment, with a different grid."""

    def __init__(self, experiment_id: str) -> None:
        super().__init__(f"the idempotency key was used for experiment {experiment_id} with another grid")
        self.experiment_id = experiment_id


class GridExceedsQueue(admission.QueueFull):
    """The grid's cells do not fit in the queue now: ``queued`` + ``cells`` > ``limit``."""

    def __init__(self, queued: int, limit: int, cells: int) -> None:
        super().__init__(queued, limit)
        self.cells = cells


@dataclass(frozen=True)
class AdmittedExperiment:
    experiment: Experiment
    created_now: bool  # False: the experiment an earlier request with the same key made


def admit_experiment(
    session: Session,
    queue: admission.JobQueue,
    grid_json: dict[str, Any],
    cells: list[tuple[dict[str, Any], JobSpec]],
    idempotency_key: str | None,
    max_queued_jobs: int,
) -> AdmittedExperiment:
    """The experiment for this grid: the one the key already names, or a new one whose every cell
    (``(cell, spec)`` in grid order) is a queued job. Raises what :func:`admission.admit` raises
    (with nothing of this grid left behind), :class:`GridExceedsQueue` before anything is written
    if the grid cannot fit, and :class:`ExperimentKeyReused`."""
    sha = jobs.spec_sha256(grid_json)
    if idempotency_key:
        existing = experiment_by_idempotency_key(session, idempotency_key)
        if existing is not None:
            return _same_grid(existing, sha)
    queue.ping()
    queued = jobs.count_queued(session)  # takes the admission lock: released by the commit below
    if queued + len(cells) > max_queued_jobs:
        session.rollback()
        raise GridExceedsQueue(queued, max_queued_jobs, len(cells))
    experiment = Experiment(
        grid=grid_json, grid_sha256=sha, idempotency_key=idempotency_key, cells=len(cells)
    )
    session.add(experiment)
    try:
        session.commit()
    except IntegrityError:  # the same key, submitted concurrently: the other request won
        session.rollback()
        winner = experiment_by_idempotency_key(session, idempotency_key) if idempotency_key else None
        assert winner is not None, "a new experiment row can only clash on its idempotency key"
        return _same_grid(winner, sha)
    try:
        for position, (cell, spec) in enumerate(cells):
            admitted = admission.admit(session, queue, spec, None, max_queued_jobs)
            session.add(
                ExperimentJob(
                    experiment_id=experiment.id, position=position, job_id=admitted.job.id, cell=cell
                )
            )
            session.commit()
    except (admission.QueueUnavailable, admission.QueueFull):
        session.rollback()
        _withdraw(session, experiment.id)
        session.commit()
        raise
    session.refresh(experiment)
    return AdmittedExperiment(experiment, created_now=True)


def _same_grid(experiment: Experiment, sha: str) -> AdmittedExperiment:
    if experiment.grid_sha256 != sha:
        raise ExperimentKeyReused(experiment.id)
    return AdmittedExperiment(experiment, created_now=False)


def _withdraw(session: Session, experiment_id: str) -> None:
    """Take back a partly admitted experiment: its jobs as if never submitted (a job a worker
    already claimed is cancelled; its worker stops at the next heartbeat), then the experiment."""
    links = select(ExperimentJob.job_id).where(ExperimentJob.experiment_id == experiment_id)
    job_ids = list(session.scalars(links))
    session.execute(delete(ExperimentJob).where(ExperimentJob.experiment_id == experiment_id))
    for job_id in job_ids:
        if not jobs.withdraw(session, job_id):
            job = session.get(Job, job_id)
            if job is not None:
                jobs.cancel(session, job)
    session.execute(delete(Experiment).where(Experiment.id == experiment_id))


def experiment_by_idempotency_key(session: Session, key: str) -> Experiment | None:
    return session.scalars(select(Experiment).where(Experiment.idempotency_key == key)).one_or_none()


def get_experiment(session: Session, experiment_id: str) -> Experiment | None:
    return session.get(Experiment, experiment_id)


@dataclass(frozen=True)
class CellJob:
    """One cell of an experiment with its job's state now."""

    position: int
    cell: dict[str, Any]
    job_id: str
    status: JobStatus
    model_id: str | None
    error: str | None


def cell_jobs(session: Session, experiment_id: str) -> list[CellJob]:
    """The experiment's cells in grid order, each with its job's status, model and error."""
    query = (
        select(ExperimentJob.position, ExperimentJob.cell, Job.id, Job.status, Model.id, Job.error)
        .join(Job, Job.id == ExperimentJob.job_id)
        .outerjoin(Model, Model.job_id == Job.id)
        .where(ExperimentJob.experiment_id == experiment_id)
        .order_by(ExperimentJob.position)
    )
    return [
        CellJob(position, cell, job_id, JobStatus(status), model_id, error)
        for position, cell, job_id, status, model_id, error in session.execute(query)
    ]


def status_counts(cells: list[CellJob]) -> dict[str, int]:
    """How many of the cells' jobs are in each status (every status named, zeros too)."""
    counts = Counter(c.status for c in cells)
    return {s.value: counts.get(s, 0) for s in JobStatus}


@dataclass(frozen=True)
class Run:
    """A succeeded cell's result as its model holds it: what the grid's tables aggregate."""

    cell: dict[str, Any]
    spec: dict[str, Any]
    metrics: dict[str, Any]
    curve: dict[str, Any]


def finished_runs(session: Session, experiment_id: str) -> list[Run]:
    """The registered models of the experiment's succeeded cells, in grid order: from the
    database only (workers keep nothing on their disks that this needs)."""
    query = (
        select(ExperimentJob.cell, Model.spec, Model.metrics, Model.curve)
        .join(Model, Model.job_id == ExperimentJob.job_id)
        .where(ExperimentJob.experiment_id == experiment_id)
        .order_by(ExperimentJob.position)
    )
    return [Run(cell, spec, metrics, curve) for cell, spec, metrics, curve in session.execute(query)]


def stored_figure(session: Session, experiment_id: str, name: str, runs_sha256: str) -> bytes | None:
    """The figure's PNG as stored, if it was drawn from these runs; None if it was never drawn, or
    was drawn before a run that has since succeeded."""
    query = select(ExperimentFigure.png).where(
        ExperimentFigure.experiment_id == experiment_id,
        ExperimentFigure.name == name,
        ExperimentFigure.runs_sha256 == runs_sha256,
    )
    return session.scalars(query).one_or_none()


def store_figure(session: Session, experiment_id: str, name: str, runs_sha256: str, png: bytes) -> None:
    """Keep a figure drawn from these runs (in the caller's transaction), in place of one drawn
    from other runs."""
    session.merge(ExperimentFigure(experiment_id=experiment_id, name=name, runs_sha256=runs_sha256, png=png))
