"""The paper's actor-critic: clipped importance sampling (eqs. 5-7), returns and values (8)-(9),
advantage ``A_t = G_t - V(s_t)`` (11); GAE as an option. Actor and critic are three hidden layers
of 128 (ReLU, ReLU, Hardswish, Fig. 5); the actor has a Gaussian head with a state-independent,
learned log-std.

Rollouts are collected from several environments stepped in lock-step in this process (torch on
one thread: on two cores, several torch threads per process slow everything down).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal

from services.learning.configs import PPOConfig
from services.learning.episodes import episode_seeds, run_episodes
from services.learning.evaluation import held_out_targets
from services.learning.policy import (
    Episode,
    OnRollout,
    Policy,
    PolicyFile,
    Rollout,
    episode_record,
    read_policy_file,
    save_policy_file,
)
from services.spec import JobSpec
from services.task.env import HandEyeEnv

# "achieved" exploration probes the deterministic policy on this many episodes after every this
# many env steps of rollouts (~10 % more env steps)
PROBE_EPISODES = 64
PROBE_EVERY_ENV_STEPS = 4096
# A probe narrows the log-std by at most this (a halving of the std); widening is not limited. The
# probe's target std could be 7x narrower than the ceiling at the first probe: a narrowing that
# abrupt shrank the policy-gradient signal on the mean faster than the mean got precise, and
# nearly-converged policies fell apart (0.98 -> 0.1 on the stop rule's screen) and took 10-25k more
# env steps to come back (the slow half of the seeds).
MAX_LOG_STD_NARROWING = math.log(2.0)


def mlp(n_in: int, n_out: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(n_in, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.Hardswish(),
        nn.Linear(hidden, n_out),
    )


class ActorCritic(nn.Module):
    def __init__(self, n_obs: int, n_act: int, hidden: int = 128, log_std_init: float = -0.5):
        super().__init__()
        self.actor = mlp(n_obs, n_act, hidden)
        self.critic = mlp(n_obs, 1, hidden)
        self.log_std = nn.Parameter(torch.full((n_act,), float(log_std_init)))
        self.n_obs, self.n_act, self.hidden = n_obs, n_act, hidden

    def distribution(self, obs: torch.Tensor) -> Normal:
        return Normal(self.actor(obs), self.log_std.exp())

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)


class PPOPolicy:
    """A trained actor with the spec it was trained for, a :class:`services.learning.policy.Policy`.
    Inference is deterministic (the mean)."""

    def __init__(self, net: ActorCritic, spec: dict[str, Any], algorithm: str = "ppo"):
        self.net, self.spec, self.algorithm = net.eval(), spec, algorithm

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Action(s) in [-1, 1] for one observation or a batch of them."""
        mean = self.net.actor(torch.as_tensor(obs, dtype=torch.float32))
        return mean.clamp(-1.0, 1.0).numpy()

    def save(self, path: PolicyFile) -> None:
        shape = {"n_obs": self.net.n_obs, "n_act": self.net.n_act, "hidden": self.net.hidden}
        payload = {"shape": shape, "state_dict": self.net.state_dict()}
        save_policy_file(path, self.algorithm, self.spec, payload)

    @classmethod
    def load(cls, file: PolicyFile) -> PPOPolicy:
        """Our policy saved at ``file`` (``learners.load_policy`` reads any algorithm's)."""
        return cls.from_saved(read_policy_file(file))

    @classmethod
    def from_saved(cls, saved: dict[str, Any]) -> PPOPolicy:
        """The policy a read policy file holds."""
        net = ActorCritic(**saved["shape"])
        net.load_state_dict(saved["state_dict"])
        return cls(net, saved["spec"], saved["algorithm"])


from_saved = PPOPolicy.from_saved  # the loader of the learner table (services.learning.learners)


def learn(
    spec: JobSpec, envs: list[HandEyeEnv], on_rollout: OnRollout, init: Policy | None = None
) -> PPOPolicy:
    """Train ``spec.ppo`` on ``envs`` until ``on_rollout(rollout, live_policy)`` returns False;
    returns the policy, carrying the spec's JSON (the signature of every learner, see
    ``services.learning.learners``). Each round: collect a rollout, update on it, and, every few
    rounds with "achieved" exploration, probe the deterministic policy to set the next std.

    ``init`` warm-starts from a trained policy of ours (its actor and critic; its log-std when
    the config learns it or sets it by achievement): the run is a fine-tuning, so the
    learning-rate and log-std schedules start where they end (a wide std would throw away the
    precision the policy has)."""
    cfg, seed = spec.ppo, spec.seed
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    horizon = max(1, cfg.rollout_steps // len(envs))
    net = ActorCritic(
        envs[0].observation_space.shape[0], envs[0].action_space.shape[0], cfg.hidden, cfg.log_std_init
    )
    schedule_steps = 0  # env steps into the schedules
    if init is not None:
        if not isinstance(init, PPOPolicy):
            raise TypeError(f"a warm start needs a policy of ours (ppo), not an {init.algorithm!r} one")
        net.load_state_dict(init.net.state_dict())
        schedule_steps = max(cfg.learning_rate_decay_steps, cfg.log_std_decay_steps)
    net.log_std.requires_grad_(cfg.log_std_final is None)
    if cfg.log_std_final is not None and cfg.exploration == "achieved":
        # from scratch: the ceiling; warm-started: the std the policy ended with, within the bounds
        net.log_std.data.clamp_(cfg.log_std_final, cfg.log_std_init)
    optimiser = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate, eps=1e-5)
    policy = PPOPolicy(net, spec.model_dump(mode="json"))
    collector = RolloutCollector(envs, horizon, seed)
    probe = StdProbe(spec, envs[0], every_rollouts=max(1, PROBE_EVERY_ENV_STEPS // collector.steps))

    # The budget's wall time is a limit, not a checkpoint between rollouts: a rollout still
    # collecting when it runs out is cut there and reported without an update, and train() stops
    # on max_seconds (a 2^16-step rollout once ran 54 s past a 1 s budget).
    deadline_s = time.perf_counter() + spec.budget.max_seconds
    env_steps = 0
    while True:
        t0 = time.perf_counter()
        for group in optimiser.param_groups:
            group["lr"] = _learning_rate(cfg, schedule_steps + env_steps)
        if cfg.log_std_final is not None and cfg.exploration == "scheduled":
            frac = min(1.0, (schedule_steps + env_steps) / cfg.log_std_decay_steps)
            net.log_std.data.fill_(cfg.log_std_init + (cfg.log_std_final - cfg.log_std_init) * frac)
        episodes, steps = collector.collect(net, cfg.gamma, deadline_s)
        if steps < collector.steps:  # the budget ran out mid-rollout
            log_std = {"log_std": float(net.log_std.detach().mean())}
            on_rollout(Rollout(episodes, steps, time.perf_counter() - t0, log_std), policy)
            return policy
        stats = _update(net, optimiser, cfg, collector.batch(net, cfg))
        if cfg.log_std_final is not None and cfg.exploration == "achieved":
            stats |= probe.after_rollout(policy, net, cfg)
        env_steps += steps + int(stats.get("probe_env_steps", 0))
        rollout = Rollout(
            episodes, steps + int(stats.get("probe_env_steps", 0)), time.perf_counter() - t0, stats
        )
        if not on_rollout(rollout, policy):
            return policy


class RolloutCollector:
    """Steps the environments in lock-step, ``horizon`` steps each per rollout, with the live
    network's noisy actions, and keeps each environment's running episode across rollouts."""

    def __init__(self, envs: list[HandEyeEnv], horizon: int, seed: int):
        self.envs, self.horizon = envs, horizon
        n_env, n_obs, n_act = len(envs), envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
        self.steps = horizon * n_env  # env steps in a whole rollout
        self.obs = np.stack([env.reset(seed=seed * 1000 + i)[0] for i, env in enumerate(envs)])
        self.ep_return = np.zeros(n_env)
        self.ep_length = np.zeros(n_env, dtype=int)
        self.b_obs = np.zeros((horizon, n_env, n_obs), np.float32)
        self.b_act = np.zeros((horizon, n_env, n_act), np.float32)
        self.b_logp = np.zeros((horizon, n_env), np.float32)
        self.b_rew = np.zeros((horizon, n_env), np.float32)
        self.b_done = np.zeros((horizon, n_env), np.float32)
        self.b_val = np.zeros((horizon, n_env), np.float32)

    def collect(self, net: ActorCritic, gamma: float, deadline_s: float) -> tuple[list[Episode], int]:
        """One rollout into the buffers: the episodes that finished in it, and the env steps taken
        (fewer than ``self.steps`` if ``deadline_s`` came first)."""
        episodes: list[Episode] = []
        for t in range(self.horizon):
            if time.perf_counter() >= deadline_s:
                return episodes, t * len(self.envs)
            obs_t = torch.as_tensor(self.obs)
            with torch.no_grad():
                dist = net.distribution(obs_t)
                action = dist.sample()
                self.b_logp[t] = dist.log_prob(action).sum(-1).numpy()
                self.b_val[t] = net.value(obs_t).numpy()
            self.b_obs[t], self.b_act[t] = self.obs, action.numpy()
            truncated_obs = []
            for i, env in enumerate(self.envs):
                o, r, terminated, truncated, info = env.step(self.b_act[t, i])
                self.ep_return[i] += r
                self.ep_length[i] += 1
                self.b_rew[t, i] = r
                self.b_done[t, i] = terminated or truncated
                if terminated or truncated:
                    if truncated:  # a time limit, not a true end: bootstrap from the last state
                        truncated_obs.append((i, o))
                    episodes.append(episode_record(self.ep_return[i], self.ep_length[i], info))
                    self.ep_return[i], self.ep_length[i] = 0.0, 0
                    o, _ = env.reset()
                self.obs[i] = o
            if truncated_obs:
                idx, last = zip(*truncated_obs, strict=True)
                with torch.no_grad():
                    v_last = net.value(torch.as_tensor(np.stack(last))).numpy()
                bootstrap_truncated(self.b_rew[t], list(idx), v_last, gamma)
        return episodes, self.steps

    def batch(self, net: ActorCritic, cfg: PPOConfig) -> Batch:
        """The collected rollout, flat, with its returns and advantages."""
        with torch.no_grad():
            v_next = net.value(torch.as_tensor(self.obs)).numpy()
        ret, adv = returns_and_advantages(self.b_rew, self.b_done, self.b_val, v_next, cfg)

        n = self.steps
        return Batch(
            obs=torch.as_tensor(self.b_obs.reshape(n, -1)),
            act=torch.as_tensor(self.b_act.reshape(n, -1)),
            logp=torch.as_tensor(self.b_logp.reshape(n)),
            ret=torch.as_tensor(ret.reshape(n)),
            adv=torch.as_tensor(adv.reshape(n)),
            val=torch.as_tensor(self.b_val.reshape(n)),
        )


@dataclass(frozen=True)
class Batch:
    """One rollout, flattened over time and environments, as the update takes it."""

    obs: torch.Tensor
    act: torch.Tensor
    logp: torch.Tensor  # of the actions when they were taken
    ret: torch.Tensor
    adv: torch.Tensor
    val: torch.Tensor  # the critic's values when the actions were taken


class StdProbe:
    """ "achieved" exploration: every ``every_rollouts`` rollouts, the deterministic policy's median
    miss on targets of the training seed's own (never the validation or held-out ones) sets the
    std of the next rollouts."""

    def __init__(self, spec: JobSpec, env: HandEyeEnv, every_rollouts: int):
        self.spec, self.env, self.every = spec, env, every_rollouts
        self.seed = spec.seed + 7_919
        self.targets_m = held_out_targets(spec, PROBE_EPISODES, self.seed)
        self.rollouts = 0

    def after_rollout(self, policy: PPOPolicy, net: ActorCritic, cfg: PPOConfig) -> dict[str, float]:
        """Set the log-std if this rollout is a probe's; what it measured (nothing otherwise)."""
        self.rollouts += 1
        if self.rollouts % self.every:
            return {}
        probe = run_episodes(policy, self.spec, self.targets_m, episode_seeds(self.seed, PROBE_EPISODES))
        error_m = float(np.median([r["final_error_m"] for r in probe]))
        achieved = achieved_log_std(cfg, error_m, self.env)
        log_std = max(achieved, float(net.log_std.detach().mean()) - MAX_LOG_STD_NARROWING)
        net.log_std.data.fill_(log_std)  # the next rollout's
        return {
            "log_std": log_std,
            "probe_median_error_mm": error_m * 1000.0,
            "probe_env_steps": float(sum(r["steps"] for r in probe)),
        }


def achieved_log_std(cfg: PPOConfig, error_m: float, env: HandEyeEnv) -> float:
    """The log-std whose noise moves the tip by ``exploration_error_ratio`` x ``error_m`` (the
    deterministic policy's median miss; the noise's norm over the action's axes), within
    [log_std_final, log_std_init].

    Why the deterministic miss: noise much wider than what the mean still misses by drowns the
    reward's signal about that miss, and noise much narrower makes PPO's clipped steps of the mean
    small. An action unit moves the tip by the action function's gain at the miss's distance, so
    the std is in the units of the tier the episodes end in."""
    assert cfg.log_std_final is not None
    n_act = env.action_space.shape[0]
    std = cfg.exploration_error_ratio * error_m / (env.action_fn.scale_m(error_m) * math.sqrt(n_act))
    return float(np.clip(math.log(max(std, 1e-12)), cfg.log_std_final, cfg.log_std_init))


def _learning_rate(cfg: PPOConfig, env_steps: int) -> float:
    if cfg.learning_rate_decay_steps == 0:
        return cfg.learning_rate
    decay = min(1.0, env_steps / cfg.learning_rate_decay_steps)
    return cfg.learning_rate + (cfg.learning_rate_final - cfg.learning_rate) * decay


def bootstrap_truncated(rew_t: np.ndarray, envs: list[int], v_last: np.ndarray, gamma: float) -> None:
    """Episodes cut by the time limit are not over: their last reward gets the discounted value
    of the state they were cut in, so that a step marked done still carries the future. In place."""
    rew_t[envs] += gamma * v_last


def returns_and_advantages(rew, done, val, v_next, cfg: PPOConfig):
    """Generalised advantage estimation; "mc" is its lambda = 1 case, which telescopes to eq. (8)'s
    discounted return (bootstrapped at the rollout's end) minus the critic's value, eq. (11)."""
    lam = 1.0 if cfg.advantage == "mc" else cfg.gae_lambda
    horizon = rew.shape[0]
    adv = np.zeros_like(rew)
    last = np.zeros_like(v_next)
    for t in reversed(range(horizon)):
        nv = v_next if t == horizon - 1 else val[t + 1]
        delta = rew[t] + cfg.gamma * nv * (1.0 - done[t]) - val[t]
        last = delta + cfg.gamma * lam * (1.0 - done[t]) * last
        adv[t] = last
    return adv + val, adv


def clipped_surrogate_loss(ratio: torch.Tensor, adv: torch.Tensor, clip_ratio: float) -> torch.Tensor:
    """Eqs. (6)-(7), negated for a minimiser: the mean of the smaller of the importance-sampled
    and the clipped surrogate."""
    surrogate = torch.min(ratio * adv, ratio.clamp(1 - clip_ratio, 1 + clip_ratio) * adv)
    return -surrogate.mean()


def _update(
    net: ActorCritic, optimiser: torch.optim.Optimizer, cfg: PPOConfig, batch: Batch
) -> dict[str, float]:
    """``cfg.epochs`` passes of minibatch steps on the clipped surrogate, the value loss and the
    entropy bonus; the mean losses, and what CleanRL reports to judge an update: the approximate
    KL, the fraction of ratios the clip bound, and how much of the returns' variance the critic
    explained before the update."""
    n = batch.obs.shape[0]
    mb = min(cfg.minibatch_size, n)
    stats = {"policy_loss": 0.0, "value_loss": 0.0, "approx_kl": 0.0, "clip_fraction": 0.0}
    count = 0
    for _ in range(cfg.epochs):
        for idx in torch.randperm(n).split(mb):
            dist = net.distribution(batch.obs[idx])
            logp = dist.log_prob(batch.act[idx]).sum(-1)
            ratio = (logp - batch.logp[idx]).exp()
            a = batch.adv[idx]
            a = (a - a.mean()) / (a.std() + 1e-8) if len(idx) > 1 else a
            policy_loss = clipped_surrogate_loss(ratio, a, cfg.clip_ratio)
            value_loss = 0.5 * (net.value(batch.obs[idx]) - batch.ret[idx]).pow(2).mean()
            entropy = dist.entropy().sum(-1).mean()
            loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
            optimiser.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            optimiser.step()
            with torch.no_grad():
                stats["approx_kl"] += float(((ratio - 1) - (logp - batch.logp[idx])).mean())
                stats["clip_fraction"] += float(((ratio - 1.0).abs() > cfg.clip_ratio).float().mean())
            stats["policy_loss"] += policy_loss.item()
            stats["value_loss"] += value_loss.item()
            count += 1
    var_ret = float(batch.ret.var())
    explained = 1.0 - float((batch.ret - batch.val).var()) / var_ret if var_ret > 0 else float("nan")
    return {k: v / count for k, v in stats.items()} | {
        "explained_variance": explained,
        "log_std": float(net.log_std.detach().mean()),
    }
