"""Hyper-parameters of every learner: ours (:class:`PPOConfig`) and the Stable-Baselines3 peers'.

They are the job spec's ``ppo`` and ``sb3`` fields, so every process reads them: this module imports
neither torch nor Stable-Baselines3 (nor gymnasium), and the spec, the API and the shaping code load
without them. Fields are ``Annotated[..., Field(...)]`` on plain dataclasses, which pydantic
validates inside the spec (``__pydantic_config__`` forbids unknown keys; StrictInt and StrictFloat
refuse a JSON true or "4" where a number belongs).

Field names, defaults and their order are part of the service's contract: a job's spec JSON is
stored, hashed for idempotency and saved inside every policy file, so they are changed only on
purpose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

from pydantic import ConfigDict, Field, StrictFloat, StrictInt

_Pos = Annotated[StrictInt, Field(ge=1, le=1 << 24)]
_Rate = Annotated[StrictFloat, Field(gt=0, le=1)]
_Unit = Annotated[StrictFloat, Field(ge=0, le=1)]


@dataclass
class PPOConfig:
    """Hyper-parameters. Where ours differ from Table 1 the paper's value is in the comment;
    :meth:`table1` gives the paper's set exactly. Ours were chosen by measurement (BENCHMARKS.md)."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    n_envs: Annotated[StrictInt, Field(ge=1, le=256)] = 16  # environments stepped together
    # Table 1 "target steps": 2^12, all envs. An eighth of it updates the policy eight times as
    # often for the same optimiser steps per sample: 0.99 at 5 mm in ~4.8k env steps, where 2^10
    # took ~9.8k and 2^12 ~30k (2^8 was no better than 2^9; measured with 8 epochs).
    rollout_steps: Annotated[StrictInt, Field(ge=16, le=1 << 20)] = 512
    minibatch_size: Annotated[StrictInt, Field(ge=1, le=1 << 16)] = 256  # Table 1: 2^6
    # Table 1 "repeated times": 2^3. Half as many passes over each rollout halved the env steps to
    # the default job's stop rule (median 4.7k against 9.8k over 24 seeds, every policy >= 0.995
    # held-out): a smaller step of the policy per rollout lets the std, set by what the policy
    # achieves, follow it. 2 epochs scattered more (to 38k, one stop at 0.985), 3, 5, 6 and 16 did worse.
    epochs: Annotated[StrictInt, Field(ge=1, le=100)] = 4
    learning_rate: Annotated[StrictFloat, Field(gt=0, le=1)] = 1e-3  # Table 1: 2^-14, actor and critic
    # Linear decay to learning_rate_final over this many env steps (0: no decay), then constant:
    # a step count, not wall time, so the same spec and seed still give the same model.
    learning_rate_final: Annotated[StrictFloat, Field(gt=0, le=1)] = 1e-4
    learning_rate_decay_steps: Annotated[StrictInt, Field(ge=0, le=1 << 30)] = 150_000
    gamma: Annotated[StrictFloat, Field(ge=0, le=1)] = 0.9  # Table 1: 0.99
    clip_ratio: Annotated[StrictFloat, Field(gt=0, le=1)] = 0.2  # Table 1
    hidden: Annotated[StrictInt, Field(ge=1, le=1024)] = 128  # Fig. 5
    # The policy's std: a ceiling (the std at first, wide enough to find the mean: 1.0; 0.6 left
    # more seeds unconverged at the first probe, and 0.37 / 0.22 were 3-4x slower) ...
    log_std_init: Annotated[StrictFloat, Field(ge=-10, le=2)] = 0.0
    # ... and a floor (None: the log-std is a parameter PPO learns, from log_std_init).
    log_std_final: Annotated[StrictFloat, Field(ge=-10, le=2)] | None = -4.5
    # How the std moves between the two. "achieved": every 4,096 env steps the deterministic
    # policy is probed on 64 episodes of the training seed's own, and the std is set so that the
    # exploration noise moves the tip by exploration_error_ratio x the probe's median miss:
    # exploration narrows as fast as the policy gets precise, and no faster (a clock knows
    # neither). "scheduled": linearly over log_std_decay_steps env steps.
    exploration: Literal["achieved", "scheduled"] = "achieved"
    exploration_error_ratio: Annotated[StrictFloat, Field(gt=0, le=10)] = 1.5
    log_std_decay_steps: Annotated[StrictInt, Field(ge=1, le=1 << 30)] = 300_000
    # "mc" is eq. (11), G - V. GAE's lower-variance advantage keeps the policy gradient on the mean
    # above the noise once the std is narrow (12 seeds of the default job: median 4.6k env steps and
    # worst 14k with GAE, 5.4k and 30k with "mc", both with the std ceiling of 0.6).
    advantage: Literal["mc", "gae"] = "gae"
    gae_lambda: Annotated[StrictFloat, Field(ge=0, le=1)] = 0.95
    value_coef: Annotated[StrictFloat, Field(ge=0, le=100)] = 0.5
    entropy_coef: Annotated[StrictFloat, Field(ge=0, le=1)] = 0.0
    max_grad_norm: Annotated[StrictFloat, Field(gt=0, le=1000)] = 0.5

    @classmethod
    def table1(cls) -> PPOConfig:
        return cls(
            rollout_steps=4096,
            minibatch_size=64,
            epochs=8,
            learning_rate=2**-14,
            learning_rate_decay_steps=0,
            gamma=0.99,
            log_std_final=None,
        )


# SAC and DDPG share every setting but DDPG's action noise, which sits in the middle of DDPG's
# fields. A dataclass takes its bases' fields in reverse MRO order, so the bases are listed
# last-first: ``SACConfig(_OffPolicyUpdates, _OffPolicyReplay)`` has the replay fields, then the
# update fields, the order (so the JSON, key for key) the two configs have always had.


@dataclass
class _OffPolicyReplay:
    """The off-policy peers' replay and target settings: Table 1 where it has them."""

    n_envs: Annotated[StrictInt, Field(ge=1, le=64)] = 1
    learning_rate: _Rate = 2**-14  # Table 1, actor and critic (SB3: SAC 3e-4, DDPG 1e-3)
    buffer_size: _Pos = 1 << 12  # Table 1 "memory size" (SB3: 1e6)
    batch_size: _Pos = 64  # Table 1 (SB3: 256)
    tau: _Unit = 2**-8  # Table 1 target-network update (SB3: 0.005)
    gamma: _Unit = 0.99  # Table 1


@dataclass
class _OffPolicyUpdates:
    """The off-policy peers' update cadence (SB3's defaults), report interval and networks."""

    learning_starts: Annotated[StrictInt, Field(ge=0, le=1 << 24)] = 100  # SB3's default
    train_freq: _Pos = 1  # env steps between updates (SB3's default)
    gradient_steps: _Pos = 1  # updates each time (SB3's default)
    # Budgets, early stopping and cancellation are checked at each report. An update a step makes
    # these peers ~10x slower per step than our PPO; 2^9 keeps their checks a few seconds apart in
    # wall time, so a wall-time budget is not overrun by a minute.
    report_every_steps: Annotated[StrictInt, Field(ge=1, le=1 << 20)] = 512
    hidden: Annotated[StrictInt, Field(ge=1, le=1024)] = 128  # Fig. 5, as ours
    layers: Annotated[StrictInt, Field(ge=1, le=8)] = 3  # Fig. 5, as ours


@dataclass
class _ActionNoise:
    """DDPG's Gaussian exploration on the action."""

    # SB3's DDPG explores with no noise unless given some; 0.1 is the paper's omega (eq. 4).
    action_noise_std: Annotated[StrictFloat, Field(ge=0, le=1)] = 0.1


@dataclass
class SACConfig(_OffPolicyUpdates, _OffPolicyReplay):
    """SB3 SAC; the entropy coefficient is learned (SB3's "auto")."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    @classmethod
    def sb3_defaults(cls) -> SACConfig:
        return cls(learning_rate=3e-4, buffer_size=1_000_000, batch_size=256, tau=0.005)


@dataclass
class DDPGConfig(_OffPolicyUpdates, _ActionNoise, _OffPolicyReplay):
    """SB3 DDPG with Gaussian exploration noise on the action."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    @classmethod
    def sb3_defaults(cls) -> DDPGConfig:
        return cls(learning_rate=1e-3, buffer_size=1_000_000, batch_size=256, tau=0.005)


@dataclass
class SB3PPOConfig:
    """SB3 PPO. ``gae_lambda=1`` makes its advantage the paper's ``G_t - V(s_t)`` (eq. 11)."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    n_envs: Annotated[StrictInt, Field(ge=1, le=256)] = 16  # as ours
    n_steps: Annotated[StrictInt, Field(ge=1, le=1 << 16)] = 256  # x 16 envs = Table 1 target steps 2^12
    batch_size: Annotated[StrictInt, Field(ge=2, le=1 << 16)] = 64  # Table 1
    n_epochs: Annotated[StrictInt, Field(ge=1, le=100)] = 8  # Table 1 "repeated times" 2^3
    learning_rate: _Rate = 2**-14  # Table 1 (SB3: 3e-4)
    gamma: _Unit = 0.99  # Table 1
    clip_range: Annotated[StrictFloat, Field(gt=0, le=1)] = 0.2  # Table 1
    gae_lambda: _Unit = 1.0  # SB3: 0.95
    report_every_steps: Annotated[StrictInt, Field(ge=1, le=1 << 20)] = 4096  # Table 1's rollout
    hidden: Annotated[StrictInt, Field(ge=1, le=1024)] = 128
    layers: Annotated[StrictInt, Field(ge=1, le=8)] = 3

    @classmethod
    def sb3_defaults(cls) -> SB3PPOConfig:
        return cls(learning_rate=3e-4, gae_lambda=0.95)


SB3Config = SACConfig | DDPGConfig | SB3PPOConfig


@dataclass
class BaselineConfigs:
    """The spec's ``sb3`` field: one config per peer; only the one ``algorithm`` names is used."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    sac: SACConfig = field(default_factory=SACConfig)
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    ppo: SB3PPOConfig = field(default_factory=SB3PPOConfig)

    def for_algorithm(self, algorithm: str) -> SB3Config:
        configs: dict[str, SB3Config] = {"sac": self.sac, "ddpg": self.ddpg, "sb3-ppo": self.ppo}
        return configs[algorithm]
