"""The learner and the training loop: repeatability, persistence, metrics, the CLI."""

import inspect
import json
from typing import cast

import numpy as np
import pytest

from handeye import cli
from services.learning.learners import LEARNERS
from services.learning.policy import Episode
from services.learning.ppo import PPOPolicy
from services.learning.training import learning_curve, train
from services.spec import ALGORITHMS, JobSpec

TINY = {
    "dimension": 1,
    "sim": "kinematic",
    "budget": {"max_episodes": 200, "stop_at_success": None},
    "eval_episodes": 40,
    "ppo": {"n_envs": 4, "rollout_steps": 512},
}
TIMING = {"train_seconds", "eval_seconds", "env_steps_per_second"}


def _without_timing(metrics):
    return {k: v for k, v in metrics.items() if k not in TIMING}


def test_same_spec_and_seed_give_identical_results():
    a = train(TINY)
    b = train(TINY)
    assert _without_timing(a.metrics) == _without_timing(b.metrics)
    assert a.curve == b.curve
    c = train({**TINY, "seed": 1})
    assert _without_timing(c.metrics) != _without_timing(a.metrics)


def test_save_then_load_gives_identical_actions(tmp_path):
    result = train(TINY)
    result.policy.save(tmp_path / "policy.pt")
    loaded = PPOPolicy.load(tmp_path / "policy.pt")
    obs = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32)
    np.testing.assert_array_equal(result.policy.act(obs), loaded.act(obs))
    assert loaded.spec == result.policy.spec and loaded.spec["dimension"] == 1


def test_metrics_and_curves_are_consistent():
    result = train(TINY)
    m = result.metrics
    assert m["episodes"] >= 200 and m["stopped_by"] == "max_episodes"
    assert m["env_steps"] >= m["episodes"]
    assert 0.0 <= m["success_rate"] <= 1.0 and m["episodes_evaluated"] == 40
    assert m["median_error_mm"] <= m["p95_error_mm"]
    curve = result.curve
    assert curve["window"] == 20
    assert len(curve["success_rate"]) == m["episodes"] // 20
    assert curve["episode"][-1] == 20 * len(curve["success_rate"])


def test_learning_curve_windows_and_smoothing():
    # only what the curve reads: success and return
    episodes = cast(list[Episode], [{"success": i % 2 == 0, "return": float(i)} for i in range(100)])
    curve = learning_curve(episodes, 20)
    assert curve["success_rate"] == [0.5] * 5
    assert curve["mean_return"] == [9.5, 29.5, 49.5, 69.5, 89.5]
    assert curve["mean_return_smoothed"][1] == pytest.approx(19.5)


def test_cli_train_and_evaluate(tmp_path, capsys):
    spec = tmp_path / "job.json"
    spec.write_text(json.dumps(TINY))
    out = tmp_path / "run"
    assert cli.main(["train", "--spec", str(spec), "--out", str(out), "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in (
        "success_rate",
        "median_error_mm",
        "p95_error_mm",
        "train_seconds",
        "episodes",
        "env_steps",
        "mean_return",
        "return_variance",
    ):
        assert key in metrics
    assert (out / "policy.pt").exists() and (out / "curve.png").stat().st_size > 10_000
    capsys.readouterr()
    assert cli.main(["evaluate", "--model", str(out), "--episodes", "30", "--seed", "5"]) == 0
    printed = capsys.readouterr()
    last = json.loads(printed.out.strip().splitlines()[-1])
    assert last["episodes"] == 30
    assert "30/30" in printed.err and "episode" in printed.err  # the progress bar, on stderr
    assert {"success_rate", "median_error_mm", "p95_error_mm"} <= set(last)


def test_cli_reports_a_bad_spec_without_a_traceback(tmp_path, capsys):
    spec = tmp_path / "bad.json"
    spec.write_text(json.dumps({"dimension": 5}))
    assert cli.main(["train", "--spec", str(spec), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "dimension" in err and "less than or equal to 3" in err


def test_every_algorithm_of_the_spec_has_a_learner_and_no_other():
    assert tuple(LEARNERS) == ALGORITHMS
    signatures = {tuple(inspect.signature(row().learn).parameters) for row in LEARNERS.values()}
    assert signatures == {("spec", "envs", "on_rollout", "init")}


@pytest.mark.parametrize(
    ("algorithm", "settings"),
    [
        # One rollout is a minute or more of steps on any machine (this one steps ~23k a second).
        ("ppo", {"ppo": {"rollout_steps": 1 << 20}}),
        ("sac", {"sb3": {"sac": {"report_every_steps": 1 << 20}}}),  # one report, minutes of steps
    ],
)
def test_the_wall_time_budget_cuts_a_long_rollout_short(algorithm, settings):
    """Issue "Hardening", D2: budgets were checked between rollouts only, so a 1 s budget with a
    2^16-step rollout trained 54 s. Now the rollout stops where the budget runs out."""
    budget = {"max_seconds": 1.0, "max_episodes": 1 << 20, "stop_at_success": None}
    spec = {"dimension": 1, "sim": "kinematic", "algorithm": algorithm, "eval_episodes": 5, "budget": budget}
    spec |= settings
    metrics = train(spec).metrics
    assert metrics["stopped_by"] == "max_seconds"
    assert 0 < metrics["env_steps"] < (1 << 20) / 4, metrics["env_steps"]


def test_each_update_reports_its_clip_fraction_and_explained_variance():
    """What CleanRL reports to judge a PPO update, beside the losses: the fraction of ratios the
    clip bound (0 at the first minibatch, so below 1) and the critic's explained variance (at most
    1; a critic that learns explains more of the returns later than at first)."""
    from services.learning import ppo
    from services.task.env import HandEyeEnv

    spec = JobSpec.model_validate(TINY)
    stats: list[dict[str, float]] = []

    def on_rollout(rollout, _policy) -> bool:
        stats.append(rollout.losses)
        return len(stats) < 12

    ppo.learn(spec, [HandEyeEnv(spec) for _ in range(spec.ppo.n_envs)], on_rollout)
    assert len(stats) == 12
    for s in stats:
        assert 0.0 <= s["clip_fraction"] < 1.0 and s["explained_variance"] <= 1.0
        assert s["approx_kl"] >= 0.0 and np.isfinite(s["value_loss"])
    assert any(s["clip_fraction"] > 0 for s in stats)
    assert np.mean([s["explained_variance"] for s in stats[-4:]]) > np.mean(
        [s["explained_variance"] for s in stats[:2]]
    )
