"""`handeye experiment` on a reduced grid: its outputs come from its runs, and it resumes; the
job spec fields a grid sets in every cell are the ones its base spec may not set."""

import json
from dataclasses import replace
from typing import Any

import pytest

from handeye import cli
from services.learning.experiment import QUICK, Grid, cell_key, read_results, run_grid
from services.spec import PAPER_TOLERANCE_M, JobSpec

TINY = Grid(
    algorithms=("ppo", "ddpg"),
    shapings=("dass",),
    dimensions=(1,),
    seeds=(0,),
    max_episodes=20,
    sim="kinematic",
    eval_episodes=10,
    base_spec={"ppo": {"n_envs": 4, "rollout_steps": 256}, "sb3": {"ddpg": {"report_every_steps": 256}}},
)


@pytest.fixture(scope="module")
def grid_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    run_grid(TINY, out, workers=2, progress=False)
    return out


def test_one_row_per_cell_with_its_spec_and_policy(grid_out):
    rows = read_results(grid_out)
    assert sorted(r["key"] for r in rows) == sorted(cell_key(c) for c in TINY.cells())
    for row in rows:
        assert row["spec"]["algorithm"] == row["algorithm"]
        assert row["spec"]["shaping"]["reward"] == row["spec"]["shaping"]["action"] == "dass"
        assert row["spec"]["budget"]["max_episodes"] == 20
        assert row["spec"]["budget"]["stop_at_success"] is None
        assert row["metrics"]["episodes"] >= 20 and row["metrics"]["episodes_evaluated"] == 10
        assert len(row["curve"]["success_rate"]) == row["metrics"]["episodes"] // 20
        assert (grid_out / "runs" / row["key"] / "policy.pt").stat().st_size > 0


def test_tables_hold_the_runs_numbers(grid_out):
    tables = (grid_out / "tables.md").read_text()
    assert "Table 2 shape: ppo" in tables and "Tables 3-4 shape: dass shaping" in tables
    for row in read_results(grid_out):
        m = row["metrics"]
        assert f"mean return {row['algorithm']}" in tables
        for metric, digits in (("mean_return", 2), ("train_accuracy", 3), ("success_rate", 3)):
            assert f"{m[metric]:.{digits}f}" in tables


def test_figures_are_pngs(grid_out):
    names = {p.name for p in (grid_out / "figures").iterdir()}
    assert names == {
        "success_shaping_dass.png",
        "return_shaping_dass.png",
        "success_algorithm_ppo.png",
        "return_algorithm_ppo.png",
        "success_algorithm_ddpg.png",
        "return_algorithm_ddpg.png",
    }
    for name in names:
        data = (grid_out / "figures" / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 10_000


def test_resumes_without_rerunning_finished_cells(grid_out):
    before = read_results(grid_out)
    policy = grid_out / "runs" / before[0]["key"] / "policy.pt"
    policy.unlink()  # a re-run would write it again
    rows = run_grid(TINY, grid_out, progress=False)
    assert rows == before and not policy.exists()


def test_refuses_a_changed_budget_in_the_same_directory(grid_out, capsys):
    argv = [
        "experiment",
        "--out",
        str(grid_out),
        "--algorithms",
        "ppo",
        "--shapings",
        "dass",
        "--dimensions",
        "1",
        "--seeds",
        "0",
        "--max-episodes",
        "40",
        "--quiet",
    ]
    assert cli.main(argv) == 2
    assert "another spec" in capsys.readouterr().err
    assert len(read_results(grid_out)) == len(TINY.cells())
    json.loads((grid_out / "results.jsonl").read_text().splitlines()[0])


def _leaves(value: Any, path: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    """A JSON object's values by path, down to what is not an object."""
    if not isinstance(value, dict):
        return {path: value}
    return {p: v for key, item in value.items() for p, v in _leaves(item, (*path, key)).items()}


def test_a_grids_knobs_are_the_base_spec_fields_every_cell_replaces():
    """``Grid.knobs`` is what ``Grid.spec`` changes: with a base spec setting each of them to
    another value than the grid's, every field of a cell's spec is compared with the base spec's,
    and the ones that differ are the knobs, no more, no fewer (``tolerance_m`` aside: a default
    the base spec may set). POST /experiments refuses such a base spec on each of them
    (tests/api/test_experiments.py)."""
    knobs_set: dict[str, Any] = {
        "algorithm": "sac",
        "dimension": 3,
        "seed": 7,
        "shaping": {"reward": "dass", "action": "dass", "k": 2.0},
        "sim": "physics",
        "eval_episodes": 5,
        "budget": {"max_episodes": 7, "max_seconds": 5.0, "stop_at_success": 0.5},
    }
    # No cell has any of those values: every knob differs in every cell.
    grid = replace(
        QUICK,
        algorithms=("ppo", "ddpg"),
        shapings=("static", "adaptive"),
        dimensions=(1, 2),
        max_episodes=50,
        base_spec=knobs_set,
    )
    assert grid.overridden() == grid.knobs()
    base = _leaves(JobSpec.model_validate(knobs_set).model_dump(mode="json"))
    for cell in grid.cells():
        spec = _leaves(grid.spec(cell).model_dump(mode="json"))
        assert spec.keys() == base.keys()
        changed = {path for path in spec if spec[path] != base[path]} - {("tolerance_m",)}
        assert changed == set(grid.knobs()), cell
    assert spec[("shaping", "k")] == 2.0
    assert grid.spec(grid.cells()[0]).tolerance_m == PAPER_TOLERANCE_M  # the paper's, by default
    kept_tolerance = replace(grid, base_spec={"tolerance_m": 0.004})
    assert kept_tolerance.spec(grid.cells()[0]).tolerance_m == 0.004

    # A budget the grid leaves as None is the base spec's (quick's max_episodes): not a knob then.
    assert ("budget", "max_episodes") not in QUICK.knobs()
    kept = replace(QUICK, base_spec={"budget": {"max_episodes": 300}, "shaping": {"k": 2.0}})
    assert kept.overridden() == {}
    assert kept.spec(kept.cells()[0]).budget.max_episodes == 300


def test_a_knob_the_base_spec_sets_to_every_cells_value_is_not_overridden():
    """Only a value :meth:`Grid.spec` replaces in some cell is overridden: one every cell has
    anyway (the grid's sim, a null stop_at_success, 30 for 30.0 s) changes nothing."""
    same = {
        "sim": "kinematic",
        "eval_episodes": 200,
        "budget": {"stop_at_success": None, "max_seconds": 30},
        "dimension": 2,
        "shaping": {"reward": "dass"},
    }
    one = replace(QUICK, dimensions=(2,), shapings=("dass",), base_spec=same)
    assert one.overridden() == {}
    # The same base spec where a cell has another dimension or shaping: those two are overridden.
    several = replace(one, dimensions=(1, 2), shapings=("static", "dass"))
    assert several.overridden() == {("dimension",): "dimensions", ("shaping", "reward"): "shapings"}
    # true is no count, though True == 1 in Python
    assert replace(QUICK, eval_episodes=1, base_spec={"eval_episodes": True}).overridden() == {
        ("eval_episodes",): "eval_episodes"
    }
