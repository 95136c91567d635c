"""The paper's peers: Stable-Baselines3's SAC and DDPG (§VI), and SB3's PPO as the off-the-shelf
twin of ours, trained on the same ``HandEyeEnv`` instances with the same reward and action shaping.

``learn`` has the contract of :func:`services.learning.ppo.learn`: every ``report_every_steps``
env steps it hands the finished episodes to ``on_rollout(rollout, live_policy)`` as a
:class:`~services.learning.ppo.Rollout`, and stops when that returns False, so ``train(spec)`` keeps
one set of bookkeeping, stop rules, metrics and curves for every algorithm.

Defaults are Table 1 where a setting has a meaning for the algorithm (batch 2^6, learning rate
2^-14, gamma 0.99, memory 2^12, tau 2^-8, rollout 2^12 steps, 2^3 epochs, clip 0.2); the networks
are ours (three hidden layers of 128, Fig. 5; ReLU throughout, SB3's MLPs take one activation).
``sb3_defaults()`` gives the library's own values instead.

A saved policy is a torch file like ours: the SB3 policy's ``state_dict`` (tensors only), the
algorithm, its config and the spec, read back with ``weights_only=True``. SB3's own zip is not used
because its metadata is cloudpickle, which runs code when it is loaded.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Annotated, Any, Callable

import gymnasium as gym
import numpy as np
import torch
from pydantic import ConfigDict, Field
from stable_baselines3 import DDPG, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from services.learning.ppo import Rollout

# SB3 needs a total; training really ends when on_rollout says so (train's budgets).
_UNBOUNDED_STEPS = 1 << 40

_Pos = Annotated[int, Field(ge=1, le=1 << 24)]
_Rate = Annotated[float, Field(gt=0, le=1)]
_Unit = Annotated[float, Field(ge=0, le=1)]


@dataclass
class SACConfig:
    """SB3 SAC; the entropy coefficient is learned (SB3's "auto")."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    n_envs: Annotated[int, Field(ge=1, le=64)] = 1
    learning_rate: _Rate = 2**-14  # Table 1, actor and critic (SB3: 3e-4)
    buffer_size: _Pos = 1 << 12  # Table 1 "memory size" (SB3: 1e6)
    batch_size: _Pos = 64  # Table 1 (SB3: 256)
    tau: _Unit = 2**-8  # Table 1 target-network update (SB3: 0.005)
    gamma: _Unit = 0.99  # Table 1
    learning_starts: Annotated[int, Field(ge=0, le=1 << 24)] = 100  # SB3's default
    train_freq: _Pos = 1  # env steps between updates (SB3's default)
    gradient_steps: _Pos = 1  # updates each time (SB3's default)
    # Budgets, early stopping and cancellation are checked at each report. An update a step makes
    # these peers ~10x slower per step than our PPO, which reports every 2^12 steps; 2^9 keeps the
    # checks about as far apart in wall time, so a wall-time budget is not overrun by a minute.
    report_every_steps: Annotated[int, Field(ge=1, le=1 << 20)] = 512
    hidden: Annotated[int, Field(ge=1, le=1024)] = 128  # Fig. 5, as ours
    layers: Annotated[int, Field(ge=1, le=8)] = 3  # Fig. 5, as ours

    @classmethod
    def sb3_defaults(cls) -> "SACConfig":
        return cls(learning_rate=3e-4, buffer_size=1_000_000, batch_size=256, tau=0.005)


@dataclass
class DDPGConfig:
    """SB3 DDPG with Gaussian exploration noise on the action."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    n_envs: Annotated[int, Field(ge=1, le=64)] = 1
    learning_rate: _Rate = 2**-14  # Table 1, actor and critic (SB3: 1e-3)
    buffer_size: _Pos = 1 << 12  # Table 1 "memory size" (SB3: 1e6)
    batch_size: _Pos = 64  # Table 1 (SB3: 256)
    tau: _Unit = 2**-8  # Table 1 target-network update (SB3: 0.005)
    gamma: _Unit = 0.99  # Table 1
    # SB3's DDPG explores with no noise unless given some; 0.1 is the paper's omega (eq. 4).
    action_noise_std: Annotated[float, Field(ge=0, le=1)] = 0.1
    learning_starts: Annotated[int, Field(ge=0, le=1 << 24)] = 100
    train_freq: _Pos = 1
    gradient_steps: _Pos = 1
    report_every_steps: Annotated[int, Field(ge=1, le=1 << 20)] = 512  # as SAC's
    hidden: Annotated[int, Field(ge=1, le=1024)] = 128
    layers: Annotated[int, Field(ge=1, le=8)] = 3

    @classmethod
    def sb3_defaults(cls) -> "DDPGConfig":
        return cls(learning_rate=1e-3, buffer_size=1_000_000, batch_size=256, tau=0.005)


@dataclass
class SB3PPOConfig:
    """SB3 PPO. ``gae_lambda=1`` makes its advantage the paper's ``G_t - V(s_t)`` (eq. 11)."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    n_envs: Annotated[int, Field(ge=1, le=256)] = 16  # as ours
    n_steps: Annotated[int, Field(ge=1, le=1 << 16)] = 256  # x 16 envs = Table 1 target steps 2^12
    batch_size: Annotated[int, Field(ge=2, le=1 << 16)] = 64  # Table 1
    n_epochs: Annotated[int, Field(ge=1, le=100)] = 8  # Table 1 "repeated times" 2^3
    learning_rate: _Rate = 2**-14  # Table 1 (SB3: 3e-4)
    gamma: _Unit = 0.99  # Table 1
    clip_range: Annotated[float, Field(gt=0, le=1)] = 0.2  # Table 1
    gae_lambda: _Unit = 1.0  # SB3: 0.95
    report_every_steps: Annotated[int, Field(ge=1, le=1 << 20)] = 4096  # a rollout, as ours
    hidden: Annotated[int, Field(ge=1, le=1024)] = 128
    layers: Annotated[int, Field(ge=1, le=8)] = 3

    @classmethod
    def sb3_defaults(cls) -> "SB3PPOConfig":
        return cls(learning_rate=3e-4, gae_lambda=0.95)


@dataclass
class BaselineConfigs:
    """The spec's ``sb3`` field: one config per peer; only the one ``algorithm`` names is used."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    sac: SACConfig = field(default_factory=SACConfig)
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    ppo: SB3PPOConfig = field(default_factory=SB3PPOConfig)

    def for_algorithm(self, algorithm: str) -> SACConfig | DDPGConfig | SB3PPOConfig:
        return {"sac": self.sac, "ddpg": self.ddpg, "sb3-ppo": self.ppo}[algorithm]


_CLASSES: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "ddpg": DDPG, "sb3-ppo": PPO}
_CONFIGS: dict[str, type] = {"sac": SACConfig, "ddpg": DDPGConfig, "sb3-ppo": SB3PPOConfig}


class SB3Policy:
    """A trained SB3 policy with the spec it was trained for; the interface of ``ppo.Policy``.
    Inference is deterministic (SAC: the squashed mean; DDPG: the actor; PPO: the mean, clipped)."""

    def __init__(self, net: BasePolicy, spec: dict[str, Any], algorithm: str, config: dict[str, Any]):
        self.net, self.spec, self.algorithm, self.config = net, spec, algorithm, config

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Action(s) in [-1, 1] for one observation or a batch of them."""
        action, _ = self.net.predict(np.asarray(obs, dtype=np.float32), deterministic=True)
        return action

    def save(self, path) -> None:
        torch.save(
            {
                "format": "handeye-policy/1",
                "algorithm": self.algorithm,
                "spec": self.spec,
                "config": self.config,
                "shape": {
                    "n_obs": self.net.observation_space.shape[0],
                    "n_act": self.net.action_space.shape[0],
                },
                "state_dict": self.net.state_dict(),
            },
            path,
        )

    @classmethod
    def load(cls, path) -> "SB3Policy":
        blob = torch.load(path, map_location="cpu", weights_only=True)
        algorithm, config = blob["algorithm"], blob["config"]
        cfg = _CONFIGS[algorithm](**config)
        obs_space, act_space = _spaces(**blob["shape"])
        policy_class = _CLASSES[algorithm].policy_aliases["MlpPolicy"]
        kwargs = _policy_kwargs(algorithm, cfg)
        net = policy_class(obs_space, act_space, lambda _: 0.0, **kwargs)
        net.load_state_dict(blob["state_dict"])
        net.set_training_mode(False)
        return cls(net, blob["spec"], algorithm, config)


def learn(
    algorithm: str,
    envs: list[gym.Env],
    cfg: SACConfig | DDPGConfig | SB3PPOConfig,
    seed: int,
    on_rollout: Callable[[Rollout, SB3Policy], bool],
    spec: dict[str, Any] | None = None,
) -> SB3Policy:
    """Train SB3's ``algorithm`` on ``envs`` until ``on_rollout`` returns False."""
    torch.set_num_threads(1)
    vec_env = DummyVecEnv([lambda env=env: env for env in envs])
    model = _CLASSES[algorithm](
        "MlpPolicy", vec_env, seed=seed, device="cpu", verbose=0,
        **_algorithm_kwargs(algorithm, cfg, vec_env.action_space.shape[0]),
    )  # fmt: skip
    policy = SB3Policy(model.policy, spec or {}, algorithm, asdict(cfg))
    callback = _Bookkeeping(policy, on_rollout, cfg.report_every_steps)
    # log_interval=None: SB3 would otherwise clear its logged losses every few episodes.
    model.learn(_UNBOUNDED_STEPS, callback=callback, log_interval=None)
    policy.net.set_training_mode(False)
    return policy


class _Bookkeeping(BaseCallback):
    """Builds our per-episode records from SB3's step locals and calls ``on_rollout``."""

    def __init__(
        self, policy: SB3Policy, on_rollout: Callable[[Rollout, SB3Policy], bool], every_steps: int
    ):
        super().__init__()
        self.policy, self.on_rollout, self.every_steps = policy, on_rollout, every_steps

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self.ep_return, self.ep_length = np.zeros(n), np.zeros(n, dtype=int)
        self.episodes: list[dict[str, float]] = []
        self.steps_since, self.t0 = 0, time.perf_counter()

    def _on_step(self) -> bool:
        rewards, dones, infos = self.locals["rewards"], self.locals["dones"], self.locals["infos"]
        self.ep_return += rewards
        self.ep_length += 1
        for i in np.flatnonzero(dones):
            self.episodes.append(
                {
                    "return": float(self.ep_return[i]),
                    "steps": int(self.ep_length[i]),
                    "success": bool(infos[i]["success"]),
                    "final_error_m": float(infos[i]["ttd_m"]),
                }
            )
            self.ep_return[i], self.ep_length[i] = 0.0, 0
        self.steps_since += len(dones)
        if self.steps_since < self.every_steps:
            return True
        losses = {
            k.removeprefix("train/"): float(v)
            for k, v in self.model.logger.name_to_value.items()
            if k.startswith("train/")
        }
        rollout = Rollout(self.episodes, self.steps_since, time.perf_counter() - self.t0, losses)
        self.episodes, self.steps_since = [], 0
        keep_going = self.on_rollout(rollout, self.policy)
        self.t0 = time.perf_counter()
        return keep_going


def _spaces(n_obs: int, n_act: int) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """The env's spaces, rebuilt from their sizes (the env's own are these)."""
    obs = gym.spaces.Box(-np.inf, np.inf, (n_obs,), dtype=np.float32)
    return obs, gym.spaces.Box(-1.0, 1.0, (n_act,), dtype=np.float32)


def _policy_kwargs(algorithm: str, cfg) -> dict[str, Any]:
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
        return kwargs | {"n_steps": cfg.n_steps, "n_epochs": cfg.n_epochs,
                         "clip_range": cfg.clip_range, "gae_lambda": cfg.gae_lambda}  # fmt: skip
    kwargs |= {"buffer_size": cfg.buffer_size, "tau": cfg.tau, "learning_starts": cfg.learning_starts,
               "train_freq": cfg.train_freq, "gradient_steps": cfg.gradient_steps}  # fmt: skip
    if algorithm == "ddpg" and cfg.action_noise_std > 0:
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n_act), np.full(n_act, cfg.action_noise_std))
    return kwargs
