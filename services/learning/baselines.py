"""The paper's peers: Stable-Baselines3's SAC and DDPG (§VI), and SB3's PPO as the off-the-shelf
twin of ours, trained on the same ``HandEyeEnv`` instances with the same reward and action shaping.

``learn`` has the signature and contract of :func:`services.learning.ppo.learn`: every
``report_every_steps`` env steps it hands the finished episodes to ``on_rollout(rollout,
live_policy)`` as a :class:`~services.learning.policy.Rollout`, and stops when that returns False,
so ``train(spec)`` keeps one set of bookkeeping, stop rules, metrics and curves for every algorithm.

Defaults are Table 1 where a setting has a meaning for the algorithm (batch 2^6, learning rate
2^-14, gamma 0.99, memory 2^12, tau 2^-8, rollout 2^12 steps, 2^3 epochs, clip 0.2); the networks
are ours (three hidden layers of 128, Fig. 5; ReLU throughout, SB3's MLPs take one activation).
``sb3_defaults()`` gives the library's own values instead.

A saved policy is a policy file like ours (:func:`services.learning.policy.save_policy_file`): the
SB3 policy's ``state_dict`` (tensors only), the algorithm, its config and the spec, read back with
``weights_only=True``. SB3's own zip is not used because its metadata is cloudpickle, which runs
code when it is loaded.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DDPG, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from services.learning.configs import DDPGConfig, SACConfig, SB3Config, SB3PPOConfig
from services.learning.policy import (
    Episode,
    OnRollout,
    Policy,
    PolicyFile,
    Rollout,
    episode_record,
    save_policy_file,
)
from services.spec import JobSpec
from services.task.env import HandEyeEnv

# SB3 needs a total; training really ends when on_rollout says so (train's budgets).
_UNBOUNDED_STEPS = 1 << 40


def _width(space: gym.Space) -> int:
    """The length of a flat (Box) space, as the environment declares its observations and actions."""
    if space.shape is None:
        raise TypeError(f"{space} has no shape")
    return space.shape[0]


def _returning(env: HandEyeEnv) -> Callable[[], gym.Env]:
    """The env factory DummyVecEnv wants, for an env that exists already."""
    return lambda: env


_CLASSES: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "ddpg": DDPG, "sb3-ppo": PPO}
_CONFIGS: dict[str, type[SB3Config]] = {
    "sac": SACConfig,
    "ddpg": DDPGConfig,
    "sb3-ppo": SB3PPOConfig,
}


class SB3Policy:
    """A trained SB3 policy with the spec it was trained for, a
    :class:`services.learning.policy.Policy`. Inference is deterministic (SAC: the squashed mean; DDPG:
    the actor; PPO: the mean, clipped)."""

    def __init__(self, net: BasePolicy, spec: dict[str, Any], algorithm: str, config: dict[str, Any]):
        self.net, self.spec, self.algorithm, self.config = net, spec, algorithm, config

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Action(s) in [-1, 1] for one observation or a batch of them."""
        action, _ = self.net.predict(np.asarray(obs, dtype=np.float32), deterministic=True)
        return action

    def save(self, path: PolicyFile) -> None:
        n_obs, n_act = _width(self.net.observation_space), _width(self.net.action_space)
        shape = {"n_obs": n_obs, "n_act": n_act}
        payload = {"config": self.config, "shape": shape, "state_dict": self.net.state_dict()}
        save_policy_file(path, self.algorithm, self.spec, payload)

    @classmethod
    def from_saved(cls, saved: dict[str, Any]) -> SB3Policy:
        """The policy a read policy file holds (``learners.load_policy`` reads the file)."""
        algorithm, config = saved["algorithm"], saved["config"]
        cfg = _CONFIGS[algorithm](**config)
        obs_space, act_space = _spaces(**saved["shape"])
        policy_class = _CLASSES[algorithm].policy_aliases["MlpPolicy"]
        kwargs = _policy_kwargs(algorithm, cfg)
        net = policy_class(obs_space, act_space, lambda _: 0.0, **kwargs)
        net.load_state_dict(saved["state_dict"])
        net.set_training_mode(False)
        return cls(net, saved["spec"], algorithm, config)


from_saved = SB3Policy.from_saved  # the loader of the learner table (services.learning.learners)


def learn(
    spec: JobSpec, envs: list[HandEyeEnv], on_rollout: OnRollout, init: Policy | None = None
) -> SB3Policy:
    """Train SB3's ``spec.algorithm`` with ``spec.sb3``'s config on ``envs`` until ``on_rollout``
    returns False. There is no warm start for the peers (``init`` must be None)."""
    if init is not None:
        raise ValueError(f"warm start is for algorithm 'ppo' (ours), not {spec.algorithm!r}")
    algorithm, cfg, seed = spec.algorithm, spec.sb3.for_algorithm(spec.algorithm), spec.seed
    torch.set_num_threads(1)
    vec_env = DummyVecEnv([_returning(env) for env in envs])
    model = _CLASSES[algorithm](
        "MlpPolicy",
        vec_env,
        seed=seed,
        device="cpu",
        verbose=0,
        **_algorithm_kwargs(algorithm, cfg, _width(vec_env.action_space)),
    )
    policy = SB3Policy(model.policy, spec.model_dump(mode="json"), algorithm, asdict(cfg))
    callback = _Bookkeeping(policy, on_rollout, cfg.report_every_steps, spec.budget.max_seconds)
    # log_interval=None: SB3 would otherwise clear its logged losses every few episodes.
    # SB3's learners test log_interval for None, though they annotate it int.
    model.learn(_UNBOUNDED_STEPS, callback=callback, log_interval=None)  # type: ignore[arg-type]
    policy.net.set_training_mode(False)
    return policy


class _Bookkeeping(BaseCallback):
    """Builds our per-episode records from SB3's step locals and calls ``on_rollout``.

    Reports are made when SB3 starts collecting again, that is after it has updated on what it
    collected: the stop rule then judges the policy those steps trained, as it does ours."""

    def __init__(self, policy: SB3Policy, on_rollout: OnRollout, every_steps: int, max_seconds: float):
        super().__init__()
        self.policy, self.on_rollout, self.every_steps = policy, on_rollout, every_steps
        self.max_seconds = max_seconds

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self.ep_return, self.ep_length = np.zeros(n), np.zeros(n, dtype=int)
        self.episodes: list[Episode] = []
        self.steps_since, self.t0 = 0, time.perf_counter()
        self.keep_going = True
        # The budget's wall time is a limit: checked every step, not only at each report.
        self.deadline_s = self.t0 + self.max_seconds

    def _on_rollout_start(self) -> None:
        if self.steps_since >= self.every_steps:
            self._report()

    def _on_step(self) -> bool:
        rewards, dones, infos = self.locals["rewards"], self.locals["dones"], self.locals["infos"]
        self.ep_return += rewards
        self.ep_length += 1
        for i in np.flatnonzero(dones):
            self.episodes.append(episode_record(self.ep_return[i], self.ep_length[i], infos[i]))
            self.ep_return[i], self.ep_length[i] = 0.0, 0
        self.steps_since += len(dones)
        if time.perf_counter() >= self.deadline_s:
            self._report()
            return False
        return self.keep_going  # False: the last report asked to stop

    def _report(self) -> None:
        losses = {
            k.removeprefix("train/"): float(v)
            for k, v in self.model.logger.name_to_value.items()
            if k.startswith("train/")
        }
        rollout = Rollout(self.episodes, self.steps_since, time.perf_counter() - self.t0, losses)
        self.episodes, self.steps_since = [], 0
        self.keep_going = self.on_rollout(rollout, self.policy)
        self.t0 = time.perf_counter()


def _spaces(n_obs: int, n_act: int) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """The env's spaces, rebuilt from their sizes (the env's own are these)."""
    obs = gym.spaces.Box(-np.inf, np.inf, (n_obs,), dtype=np.float32)
    return obs, gym.spaces.Box(-1.0, 1.0, (n_act,), dtype=np.float32)


def _policy_kwargs(algorithm: str, cfg: SB3Config) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"net_arch": [cfg.hidden] * cfg.layers, "activation_fn": nn.ReLU}
    if algorithm == "ddpg":
        kwargs["n_critics"] = 1  # what SB3's DDPG sets: one critic, no TD3 twin
    return kwargs


def _algorithm_kwargs(algorithm: str, cfg, n_act: int) -> dict[str, Any]:
    kwargs: dict[str, Any] = {
        "learning_rate": cfg.learning_rate,
        "gamma": cfg.gamma,
        "batch_size": cfg.batch_size,
        "policy_kwargs": _policy_kwargs(algorithm, cfg),
    }
    if algorithm == "sb3-ppo":
        return kwargs | {
            "n_steps": cfg.n_steps,
            "n_epochs": cfg.n_epochs,
            "clip_range": cfg.clip_range,
            "gae_lambda": cfg.gae_lambda,
        }
    kwargs |= {
        "buffer_size": cfg.buffer_size,
        "tau": cfg.tau,
        "learning_starts": cfg.learning_starts,
        "train_freq": cfg.train_freq,
        "gradient_steps": cfg.gradient_steps,
    }
    if algorithm == "ddpg" and cfg.action_noise_std > 0:
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n_act), np.full(n_act, cfg.action_noise_std))
    return kwargs
