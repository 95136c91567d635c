"""Bodies of ``/experiments``: the grid a client posts (the knobs of ``handeye experiment``) and
what ``GET /experiments/{id}`` answers. The grid itself is
:class:`services.learning.experiment.Grid`; :meth:`ExperimentIn.grid` resolves a body into one."""

from __future__ import annotations

from dataclasses import replace
from datetime import datetime
from typing import Annotated, Any, Literal

import annotated_types
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, field_validator
from pydantic.fields import FieldInfo

from services.learning.experiment import BUDGETS, KNOBS, QUICK, Grid
from services.registry.tables import JobStatus
from services.spec import Algorithm, Budget, JobSpec, ShapingKind


def _bounds(info: FieldInfo) -> dict[str, Any]:
    """A spec field's numeric bounds as ``Field`` keywords: a grid knob takes what the spec takes."""
    out: dict[str, Any] = {}
    for item in info.metadata:
        for kind, name in (
            (annotated_types.Ge, "ge"),
            (annotated_types.Gt, "gt"),
            (annotated_types.Le, "le"),
            (annotated_types.Lt, "lt"),
        ):
            if isinstance(item, kind):
                out[name] = getattr(item, name)
    return out


def _unique(values: list[Any] | None) -> list[Any] | None:
    if values is not None and len(set(values)) != len(values):
        raise ValueError("each value at most once (a repeated one would run the same cells twice)")
    return values


Seed = Annotated[StrictInt, Field(**_bounds(JobSpec.model_fields["seed"]))]
Dimension = Annotated[StrictInt, Field(**_bounds(JobSpec.model_fields["dimension"]))]


class ExperimentBudget(BaseModel):
    """Every run's budget; a field sent as null keeps the base spec's value (else the job spec's
    default), one left out the preset's (``quick``'s, else the full grid's)."""

    model_config = ConfigDict(extra="forbid")

    max_episodes: StrictInt | None = Field(None, **_bounds(Budget.model_fields["max_episodes"]))
    max_seconds: StrictFloat | None = Field(None, **_bounds(Budget.model_fields["max_seconds"]))


def _base_spec_description() -> str:
    """``base_spec``'s description, from the fields the grid sets (``KNOBS``): it cannot drift."""
    fixed = [".".join(path) for path, source in KNOBS.items() if source not in BUDGETS]
    budgets = [".".join(path) for path, source in KNOBS.items() if source in BUDGETS]
    return (
        "any other job spec fields, shared by every run (the body of POST /jobs). The grid sets "
        f"{', '.join(fixed)} in every cell, and {' and '.join(budgets)} unless the grid's budget "
        "sends it as null: base_spec may hold one of those only at the value the grid gives it in "
        "every cell, and a 422 names each other one"
    )


_BASE_SPEC = _base_spec_description()


class ExperimentIn(BaseModel):
    """A grid of training runs: algorithms × shapings × dimensions × seeds, one job each, every
    one with the same budget and no early stop. Fields left out take the preset's value: the
    full grid's (``handeye experiment``'s defaults), or with ``quick`` the quick grid's."""

    model_config = ConfigDict(extra="forbid")

    quick: StrictBool = Field(
        False, description="start from the quick preset (1 seed, 30 s a run, kinematic)"
    )
    algorithms: list[Algorithm] | None = Field(None, min_length=1)
    shapings: list[ShapingKind] | None = Field(None, min_length=1)
    dimensions: list[Dimension] | None = Field(None, min_length=1)
    seeds: list[Seed] | None = Field(None, min_length=1, max_length=1000)
    budget: ExperimentBudget | None = None
    sim: Literal["physics", "kinematic"] | None = None
    eval_episodes: StrictInt | None = Field(None, **_bounds(JobSpec.model_fields["eval_episodes"]))
    base_spec: dict[str, Any] | None = Field(None, description=_BASE_SPEC)

    _unique_lists = field_validator("algorithms", "shapings", "dimensions", "seeds")(_unique)

    def grid(self) -> Grid:
        """The grid this body names: the preset with every field the body sets."""
        grid = QUICK if self.quick else Grid()
        changes: dict[str, Any] = {
            name: tuple(getattr(self, name))
            for name in ("algorithms", "shapings", "dimensions", "seeds")
            if getattr(self, name) is not None
        }
        if self.sim is not None:
            changes["sim"] = self.sim
        if self.eval_episodes is not None:
            changes["eval_episodes"] = self.eval_episodes
        if self.budget is not None:
            changes |= {name: getattr(self.budget, name) for name in self.budget.model_fields_set}
        if self.base_spec is not None:
            changes["base_spec"] = self.base_spec
        return replace(grid, **changes)


def grid_body(grid: Grid) -> dict[str, Any]:
    """The body of ``POST /experiments`` for ``grid`` (what ``handeye experiment --queue`` posts):
    every field explicit, so the service runs exactly this grid."""
    return {
        "algorithms": list(grid.algorithms),
        "shapings": list(grid.shapings),
        "dimensions": list(grid.dimensions),
        "seeds": list(grid.seeds),
        "budget": {"max_episodes": grid.max_episodes, "max_seconds": grid.max_seconds},
        "sim": grid.sim,
        "eval_episodes": grid.eval_episodes,
        "base_spec": grid.base_spec,
    }


class ExperimentCreated(BaseModel):
    id: str
    cells: int = Field(description="runs in the grid: one job each")
    job_ids: list[str] = Field(description="the cells' jobs, in grid order (GET /jobs/{id})")


class ExperimentProgress(BaseModel):
    total: int
    queued: int
    running: int
    succeeded: int
    failed: int
    cancelled: int


class ExperimentCell(BaseModel):
    key: str = Field(description="algorithm-shaping-<d>d-seed<s>, as in results.jsonl")
    algorithm: str
    shaping: str
    dimension: int
    seed: int
    job_id: str
    status: JobStatus
    model_id: str | None
    error: str | None


class FigureLink(BaseModel):
    name: str
    url: str = Field(description="GET it for the PNG")


class ExperimentOut(BaseModel):
    id: str
    status: Literal["running", "finished"] = Field(
        description="finished once every cell's job has ended (succeeded, failed or cancelled)"
    )
    grid: dict[str, Any] = Field(description="the grid as resolved from the body (preset and fields)")
    created_at: datetime
    progress: ExperimentProgress
    cells: list[ExperimentCell]
    tables_markdown: str | None = Field(
        None, description="once finished: Tables 2-4, the tables.md of handeye experiment"
    )
    tables: dict[str, Any] | None = Field(
        None,
        description="once finished: the same tables as data (header, body, and per cell the mean, sd "
        "and n over seeds)",
    )
    figures: list[FigureLink] | None = Field(None, description="once finished: the learning-curve figures")
