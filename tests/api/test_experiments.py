"""``/experiments`` in-process (no worker needed): the refusals name the field and what is allowed
(a base spec that sets a knob the grid sets too, to another value than every cell's), unknown ids
are 404, an Idempotency-Key returns its experiment, a running experiment has no figures yet, and a
finished one's figures are drawn once and served from the registry, or served all the same when
the registry cannot store them (its cells ended here as a worker ends them). The grid run through
the queue by real processes: tests/e2e/test_experiment_queue.py."""

from __future__ import annotations

import io
import logging
import sqlite3
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from api.deps import get_session
from services import experiments
from services.learning.policy import Episode
from services.learning.training import learning_curve
from services.registry import jobs
from services.registry.tables import ExperimentFigure, Job
from services.spec import JobSpec
from services.task.env import model_geometry
from tests.api.helpers import _app, assert_422
from tests.conftest import untrained_policy
from tests.grids import TINY, TINY_BODY


def test_refusals_name_the_field_and_what_is_allowed(client):
    def refused(body: dict) -> dict[str, str | None]:
        r = client.post("/experiments", json=body)
        assert r.status_code == 422, r.text
        return {d["field"]: d["allowed"] for d in r.json()["detail"]}

    assert "algorithms.0" in refused({"algorithms": ["a2c"]})
    assert refused({"dimensions": [4]}) == {"dimensions.0": "1 <= dimensions <= 3"}
    assert "seeds" in refused({"seeds": [0, 0]})
    assert "quik" in refused({"quik": True})
    assert refused({"quick": True, "budget": {"max_seconds": 0}}) == {
        "budget.max_seconds": "0 < max_seconds <= 604800"
    }
    # a job spec field of the base spec, with the spec's own bounds
    assert refused({"quick": True, "base_spec": {"tolerance_m": -1}}) == {
        "base_spec.tolerance_m": "0 < tolerance_m <= 0.1"
    }
    # the service's own ceilings, as POST /jobs applies them to every cell (tests: 200000 episodes)
    limits = refused({"quick": True, "budget": {"max_episodes": 300_000}})
    assert limits == {"budget.max_episodes": "max_episodes <= 200,000 (HANDEYE_MAX_EPISODES)"}
    quick = {"quick": True, "budget": {"max_episodes": 1000}}
    assert refused({**quick, "base_spec": {"warm_start": {"model_id": "0" * 32}}}) == {
        "base_spec.warm_start.model_id": None
    }
    # more cells than the queue holds (1000 by default) can never be admitted
    too_big = client.post("/experiments", json={"quick": True, "seeds": list(range(30))})
    assert too_big.status_code == 422 and "1080 cells" in too_big.json()["message"]


def test_unknown_ids_are_404_and_a_running_experiment_has_no_figures_yet(client):
    assert client.get("/experiments/" + "0" * 32).status_code == 404
    assert client.get(f"/experiments/{'0' * 32}/figures/success_shaping_dass.png").status_code == 404

    body = {**TINY_BODY, "shapings": ["dass"]}
    first = client.post("/experiments", json=body, headers={"Idempotency-Key": "exp-1"})
    assert first.status_code == 202, first.text
    again = client.post("/experiments", json=body, headers={"Idempotency-Key": "exp-1"})
    assert again.json() == first.json()  # the same experiment: no second job
    other = client.post("/experiments", json={**body, "seeds": [1]}, headers={"Idempotency-Key": "exp-1"})
    assert other.status_code == 422 and other.json()["detail"][0]["field"] == "idempotency-key"

    experiment_id = first.json()["id"]
    report = client.get(f"/experiments/{experiment_id}").json()
    assert report["status"] == "running" and report["progress"]["queued"] == 1
    assert report["cells"][0]["key"] == "ppo-dass-1d-seed0"
    assert client.get(f"/experiments/{experiment_id}/figures/success_shaping_dass.png").status_code == 409


def test_a_base_spec_that_sets_a_knob_of_the_grid_is_refused_on_that_field(client):
    r = client.post("/experiments", json={"quick": True, "dimensions": [1], "base_spec": {"dimension": 3}})
    error = assert_422(r, "base_spec.dimension", "from `dimensions`", "leave it out of base_spec")
    assert error["loc"] == ["body", "base_spec", "dimension"]

    every_knob = {
        "algorithm": "sac",
        "seed": 1,
        "shaping": {"reward": "static", "action": "static", "k": 2.0},
        "sim": "physics",
        "eval_episodes": 5,
        "budget": {"max_seconds": 5.0, "stop_at_success": 0.5, "max_episodes": 10},
    }
    r = client.post("/experiments", json={"quick": True, "base_spec": every_knob})
    assert r.status_code == 422, r.text
    errors = {e["field"]: e for e in r.json()["detail"]}
    # quick's max_episodes is None, so base_spec's is every cell's: that one is not overridden
    assert set(errors) == {
        "base_spec.algorithm",
        "base_spec.seed",
        "base_spec.shaping.reward",
        "base_spec.shaping.action",
        "base_spec.sim",
        "base_spec.eval_episodes",
        "base_spec.budget.max_seconds",
        "base_spec.budget.stop_at_success",
    }
    assert "`budget.max_seconds` (30.0 here)" in errors["base_spec.budget.max_seconds"]["msg"]
    assert "`budget.max_seconds`: null" in errors["base_spec.budget.max_seconds"]["allowed"]
    assert "from `shapings`" in errors["base_spec.shaping.reward"]["msg"]

    # Only a value that differs from the grid's in some cell is refused: a dimension of 1 is every
    # cell's in a 1-D grid, not in a 1-D and 2-D one; a whole job spec (a recipe's, piped) is
    # refused on the one field it holds at another value than the grid's.
    r = client.post("/experiments", json={**TINY_BODY, "dimensions": [1, 2], "base_spec": {"dimension": 1}})
    assert_422(r, "base_spec.dimension", "from `dimensions` ([1, 2] here)", "set `dimensions`")
    whole = client.get("/recipes/fixed-camera").json()
    paper = {"algorithms": ["ppo"], "shapings": ["dass"], "dimensions": [3], "seeds": [0]}
    r = client.post("/experiments", json={**paper, "base_spec": whole})
    assert r.status_code == 422, r.text
    assert [e["field"] for e in r.json()["detail"]] == ["base_spec.budget.stop_at_success"]
    assert "to null in every cell" in r.json()["detail"][0]["msg"]

    # A budget the grid sends as null is base_spec's; fields the grid does not set are kept.
    body = {
        **TINY_BODY,
        "budget": {"max_episodes": 20, "max_seconds": None},
        "base_spec": {**TINY.base_spec, "budget": {"max_seconds": 60.0}, "shaping": {"k": 2.0}},
    }
    created = client.post("/experiments", json=body)
    assert created.status_code == 202, created.text
    spec = client.get(f"/jobs/{created.json()['job_ids'][0]}").json()["spec"]
    assert spec["budget"]["max_seconds"] == 60.0 and spec["shaping"]["k"] == 2.0


def test_a_base_spec_knob_at_the_value_the_grid_sets_is_accepted(client):
    """Nothing of it would be ignored: every cell has that value anyway (issue 35, 5's review)."""
    quick = {"quick": True, "budget": {"max_episodes": 1000}}  # the tests' episode limit: 200,000
    for body in (
        {**quick, "base_spec": {"sim": "kinematic"}},
        {**quick, "base_spec": {"budget": {"stop_at_success": None, "max_seconds": 30}}},
        {
            **TINY_BODY,
            "shapings": ["dass"],
            "base_spec": {
                **TINY.base_spec,
                "algorithm": "ppo",
                "dimension": 1,
                "seed": 0,
                "shaping": {"reward": "dass", "action": "dass", "k": 2.0},
                "sim": "kinematic",
                "eval_episodes": 10,
                "budget": {"max_episodes": 20, "stop_at_success": None},
            },
        },
    ):
        created = client.post("/experiments", json=body)
        assert created.status_code == 202, (body, created.text)
    spec = client.get(f"/jobs/{created.json()['job_ids'][0]}").json()["spec"]
    assert spec["shaping"]["k"] == 2.0 and spec["budget"]["max_episodes"] == 20


def _registration(spec_json: dict, seed: int) -> jobs.Registration:
    """What a worker registers for a cell: a model with a learning curve (of made-up episodes,
    improving with noise) and its metrics."""
    rng = np.random.default_rng(seed)
    n = 400
    success = rng.random(n) < np.linspace(0.1, 0.9, n)
    episodes: list[Episode] = [
        {"return": float(r), "steps": 16, "success": bool(s), "final_error_m": 0.01, "unsettled_moves": 0}
        for s, r in zip(success, rng.normal(size=n), strict=True)
    ]
    spec = JobSpec.model_validate(spec_json)
    weights = io.BytesIO()
    untrained_policy(spec).save(weights)
    metrics = {
        "success_rate": float(success[-100:].mean()),
        "train_accuracy": float(success.mean()),
        "mean_return": 0.0,
        "return_variance": 1.0,
        "episodes": n,
        "median_error_mm": 3.0,
    }
    return jobs.Registration(
        algorithm=spec.algorithm,
        dimension=spec.dimension,
        spec=spec_json,
        metrics=metrics,
        curve=learning_curve(episodes, 20),
        geometry=model_geometry(spec),
        weights=weights.getvalue(),
        artifacts={},
        progress={},
    )


def _end_cells(client, created: dict, failed: tuple[int, ...] = ()) -> dict[str, int]:
    """End every cell's job as its worker would: succeeded with a model, or (the cells at the
    positions in ``failed``) failed. Returns each job's attempt."""
    attempts = {}
    with client.app.state.sessions() as session:
        for position, job_id in enumerate(created["job_ids"]):
            attempt = jobs.claim(session, job_id, "test-worker")
            assert attempt is not None
            if position in failed:
                assert jobs.fail(session, job_id, attempt, "the worker died")
            else:
                spec_json = session.get(Job, job_id).spec
                assert jobs.succeed(session, job_id, attempt, _registration(spec_json, position)) is not None
            session.commit()
            attempts[job_id] = attempt
    return attempts


@pytest.fixture
def draws(monkeypatch) -> list[str]:
    """The names of the figures drawn, in order (the real drawing, counted)."""
    drawn: list[str] = []
    render = experiments.render_figure

    def counted(rows, view):
        drawn.append(view.name)
        return render(rows, view)

    monkeypatch.setattr(experiments, "render_figure", counted)
    return drawn


@pytest.mark.parametrize("database", ["sqlite", "postgresql"])
def test_a_figure_is_drawn_once_and_then_served_from_the_registry(request, settings, draws, database):
    if database == "postgresql":
        settings = settings.model_copy(update={"database_url": request.getfixturevalue("pg_url")})
    with _app(settings) as client:
        created = client.post("/experiments", json=TINY_BODY).json()
        _end_cells(client, created)
        report = client.get(f"/experiments/{created['id']}").json()
        assert report["status"] == "finished" and draws == []  # the report draws nothing
        url = next(f["url"] for f in report["figures"] if f["name"] == "success_algorithm_ppo")

        answers = [client.get(url) for _ in range(4)]
        assert all(a.status_code == 200 and a.headers["content-type"] == "image/png" for a in answers)
        assert answers[0].content.startswith(b"\x89PNG") and len({a.content for a in answers}) == 1
        assert draws == ["success_algorithm_ppo"]
        # Another API process on the same database serves the stored figure: it draws nothing.
        with _app(settings) as replica:
            assert replica.get(url).content == answers[0].content
        assert draws == ["success_algorithm_ppo"]
        other = next(f["url"] for f in report["figures"] if f["name"] == "return_shaping_dass")
        assert client.get(other).status_code == 200 and client.get(other).status_code == 200
        assert draws == ["success_algorithm_ppo", "return_shaping_dass"]


def test_a_run_that_succeeds_after_its_job_was_failed_is_drawn_into_the_figure(client, draws):
    """A reaper may fail a job whose model is registered later (jobs.succeed): the experiment
    was finished without that run, and its figure is drawn again with it, once."""
    created = client.post("/experiments", json=TINY_BODY).json()  # cells: static, dass
    attempts = _end_cells(client, created, failed=(0,))
    url = f"/experiments/{created['id']}/figures/success_algorithm_ppo.png"
    without = client.get(url)
    assert without.status_code == 200 and draws == ["success_algorithm_ppo"]
    with client.app.state.sessions() as session:
        drawn_first = session.scalars(select(ExperimentFigure.drawn_at)).one()

    late = created["job_ids"][0]
    with client.app.state.sessions() as session:
        spec_json = session.get(Job, late).spec
        assert jobs.succeed(session, late, attempts[late], _registration(spec_json, 0)) is not None
        session.commit()
    with_it = [client.get(url) for _ in range(2)]
    assert with_it[0].content == with_it[1].content != without.content
    assert draws == ["success_algorithm_ppo"] * 2
    with client.app.state.sessions() as session:  # one row, replaced, dated when drawn again
        (figure,) = session.scalars(select(ExperimentFigure)).all()
        assert figure.png == with_it[0].content and figure.drawn_at > drawn_first


def test_a_figure_that_cannot_be_stored_is_served_all_the_same(client, draws, monkeypatch, caplog):
    """The stored copy is a cache: a write that fails for any reason (SQLite's "database is
    locked" here, a dropped PostgreSQL connection) is a warning, and the PNG drawn is the answer."""
    created = client.post("/experiments", json=TINY_BODY).json()
    _end_cells(client, created)

    def locked_store() -> Iterator[Session]:
        """The figure's writing session: a real one of the app's database, whose commit fails as
        a locked SQLite's does."""
        session = client.app.state.sessions()

        def commit() -> None:
            session.flush()  # the INSERT is sent; the COMMIT is what the lock refuses
            raise OperationalError("COMMIT", {}, sqlite3.OperationalError("database is locked"))

        session.commit = commit
        try:
            yield session
        finally:
            session.close()

    monkeypatch.setitem(client.app.dependency_overrides, get_session, locked_store)
    url = f"/experiments/{created['id']}/figures/success_shaping_dass.png"
    with caplog.at_level(logging.WARNING, logger="services.experiments"):
        answer = client.get(url)
    assert answer.status_code == 200, answer.text
    assert answer.headers["content-type"] == "image/png" and answer.content.startswith(b"\x89PNG")
    (warning,) = [r for r in caplog.records if r.name == "services.experiments"]
    assert "success_shaping_dass drawn but not stored" in warning.getMessage()
    assert "OperationalError: database is locked" in warning.getMessage()
    assert getattr(warning, "experiment_id", None) == created["id"]

    # Nothing was kept: the next request draws it again, and stores it once the database takes it.
    assert client.get(url).content == answer.content and draws == ["success_shaping_dass"] * 2
    monkeypatch.delitem(client.app.dependency_overrides, get_session)
    assert [client.get(url).status_code for _ in range(3)] == [200] * 3
    assert draws == ["success_shaping_dass"] * 3


def test_eight_concurrent_figure_requests_draw_once_and_healthz_answers_meanwhile(client, monkeypatch):
    """The draw is held until /healthz has answered: had the draw held up the event loop, or the
    threads and connections /healthz needs, the answer would come only once the draw gave up
    waiting, and the draw would record that it was not released."""
    created = client.post("/experiments", json=TINY_BODY).json()
    _end_cells(client, created)
    drawing, healthz_answered = threading.Event(), threading.Event()
    released: list[bool] = []
    render = experiments.render_figure

    def held(rows, view):
        drawing.set()
        released.append(healthz_answered.wait(timeout=120))
        return render(rows, view)

    monkeypatch.setattr(experiments, "render_figure", held)
    url = f"/experiments/{created['id']}/figures/success_shaping_dass.png"
    with ThreadPoolExecutor(8) as pool:
        figures = [pool.submit(client.get, url) for _ in range(8)]
        assert drawing.wait(timeout=120)
        health = client.get("/healthz")
        waiting = [not f.done() for f in figures]
        healthz_answered.set()
        answers = [f.result() for f in figures]
    assert health.status_code == 200, health.text
    assert all(waiting)  # every figure request was still in flight when /healthz answered
    assert released == [True]  # one draw for the eight, released by /healthz's answer
    assert all(a.status_code == 200 for a in answers) and len({a.content for a in answers}) == 1


def test_a_missing_figure_is_a_404_that_clips_the_name_and_says_what_there_is(client):
    long = "x" * 10_000
    unknown = client.get(f"/experiments/{long}/figures/success_shaping_dass.png")
    assert unknown.status_code == 404 and len(unknown.json()["detail"]) < 200
    assert unknown.json()["detail"] == f"no experiment with id {'x' * 64!r}... (10,000 characters)"

    created = client.post("/experiments", json=TINY_BODY).json()
    _end_cells(client, created)
    missing = client.get(f"/experiments/{created['id']}/figures/{long}.png")
    assert missing.status_code == 404
    detail = missing.json()["detail"]
    clipped = f"{'x' * 64!r}... (10,000 characters)"
    assert f"has no figure {clipped}; its figures are success_shaping_static," in detail
    assert len(detail) < 600 and detail.endswith("return_algorithm_ppo")

    none_ran = client.post("/experiments", json={**TINY_BODY, "seeds": [1]}).json()
    _end_cells(client, none_ran, failed=(0, 1))
    assert client.get(f"/experiments/{none_ran['id']}").json()["figures"] == []
    empty = client.get(f"/experiments/{none_ran['id']}/figures/success_shaping_dass.png")
    assert empty.status_code == 404
    assert empty.json()["detail"] == (
        f"experiment {none_ran['id']} has no figure 'success_shaping_dass': it has no figures, as "
        "none of its cells succeeded"
    )
