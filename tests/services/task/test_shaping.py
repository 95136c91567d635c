"""The shaping functions against values worked out by hand from the paper's equations."""

import numpy as np
import pytest
from pydantic import ValidationError

from services.spec import JobSpec, Shaping
from services.task.shaping import (
    ActionFunction,
    RewardFunction,
    dass_reward,
    progress_reward,
    static_reward,
    tier,
)

PAPER_TIERS = (0.173, 0.0866, 0.0433)
PAPER_DELTA = (10.0, 20.0, 40.0, 80.0)


@pytest.mark.parametrize(
    "ttd_m, expected",
    [(0.5, 0), (0.1731, 0), (0.173, 1), (0.1, 1), (0.0866, 2), (0.05, 2), (0.0433, 3), (0.001, 3), (0.0, 3)],
)
def test_tiers_follow_eq_14(ttd_m, expected):
    assert tier(ttd_m, PAPER_TIERS) == expected


def test_static_reward_is_eq_3_with_the_papers_values():
    assert static_reward(0.0051, 0.005, 0.0, 2.0) == 0.0
    assert static_reward(0.005, 0.005, 0.0, 2.0) == 2.0


def test_progress_reward_is_positive_when_closing_in():
    assert progress_reward(0.30, 0.20, 1.0) == pytest.approx(0.10)
    assert progress_reward(0.20, 0.30, 2.0) == pytest.approx(-0.20)


@pytest.mark.parametrize(
    "prev, now, expected",
    [
        (0.40, 0.20, 0.20 * 10),  # ends in tier 1 (TTD > 17.3 cm): delta_1 = 10
        (0.20, 0.10, 0.10 * 20),  # 8.66 < TTD <= 17.3 cm: delta_2 = 20
        (0.10, 0.05, 0.05 * 40),  # 4.33 < TTD <= 8.66 cm: delta_3 = 40
        (0.01, 0.004, 0.006 * 80),  # else: delta_4 = 80
    ],
)
def test_dass_reward_is_eq_16(prev, now, expected):
    assert dass_reward(prev, now, 1.0, PAPER_TIERS, PAPER_DELTA) == pytest.approx(expected)


def test_dass_reward_punishes_moving_away_at_the_new_tiers_gain():
    assert dass_reward(0.04, 0.05, 1.0, PAPER_TIERS, PAPER_DELTA) == pytest.approx(-0.01 * 40)


def test_reward_function_dispatches_on_the_spec():
    tol = 0.005
    assert RewardFunction(Shaping(reward="static"), tol)(0.1, 0.004) == 2.0
    assert RewardFunction(Shaping(reward="adaptive", k=3.0), tol)(0.1, 0.05) == pytest.approx(0.15)
    assert RewardFunction(Shaping(reward="dass"), tol)(0.1, 0.05) == pytest.approx(2.0)


def _action_fn(kind: str, **kw) -> ActionFunction:
    lo, hi = np.array([-0.5, 0.0, 0.2]), np.array([0.5, 0.6, 0.8])
    return ActionFunction(Shaping(action=kind, **kw), lo, hi, (0, 1, 2))


def test_dass_action_is_eq_17():
    fn = _action_fn("dass")
    p = np.array([0.0, 0.3, 0.5])
    rng = np.random.default_rng(0)
    a = np.array([1.0, -0.5, 0.2])
    for ttd, phi in [(0.5, 0.1), (0.1, 0.05), (0.05, 0.025), (0.01, 0.0125)]:
        np.testing.assert_allclose(fn.goal(a, p, ttd, rng), p + a * phi)
        assert fn.scale_m(ttd) == phi


def test_adaptive_action_is_eq_13_and_goals_stay_in_the_box():
    fn = _action_fn("adaptive", lambda_m=0.2)
    p = np.array([0.45, 0.3, 0.5])
    goal = fn.goal(np.array([1.0, 1.0, -1.0]), p, 0.3, np.random.default_rng(0))
    np.testing.assert_allclose(goal, [0.5, 0.5, 0.3])  # x clipped to the box's 0.5


def test_static_action_is_absolute_with_bounded_noise():
    fn = _action_fn("static", static_noise=0.0)
    goal = fn.goal(np.array([0.0, 1.0, -1.0]), np.zeros(3), 0.3, np.random.default_rng(0))
    np.testing.assert_allclose(goal, [0.0, 0.6, 0.2])
    noisy = _action_fn("static", static_noise=1.0)
    rng = np.random.default_rng(1)
    for _ in range(200):
        g = noisy.goal(np.zeros(3), np.zeros(3), 0.3, rng)
        assert np.all(np.abs(g - [0.0, 0.3, 0.5]) <= 0.1 * np.array([0.5, 0.3, 0.3]) + 1e-12)


@pytest.mark.parametrize(
    "shaping, field, fragment",
    [
        ({"thresholds_m": [0.1, 0.2, 0.05]}, "thresholds_m", "thresholds_m[1]=0.2"),
        ({"thresholds_m": [0.2, 0.1, -0.05]}, "thresholds_m", "thresholds_m[2]=-0.05"),
        ({"reward_gains": [10, 20, 15, 80]}, "reward_gains", "reward_gains[2]=15.0"),
        ({"action_gains_m": [0.1, 0.05, 0.06, 0.01]}, "action_gains_m", "action_gains_m[2]=0.06"),
    ],
)
def test_dass_rule_error_names_the_offending_value(shaping, field, fragment):
    with pytest.raises(ValidationError) as info:
        JobSpec.model_validate({"shaping": shaping})
    (err,) = info.value.errors()
    assert err["loc"] == ("shaping", field)
    assert fragment in err["msg"]
