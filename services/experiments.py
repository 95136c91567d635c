"""The paper's grid through the queue: its cells as jobs, its report from the registry.

``handeye experiment`` runs a :class:`~services.learning.experiment.Grid` in one process; here
the same grid's cells become ordinary jobs (``POST /experiments``), any worker on any host runs
them, and the report is aggregated from the registered models' metrics and curves alone (the
database, never a worker's disk) by the very functions that write the in-process ``tables.md``
and figures (:func:`~services.learning.experiment.tables`, ``render_figure``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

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
from services.registry.experiments import CellJob, cell_jobs, finished_runs, status_counts
from services.registry.tables import FINAL_STATUSES, Experiment
from services.spec import JobSpec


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


def figure_png(session: Session, experiment: Experiment, name: str) -> bytes:
    """The figure ``name`` (e.g. ``success_shaping_dass``) of a finished experiment as PNG,
    rendered on request from the registry's rows. Raises :class:`StillRunning` or
    :class:`NoSuchFigure`."""
    cells = cell_jobs(session, experiment.id)
    if not _ended(experiment, cells):
        raise StillRunning(sum(c.status in FINAL_STATUSES for c in cells), experiment.cells)
    rows = result_rows(session, experiment.id)
    views: list[FigureView] = figure_views(rows)
    view = next((v for v in views if v.name == name), None)
    if view is None:
        raise NoSuchFigure([v.name for v in views])
    return render_figure(rows, view)


def _finite(value: Any) -> Any:
    """A JSON-ready copy: a mean over NaN metrics is NaN, which JSON (and PostgreSQL) cannot hold."""
    return json.loads(json.dumps(value), parse_constant=lambda _: None)
