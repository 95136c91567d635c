"""``handeye experiment``: the paper's comparison as a grid of training runs, and its report.

The grid is algorithms x shaping {static, adaptive, dass} x dimension {1, 2, 3} x seeds. Every run
is ``train(spec)`` with the same budget (episodes and/or wall time) and no early stop, so mean
return, variance and accuracy are comparable across cells. Runs go in parallel over at most as
many processes as the machine has cores (spawned, one torch thread each). Each finished run is
appended to ``results.jsonl`` at once, with its full spec, metrics and learning curve; a run whose
spec is already there is not run again, so an interrupted experiment resumes where it stopped.

Outputs under ``--out``::

    results.jsonl        one row per run: cell, spec, metrics, curve
    runs/<cell>/policy.pt
    tables.md            Tables 2-4 in the paper's shape, from every row of results.jsonl
    figures/*.png        success per 20/50-episode window (Figs. 6-9, 11, 13), return (Figs. 10, 12)

The report is a function of result rows (:func:`result_row`) only: :func:`tables`,
:func:`tables_markdown` and :func:`render_figure` aggregate this file's rows here and the
registered models' rows when the grid ran through the queue (``services/experiments.py``,
``POST /experiments``), so both paths print the same tables for the same runs.
"""

from __future__ import annotations

import io
import json
import multiprocessing
import os
import textwrap
from collections import defaultdict
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.spec import ALGORITHMS, PAPER_TOLERANCE_M, JobSpec

SHAPINGS = ("static", "adaptive", "dass")
DIMENSIONS = (1, 2, 3)
RESULTS_FILE = "results.jsonl"


# The job spec fields a grid sets in every cell (Grid.spec), by path, each with the grid field it
# comes from; None: fixed, so that no run ends early and the cells compare.
KNOBS: dict[tuple[str, ...], str | None] = {
    ("algorithm",): "algorithms",
    ("dimension",): "dimensions",
    ("seed",): "seeds",
    ("shaping", "reward"): "shapings",
    ("shaping", "action"): "shapings",
    ("sim",): "sim",
    ("eval_episodes",): "eval_episodes",
    ("budget", "stop_at_success"): None,
    ("budget", "max_episodes"): "max_episodes",
    ("budget", "max_seconds"): "max_seconds",
}
# The grid's budget fields: a knob only when not None (None keeps the base spec's value).
BUDGETS = ("max_episodes", "max_seconds")
# The grid's lists, one value of each per cell: the cell's key for it.
_CELL_KNOBS = {"algorithms": "algorithm", "shapings": "shaping", "dimensions": "dimension", "seeds": "seed"}


@dataclass(frozen=True)
class Grid:
    """What to run. A budget of ``None`` keeps the base spec's value for it (else the job spec's
    default)."""

    algorithms: tuple[str, ...] = ALGORITHMS
    shapings: tuple[str, ...] = SHAPINGS
    dimensions: tuple[int, ...] = DIMENSIONS
    seeds: tuple[int, ...] = (0, 1, 2)
    max_episodes: int | None = None
    max_seconds: float | None = 600.0
    sim: str = "physics"
    eval_episodes: int = 1000
    base_spec: dict[str, Any] = field(default_factory=dict)  # any other JobSpec fields

    def cells(self) -> list[dict[str, Any]]:
        return [
            {"algorithm": a, "shaping": s, "dimension": d, "seed": seed}
            for d in self.dimensions
            for s in self.shapings
            for a in self.algorithms
            for seed in self.seeds
        ]

    def knobs(self) -> dict[tuple[str, ...], str | None]:
        """The job spec fields :meth:`spec` sets in every cell whatever the base spec holds, by
        path, each with the grid field it comes from (:data:`KNOBS`): all of them but a budget
        the grid leaves as None, which keeps the base spec's."""
        return {
            path: source
            for path, source in KNOBS.items()
            if source not in BUDGETS or getattr(self, source) is not None
        }

    def knob_value(self, source: str | None, cell: dict[str, Any]) -> Any:
        """What the knob from the grid field ``source`` (a value of :meth:`knobs`) is in ``cell``'s
        spec: the cell's own for the grid's lists, the grid's for the others."""
        if source is None:
            return None
        if source in _CELL_KNOBS:
            return cell[_CELL_KNOBS[source]]
        return getattr(self, source)

    def overridden(self) -> dict[tuple[str, ...], str | None]:
        """The base spec's knobs (see :meth:`knobs`) that :meth:`spec` sets to another value in
        some cell: values the grid would silently ignore. A knob the base spec sets to what every
        cell has anyway (``"sim": "kinematic"`` in a kinematic grid, ``"stop_at_success": null``)
        changes nothing and is not one of them."""
        cells = self.cells()
        return {
            path: source
            for path, source in self.knobs().items()
            if _holds(self.base_spec, path)
            and any(not _same(_at(self.base_spec, path), self.knob_value(source, cell)) for cell in cells)
        }

    def spec(self, cell: dict[str, Any]) -> JobSpec:
        """The job spec of one cell: the base spec with every knob (:meth:`knobs`) set, the
        cell's settings and the grid's budget, and the paper's tolerance unless it sets one."""
        raw = json.loads(json.dumps(self.base_spec))
        raw.setdefault("tolerance_m", PAPER_TOLERANCE_M)  # the paper's Tables 2-4 are at 5 mm
        for path, source in self.knobs().items():  # budget.stop_at_success: no run ends early
            *parents, last = path
            parent = raw
            for key in parents:
                parent = parent.setdefault(key, {})
            parent[last] = self.knob_value(source, cell)
        return JobSpec.model_validate(raw)


def _holds(raw: Any, path: tuple[str, ...]) -> bool:
    """Whether the JSON object ``raw`` has a value at ``path`` (null counts: it is sent)."""
    for key in path:
        if not isinstance(raw, dict) or key not in raw:
            return False
        raw = raw[key]
    return True


def _at(raw: Any, path: tuple[str, ...]) -> Any:
    """The value at ``path`` of the JSON object ``raw``, which :func:`_holds` it."""
    for key in path:
        raw = raw[key]
    return raw


def _same(sent: Any, set_by_grid: Any) -> bool:
    """Whether a base spec's value is the one the grid sets: equal, a boolean only to a boolean
    (``True == 1`` in Python; in a job spec true is no count)."""
    return sent == set_by_grid and isinstance(sent, bool) == isinstance(set_by_grid, bool)


# Small enough to finish in about 10-12 minutes on two cores; see docs/reproduction.md.
QUICK = Grid(seeds=(0,), max_seconds=30.0, sim="kinematic", eval_episodes=200)


def cell_key(cell: dict[str, Any]) -> str:
    return f"{cell['algorithm']}-{cell['shaping']}-{cell['dimension']}d-seed{cell['seed']}"


def read_results(out: Path) -> list[dict[str, Any]]:
    path = out / RESULTS_FILE
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def run_cell(cell: dict[str, Any], spec_json: dict[str, Any], out: str) -> dict[str, Any]:
    """Train one cell (in a worker process) and save its policy; returns its results row."""
    import torch

    from services.learning.training import train

    torch.set_num_threads(1)
    result = train(spec_json)
    run_dir = Path(out) / "runs" / cell_key(cell)
    run_dir.mkdir(parents=True, exist_ok=True)
    result.policy.save(run_dir / "policy.pt")
    return result_row(cell, spec_json, dict(result.metrics), result.curve)


def result_row(
    cell: dict[str, Any], spec_json: dict[str, Any], metrics: dict[str, Any], curve: dict[str, Any]
) -> dict[str, Any]:
    """One run's row, the unit the tables and figures aggregate: a ``results.jsonl`` line here, or
    a registered model's spec, metrics and curve when the grid ran through the queue."""
    return {"key": cell_key(cell), **cell, "spec": spec_json, "metrics": metrics, "curve": curve}


def grid_json(grid: Grid) -> dict[str, Any]:
    """The grid as JSON (tuples as lists): what an experiment stores and ``POST /experiments`` takes."""
    return json.loads(json.dumps(asdict(grid)))


def grid_from_json(raw: dict[str, Any]) -> Grid:
    """The inverse of :func:`grid_json`."""
    fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
    return Grid(**fields)


def run_grid(grid: Grid, out: Path, workers: int = 2, progress: bool = True) -> list[dict[str, Any]]:
    """Run every cell not yet in ``out/results.jsonl``, then write the tables and figures.
    Returns all rows of the results file."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    finished = {row["key"]: row["spec"] for row in read_results(out)}
    todo = []
    for cell in grid.cells():
        spec_json = grid.spec(cell).model_dump(mode="json")
        key = cell_key(cell)
        if key not in finished:
            todo.append((cell, spec_json))
        elif finished[key] != spec_json:
            raise FileExistsError(
                f"{out / RESULTS_FILE} already holds {key} with another spec (budget or settings "
                "changed); write this grid to another --out directory"
            )
    total = len(grid.cells())
    bar = tqdm(total=total, initial=total - len(todo), unit="run", disable=not progress)
    if todo:
        workers = max(1, min(workers, os.cpu_count() or 1, len(todo)))
        context = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked torch state
        with (
            ProcessPoolExecutor(workers, mp_context=context) as pool,
            (out / RESULTS_FILE).open("a") as results,
        ):
            futures = [pool.submit(run_cell, cell, spec, str(out)) for cell, spec in todo]
            for future in as_completed(futures):
                row = future.result()
                results.write(json.dumps(row) + "\n")
                results.flush()  # a finished run survives an interrupted experiment
                bar.set_postfix_str(f"{row['key']} success {row['metrics']['success_rate']:.2f}")
                bar.update()
    bar.close()
    rows = read_results(out)
    write_report(rows, out)
    return rows


# -- report -----------------------------------------------------------------------------------


def write_report(rows: list[dict[str, Any]], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "tables.md").write_text(tables_markdown(rows))
    plot_figures(rows, out / "figures")


def _groups(rows: Iterable[dict[str, Any]]) -> dict[tuple[str, str, int], list[dict[str, Any]]]:
    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["algorithm"], row["shaping"], row["dimension"])].append(row)
    return groups


def _present(rows, key: str, order: Iterable) -> list:
    seen = {row[key] for row in rows}
    return [v for v in order if v in seen]


def _stat(group: list[dict[str, Any]] | None, metric: str) -> dict[str, Any] | None:
    """Mean over seeds and the sample standard deviation (None for one seed); None: no run."""
    if not group:
        return None
    # float(): a metric stored as null (a non-finite number the registry's JSON cannot hold) is NaN.
    values = np.array([row["metrics"][metric] for row in group], float)
    sd = float(values.std(ddof=1)) if len(values) > 1 else None
    return {"mean": float(values.mean()), "sd": sd, "n": len(values)}


def _shown(stat: dict[str, Any] | None, digits: int) -> str:
    """A table cell: mean, with ± the standard deviation when there are several seeds."""
    if stat is None:
        return "-"
    if stat["sd"] is None:
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['sd']:.{digits}f}"


def _markdown(header: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in body]) + "\n"


# (metric, column label, digits). The paper's Table 2 has accuracy; Tables 3-4 return, variance and
# accuracy. Held-out success and the samples each run got (equal wall time is not equal samples)
# are ours.
TABLE2 = (("train_accuracy", "accuracy", 3), ("success_rate", "held-out success", 3))
TABLES34 = (
    ("mean_return", "mean return", 2),
    ("return_variance", "variance", 2),
    *TABLE2,
    ("episodes", "episodes", 0),
)


def _table(
    title: str, columns: list[tuple[str, int, str, str, str]], dimensions: list[int], groups: dict
) -> dict[str, Any]:
    """One table: a row per dimension, a column per (metric, digits, label, algorithm, shaping)."""
    header = ["target space"] + [label for _, _, label, _, _ in columns]
    values = [[_stat(groups.get((a, s, d)), m) for m, _, _, a, s in columns] for d in dimensions]
    body = [
        [f"{d}-D"] + [_shown(v, k) for v, (_, k, _, _, _) in zip(row, columns, strict=True)]
        for d, row in zip(dimensions, values, strict=True)
    ]
    metrics = [{"metric": m, "algorithm": a, "shaping": s} for m, _, _, a, s in columns]
    return {"title": title, "header": header, "body": body, "columns": metrics, "values": values}


def tables(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Tables 2-4 in the paper's shape from result rows (:func:`result_row`), as data: per
    dimension, mean training return, its variance and accuracy (success over all training
    episodes), plus held-out success, mean ± sd over seeds. Each table has its markdown cells
    (``header``, ``body``) and the numbers behind them (``values``: mean, sd, n per cell, or None).
    :func:`tables_markdown` renders it; ``GET /experiments/{id}`` answers it as JSON."""
    groups = _groups(rows)
    algorithms = _present(rows, "algorithm", ALGORITHMS)
    shapings = _present(rows, "shaping", SHAPINGS)
    dimensions = _present(rows, "dimension", DIMENSIONS)
    seeds = defaultdict(set)
    for row in rows:
        seeds[row["algorithm"]].add(row["seed"])
    budgets = sorted({json.dumps(row["spec"]["budget"], sort_keys=True) for row in rows})
    out = []
    for a in algorithms:  # Table 2: static ("old") against the shaped settings
        columns = [(m, k, f"{s} {label}", a, s) for m, label, k in TABLE2 for s in shapings]
        out.append(_table(f"Table 2 shape: {a}, accuracy by shaping", columns, dimensions, groups))
    for s in shapings:  # Tables 3 and 4: the algorithms side by side, one shaping
        columns = [(m, k, f"{label} {a}", a, s) for m, label, k in TABLES34 for a in algorithms]
        out.append(_table(f"Tables 3-4 shape: {s} shaping, by algorithm", columns, dimensions, groups))
    return {
        "runs": len(rows),
        "seeds": {a: sorted(seeds[a]) for a in algorithms},
        "budgets": [json.loads(b) for b in budgets],
        "tables": out,
    }


def tables_markdown(rows: list[dict[str, Any]]) -> str:
    """:func:`tables` as the markdown of ``tables.md``."""
    data = tables(rows)
    budgets = (json.dumps(b, sort_keys=True) for b in data["budgets"])
    parts = [
        "# Results\n",
        f"{data['runs']} runs. Seeds: "
        + "; ".join(f"{a}: {seeds}" for a, seeds in data["seeds"].items())
        + ". Budgets: "
        + ", ".join(f"`{b}`" for b in budgets)
        + ".\n",
        "Accuracy is the paper's: the success rate over all training episodes, from scratch. "
        "Held-out success is the trained policy's, deterministic, on the spec's held-out targets. "
        "Mean ± sample standard deviation over seeds.\n",
    ]
    for table in data["tables"]:
        parts.append(f"\n## {table['title']}\n")
        parts.append(_markdown(table["header"], table["body"]))
    return "".join(parts)


def _mean_curve(group: list[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray]:
    """The seeds' curve averaged window by window, over the windows all seeds reached."""
    n = min(len(row["curve"][key]) for row in group)
    x = np.array(group[0]["curve"]["episode"][:n])
    return x, np.mean([row["curve"][key][:n] for row in group], axis=0)


@dataclass(frozen=True)
class FigureView:
    """One figure of the report: ``metric`` per window for ``fixed`` = ``value`` (a shaping or an
    algorithm), one line per value of the other, one panel per dimension."""

    metric: str  # success_rate or mean_return
    fixed: str  # "shaping" or "algorithm"
    value: str
    lines: tuple[str, ...]

    @property
    def name(self) -> str:
        """The file's stem, e.g. ``success_shaping_dass``."""
        return f"{'success' if self.metric == 'success_rate' else 'return'}_{self.fixed}_{self.value}"

    def cell(self, line: str) -> tuple[str, str]:
        """(algorithm, shaping) of one line."""
        return (line, self.value) if self.fixed == "shaping" else (self.value, line)


def figure_views(rows: list[dict[str, Any]]) -> list[FigureView]:
    """Per shaping, the algorithms side by side; per algorithm, the shapings side by side; for
    success per window (raw and smoothed) and for mean return per window. Only the rows'
    ``algorithm`` and ``shaping`` are read: the runs' cells name the same figures."""
    algorithms = tuple(_present(rows, "algorithm", ALGORITHMS))
    shapings = tuple(_present(rows, "shaping", SHAPINGS))
    views = [("shaping", s, algorithms) for s in shapings] + [("algorithm", a, shapings) for a in algorithms]
    return [
        FigureView(metric, fixed, value, lines)
        for fixed, value, lines in views
        for metric in ("success_rate", "mean_return")
    ]


def render_figure(rows: list[dict[str, Any]], view: FigureView) -> bytes:
    """One figure as PNG bytes. Matplotlib's object API, not pyplot: pyplot's global state is not
    safe in a server's request threads, and nothing here needs a window."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    groups = _groups(rows)
    dimensions = _present(rows, "dimension", DIMENSIONS)
    # 7 names take tab10's first 7 colours: strict=False on purpose.
    colours = dict(zip(ALGORITHMS + SHAPINGS, matplotlib.color_sequences["tab10"], strict=False))
    metric = view.metric
    fig = Figure(figsize=(5 * len(dimensions), 4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(dimensions), squeeze=False)
    for ax, d in zip(axes[0], dimensions, strict=True):
        for line in view.lines:
            group = groups.get((*view.cell(line), d))
            if not group:
                continue
            x, raw = _mean_curve(group, metric)
            _, smooth = _mean_curve(group, f"{metric}_smoothed")
            ax.plot(x, raw, color=colours[line], lw=0.7, alpha=0.35)
            marker = "o" if len(x) == 1 else None  # one window is a point, which a line cannot show
            ax.plot(x, smooth, color=colours[line], lw=2, marker=marker, label=f"{line} (n={len(group)})")
        window = 50 if d == 3 else 20
        ax.set_title(f"{d}-D target space")
        ax.set_xlabel("training episode")
        ylabel = "success rate" if metric == "success_rate" else "mean return"
        ax.set_ylabel(f"{ylabel} per {window} episodes")
        if metric == "success_rate":
            ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    what = "average success" if metric == "success_rate" else "average return"
    title = f"{what} per window (thin) and smoothed (thick), {view.fixed} {view.value}; mean over seeds"
    # wrapped to the figure's width: one panel (a 1-D-only grid) is 5 inches, too narrow for one line
    fig.suptitle("\n".join(textwrap.wrap(title, width=45 * len(dimensions))))
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=100)
    return png.getvalue()


def plot_figures(rows: list[dict[str, Any]], directory: Path) -> list[Path]:
    """Every figure of :func:`figure_views` as ``directory/<name>.png``."""
    directory.mkdir(parents=True, exist_ok=True)
    figures = []
    for view in figure_views(rows):
        path = directory / f"{view.name}.png"
        path.write_bytes(render_figure(rows, view))
        figures.append(path)
    return figures
