"""The learners: one row per algorithm of ``services.spec.ALGORITHMS`` (a test holds the two
together), each the module that trains it (``learn``) and rebuilds its saved policy
(``from_saved``). Adding an algorithm is its module, its config in ``services.learning.configs``,
its name in the spec and a row here.

A row imports its module when it is asked for: training or loading one of SB3's peers imports
Stable-Baselines3, serving our PPO never does. The learners import ``policy`` (the interface) and
nothing imports them but this table, so there is no circle between the interface and its
implementations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from services.learning.policy import OnRollout, Policy, PolicyFile, read_policy_file
from services.spec import JobSpec
from services.task.env import HandEyeEnv


class Learner(Protocol):
    """A learner's module."""

    def learn(
        self, spec: JobSpec, envs: list[HandEyeEnv], on_rollout: OnRollout, init: Policy | None = None
    ) -> Policy:
        """Train the spec's algorithm on ``envs`` until ``on_rollout(rollout, live_policy)`` returns
        False, warm-started from ``init`` where the learner can; returns the policy."""
        ...

    def from_saved(self, saved: dict[str, Any]) -> Policy:
        """The policy a read policy file holds (:func:`read_policy_file`)."""
        ...


def _ours() -> Learner:
    from services.learning import ppo

    return ppo


def _stable_baselines3() -> Learner:
    from services.learning import baselines

    return baselines


LEARNERS: dict[str, Callable[[], Learner]] = {
    "ppo": _ours,
    "sac": _stable_baselines3,
    "ddpg": _stable_baselines3,
    "sb3-ppo": _stable_baselines3,
}


def learner(algorithm: str) -> Learner:
    return LEARNERS[algorithm]()


def load_policy(file: PolicyFile) -> Policy:
    """The policy saved at ``file`` (a path or a binary file object), whatever its algorithm."""
    saved = read_policy_file(file)
    return learner(saved["algorithm"]).from_saved(saved)
