"""The learner's maths on sequences computed by hand: discounted returns and ``G - V`` advantages
(eqs. 8, 11), GAE, a terminal inside the rollout, a time-limit truncation bootstrapped from the
value of the state it cut, an episode running past the rollout's end, and the clipped surrogate
(eqs. 6-7). Columns are environments: each is its own sequence."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.learning.configs import PPOConfig
from services.learning.ppo import bootstrap_truncated, clipped_surrogate_loss, returns_and_advantages

F = np.float32


def _cols(*columns) -> np.ndarray:
    return np.array(columns, dtype=F).T  # (horizon, n_env)


def test_mc_returns_with_a_terminal_and_a_rollout_boundary():
    cfg = PPOConfig(gamma=0.5, advantage="mc")
    rew = _cols([1, 2, 3], [1, 2, 3], [1, 2, 3])
    # env 0 ends at the last step; env 1 ends in the middle; env 2 runs on past the rollout.
    done = _cols([0, 0, 1], [0, 1, 0], [0, 0, 0])
    val = _cols([0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [1, 1, 1])
    v_next = np.array([10, 4, 4], F)
    ret, adv = returns_and_advantages(rew, done, val, v_next, cfg)
    expected = _cols(
        [1 + 0.5 * (2 + 0.5 * 3), 2 + 0.5 * 3, 3],  # no future after the terminal: v_next unused
        [1 + 0.5 * 2, 2, 3 + 0.5 * 4],  # a new episode starts after the terminal
        [1 + 0.5 * (2 + 0.5 * (3 + 0.5 * 4)), 2 + 0.5 * (3 + 0.5 * 4), 3 + 0.5 * 4],  # bootstrapped
    )
    np.testing.assert_allclose(ret, expected, rtol=1e-6)
    np.testing.assert_allclose(adv, expected - val, rtol=1e-6)


def test_a_truncated_episode_is_bootstrapped_from_the_state_it_was_cut_in():
    cfg = PPOConfig(gamma=0.5, advantage="mc")
    rew = _cols([1, 2, 3], [1, 2, 3])
    done = _cols([0, 1, 0], [0, 1, 0])  # both end at step 1; env 0 by the time limit
    bootstrap_truncated(rew[1], [0], np.array([6], F), cfg.gamma)
    assert rew[1].tolist() == [2 + 0.5 * 6, 2]
    ret, _ = returns_and_advantages(rew, done, np.zeros_like(rew), np.zeros(2, F), cfg)
    assert ret[:, 0].tolist() == [1 + 0.5 * 5, 5, 3]  # the cut episode keeps its future
    assert ret[:, 1].tolist() == [1 + 0.5 * 2, 2, 3]  # the finished one has none


def test_gae_advantages_and_returns():
    cfg = PPOConfig(gamma=0.5, gae_lambda=0.5, advantage="gae")
    rew = _cols([1, 1, 1], [1, 1, 1])
    done = _cols([0, 0, 0], [0, 1, 0])
    val = _cols([1, 2, 3], [1, 2, 3])
    v_next = np.array([4, 4], F)
    ret, adv = returns_and_advantages(rew, done, val, v_next, cfg)
    # env 0: deltas 1 + 0.5*2 - 1 = 1, 1 + 0.5*3 - 2 = 0.5, 1 + 0.5*4 - 3 = 0; A_t = d_t + 0.25 A_t+1
    # env 1: the terminal at step 1 drops the value after it and stops the sum there: d_1 = -1.
    expected_adv = _cols([1 + 0.25 * 0.5, 0.5, 0.0], [1 + 0.25 * -1, -1, 0.0])
    np.testing.assert_allclose(adv, expected_adv, rtol=1e-6)
    np.testing.assert_allclose(ret, expected_adv + val, rtol=1e-6)


def test_the_clipped_surrogate_takes_the_pessimistic_side():
    ratio = torch.tensor([0.5, 1.0, 1.5, 1.5])
    adv = torch.tensor([1.0, -1.0, 1.0, -1.0])
    # min(0.5, 0.8) = 0.5; min(-1, -1) = -1; min(1.5, 1.2) = 1.2; min(-1.5, -1.2) = -1.5
    loss = clipped_surrogate_loss(ratio, adv, clip_ratio=0.2)
    assert float(loss) == pytest.approx(-(0.5 - 1.0 + 1.2 - 1.5) / 4)
