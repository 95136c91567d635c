"""The paper's grid through the queue: its cells as jobs, its report from the registry.

``handeye experiment`` runs a :class:`~services.learning.experiment.Grid` in one process; here
the same grid's cells become ordinary jobs (``POST /experiments``), any worker on any host runs
them, and the report is aggregated from the registered models' metrics and curves alone (the
database, never a worker's disk) by the very functions that write the in-process ``tables.md``
and figures (:func:`~services.learning.experiment.tables`, ``render_figure``). A figure is drawn
when first asked for and stored in the registry with the runs it was drawn from; later requests,
on any API replica, are served the stored PNG.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
from dataclasses import dataclass
from typing import Any

from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session

from services.learning.experiment import (
    FigureView,
    Grid,
    figure_views,
    grid_from_json,
    render_figure,
    result_row,
    tables,
    tables_markdown,
)
from services.registry.experiments import (
    CellJob,
    cell_jobs,
    finished_runs,
    status_counts,
    store_figure,
    stored_figure,
)
from services.registry.tables import FINAL_STATUSES, Experiment
from services.spec import JobSpec

log = logging.getLogger(__name__)


def cell_specs(grid: Grid) -> list[tuple[dict[str, Any], JobSpec]]:
    """Every cell of the grid with its job spec, in grid order; raises pydantic's
    ``ValidationError`` for a cell whose spec is invalid (``ValueError`` subclasses)."""
    return [(cell, grid.spec(cell)) for cell in grid.cells()]


def result_rows(session: Session, experiment_id: str) -> list[dict[str, Any]]:
    """The experiment's succeeded cells as the result rows the in-process grid writes."""
    return [result_row(r.cell, r.spec, r.metrics, r.curve) for r in finished_runs(session, experiment_id)]


@dataclass(frozen=True)
class Report:
    """An experiment now: its cells' jobs and, once every job has ended, the tables and the
    figures' names (None before)."""

    experiment: Experiment
    grid: Grid
    cells: list[CellJob]
    counts: dict[str, int]
    tables: dict[str, Any] | None
    tables_markdown: str | None
    figures: list[str] | None

    @property
    def finished(self) -> bool:
        return self.tables is not None


def _ended(experiment: Experiment, cells: list[CellJob]) -> bool:
    """Every cell admitted and every cell's job ended (succeeded, failed or cancelled)."""
    return len(cells) == experiment.cells and all(c.status in FINAL_STATUSES for c in cells)


def report(session: Session, experiment: Experiment) -> Report:
    """Progress of the experiment's jobs, and its Tables 2-4 (data and markdown) and figure names
    once the last job has ended (from the succeeded ones: a failed cell is a ``-`` in its table)."""
    cells = cell_jobs(session, experiment.id)
    table_data = markdown = figures = None
    if _ended(experiment, cells):
        rows = result_rows(session, experiment.id)
        table_data = _finite(tables(rows))
        markdown = tables_markdown(rows)
        figures = [view.name for view in figure_views(rows)]
    grid = grid_from_json(experiment.grid)
    return Report(experiment, grid, cells, status_counts(cells), table_data, markdown, figures)


class StillRunning(Exception):
    """The experiment has jobs that have not ended: its figures are not made yet."""

    def __init__(self, ended: int, total: int) -> None:
        super().__init__(f"{ended} of {total} jobs ended")
        self.ended, self.total = ended, total


class NoSuchFigure(LookupError):
    """The finished experiment has no figure of that name; ``names`` are the ones it has."""

    def __init__(self, names: list[str]) -> None:
        super().__init__(", ".join(names))
        self.names = names


# One figure drawn at a time in this process. Drawing is about 0.5 s of Python holding the GIL:
# two at once finish no sooner, but starve every other request's thread (/healthz took 1.3 s
# beside eight draws); and a request that waited here finds the figure the other one drew.
_DRAWING = threading.Lock()


def figure_png(session: Session, experiment: Experiment, name: str, store: Session) -> bytes:
    """The figure ``name`` (e.g. ``success_shaping_dass``) of a finished experiment as PNG: as
    stored, or drawn now from the registry's rows and stored through ``store`` (a writing session:
    ``session`` may be read-only). Raises :class:`StillRunning` or :class:`NoSuchFigure`."""
    experiment_id = experiment.id  # read now: the rollback below expires ``experiment``
    cells = cell_jobs(session, experiment_id)
    if not _ended(experiment, cells):
        raise StillRunning(sum(c.status in FINAL_STATUSES for c in cells), experiment.cells)
    ran = [c for c in cells if c.model_id is not None]
    # The figures are named by the runs' algorithms and shapings alone: no curve is read to refuse
    # a name.
    views: list[FigureView] = figure_views([c.cell for c in ran])
    view = next((v for v in views if v.name == name), None)
    if view is None:
        raise NoSuchFigure([v.name for v in views])
    runs = _runs_sha256(ran)
    png = stored_figure(session, experiment_id, name, runs)
    if png is not None:
        return png
    # Its connection back to the pool while this request waits to draw. It expires ``experiment``
    # too: from here on only ``experiment_id`` is read, so nothing is loaded again.
    session.rollback()
    with _DRAWING:
        png = stored_figure(session, experiment_id, name, runs)  # drawn while this one waited
        if png is None:
            png = render_figure(result_rows(session, experiment_id), view)
            _keep(store, experiment_id, name, runs, png)
    return png


def _runs_sha256(ran: list[CellJob]) -> str:
    """What a figure is drawn from: the succeeded cells' models (a model never changes)."""
    models = [[c.position, c.model_id] for c in ran]
    return hashlib.sha256(json.dumps(models).encode()).hexdigest()


def _keep(store: Session, experiment_id: str, name: str, runs: str, png: bytes) -> None:
    """Store a figure just drawn. The stored copy is a cache: a write that fails (SQLite's
    "database is locked", a dropped PostgreSQL connection) is logged and the PNG served all the
    same; the next request draws it again and tries to store it then."""
    try:
        store_figure(store, experiment_id, name, runs, png)
        store.commit()
    except IntegrityError:
        # Another API process stored this figure first (on PostgreSQL, both inserting): theirs is
        # kept, and drawn again by the next request if it was drawn from other runs.
        store.rollback()
    except SQLAlchemyError as exc:
        try:
            store.rollback()
        except SQLAlchemyError:  # a connection that is gone: the pool drops it
            pass
        # The driver's own error, not SQLAlchemy's text: that one holds the statement and its
        # parameters, the PNG's bytes among them.
        why = getattr(exc, "orig", None) or exc
        log.warning(
            "figure %s drawn but not stored, served all the same (drawn again when next asked for): %s: %s",
            name,
            type(why).__name__,
            " ".join(str(why).split())[:200],
            extra={"experiment_id": experiment_id},
        )


def _finite(value: Any) -> Any:
    """A JSON-ready copy: a mean over NaN metrics is NaN, which JSON (and PostgreSQL) cannot hold."""
    return json.loads(json.dumps(value), parse_constant=lambda _: None)
