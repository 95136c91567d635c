"""``train(spec)``: one calibration run, from a spec to a policy, its learning curves and metrics.

The learning curves are the paper's: success rate per window of 20 episodes (1-D, 2-D) or 50
(3-D, Figs. 6-9) with a moving-average smoothing, and mean return per window (Fig. 10). Training
stops at the first of: the episode budget, the wall-time budget, a caller's stop request, or
the stop rule: the deterministic policy (the one a job registers, not the noisy training episodes)
reaching ``budget.stop_at_success`` with a median final error within ``budget.stop_at_median_error_mm``
on ``VALIDATION_EPISODES`` validation targets (a seed of their own, never the held-out evaluation's;
with ``camera.randomise``, each with a placement of its own).

Every ``SCREEN_EVERY_ENV_STEPS`` the policy is screened on all of them at once in the kinematic
model (services/learning/kinematic_episodes.py: the arm at its joint goals, a few dozen ms for the
300), and a passing screen is confirmed on the same targets in the job's own simulator: the rule
is judged there. A physics episode settles within 0.05 mm of the kinematic one's joints: over 264
checks (benchmarks/bench_screen.py, no camera noise) the two decided alike every time. The screen
is cheap enough to run every other rollout, where a physics check costs about a second.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from services.learning.configs import PPOConfig, SB3Config
from services.learning.episodes import episode_seeds, run_episodes
from services.learning.evaluation import evaluate, held_out_targets, random_placements, summarise
from services.learning.kinematic_episodes import run_kinematic
from services.learning.learners import learner
from services.learning.policy import Actor, Episode, OnRollout, Policy, Rollout
from services.learning.records import Progress, StoppedBy, TrainMetrics
from services.learning.warm_start import WarmStartMismatch, warm_start_problem
from services.spec import JobSpec
from services.task.camera import CameraPose
from services.task.env import HandEyeEnv, action_function

SMOOTHING_WINDOWS = 10  # the moving average over this many windows draws the smoothed curve
# Every other rollout of ours (the SB3 peers report less often: at their first report past it). A
# screen costs about what 50 env steps of training do: screening every rollout would add ten
# screens to a 10k-step job (~0.25 s) to stop it half a rollout (~0.1 s) sooner on average.
SCREEN_EVERY_ENV_STEPS = 1024
VALIDATION_EPISODES = 300  # 0.99 on 300 passes a true 0.99 policy 65 % of the time, 0.98 15 %, 0.97 2 %
ROLLING_EPISODES = 500  # rolling training success (progress only) is over this many latest episodes

ProgressFn = Callable[[Progress], None]


def success_window(dimension: int) -> int:
    return 50 if dimension == 3 else 20


@dataclass
class _RunState:
    """What a run has done so far: its env steps, the stop rule's checks (screens in the kinematic
    model, confirmations in the job's sim) and their latest result, and why it stopped."""

    env_steps: int = 0
    screens: int = 0
    screen_env_steps: int = 0
    validations: int = 0
    validation_env_steps: int = 0
    next_screen: int = 0  # the env steps of the next screen
    stopped_by: StoppedBy | None = "max_episodes"
    validation: dict[str, Any] | None = None


@dataclass
class TrainResult:
    policy: Policy
    metrics: TrainMetrics
    curve: dict[str, list[float]]


def learning_curve(episodes: list[Episode], window: int) -> dict[str, Any]:
    n = len(episodes) // window
    success = np.array([e["success"] for e in episodes[: n * window]], float).reshape(n, window)
    returns = np.array([e["return"] for e in episodes[: n * window]]).reshape(n, window)
    per_window = success.mean(axis=1)
    return {
        "window": window,
        "episode": [(i + 1) * window for i in range(n)],
        "success_rate": per_window.tolist(),
        "success_rate_smoothed": _moving_average(per_window, SMOOTHING_WINDOWS).tolist(),
        "mean_return": returns.mean(axis=1).tolist(),
        "mean_return_smoothed": _moving_average(returns.mean(axis=1), SMOOTHING_WINDOWS).tolist(),
    }


def _moving_average(x: np.ndarray, k: int) -> np.ndarray:
    if len(x) == 0:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    lo = np.maximum(np.arange(1, len(x) + 1) - k, 0)
    return (c[1:] - c[lo]) / (np.arange(1, len(x) + 1) - lo)


def train(
    spec: JobSpec | dict[str, Any],
    progress: ProgressFn | None = None,
    should_stop: Callable[[], bool] | None = None,
    init: Policy | None = None,
) -> TrainResult:
    """Train the spec's algorithm; ``init`` (ours only) warm-starts from a trained policy."""
    spec = spec if isinstance(spec, JobSpec) else JobSpec.model_validate(spec)
    if init is not None:
        problem = warm_start_problem(JobSpec.model_validate(init.spec), spec)
        if problem:
            raise WarmStartMismatch(f"cannot warm-start: {problem}")
    budget = spec.budget
    episodes: list[Episode] = []
    rolling: deque[Episode] = deque(maxlen=ROLLING_EPISODES)
    run = _RunState(next_screen=SCREEN_EVERY_ENV_STEPS)
    t_start = time.perf_counter()
    validation = ValidationSet.of(spec)

    def passes_stop_rule(live: Policy) -> bool:
        run.validation, env_steps = validation.screen(live)
        run.screen_env_steps += env_steps
        run.screens += 1
        if not meets_stop_rule(run.validation, budget):
            return False
        run.validation, env_steps = validation.confirm(live)
        run.validation_env_steps += env_steps
        run.validations += 1
        return meets_stop_rule(run.validation, budget)

    def on_rollout(rollout: Rollout, live: Policy) -> bool:
        episodes.extend(rollout.episodes)
        rolling.extend(rollout.episodes)
        run.env_steps += rollout.env_steps
        elapsed = time.perf_counter() - t_start
        if len(episodes) >= budget.max_episodes:
            run.stopped_by = "max_episodes"
        elif elapsed >= budget.max_seconds:
            run.stopped_by = "max_seconds"
        elif should_stop is not None and should_stop():
            run.stopped_by = "cancelled"
        elif budget.stop_at_success is not None and run.env_steps >= run.next_screen:
            run.next_screen = run.env_steps + SCREEN_EVERY_ENV_STEPS
            run.stopped_by = "stop_at_success" if passes_stop_rule(live) else None
        else:
            run.stopped_by = None
        if progress is not None:  # after the check, so that it shows the latest one
            progress(_progress(episodes, rolling, run, elapsed, budget, rollout))
        return run.stopped_by is None

    policy = learn(spec, on_rollout, init)
    train_seconds = time.perf_counter() - t_start

    t_eval = time.perf_counter()
    held_out = evaluate(policy, spec)
    window = success_window(spec.dimension)
    returns = np.array([e["return"] for e in episodes])
    metrics: TrainMetrics = {
        **held_out,  # type: ignore[typeddict-item]  # summarise's keys, declared in TrainMetrics
        "episodes_evaluated": held_out["episodes"],
        "train_seconds": train_seconds,
        "eval_seconds": time.perf_counter() - t_eval,
        "episodes": len(episodes),
        "env_steps": run.env_steps,
        "env_steps_per_second": run.env_steps / train_seconds,
        "validation_env_steps": run.validation_env_steps,
        "validations": run.validations,
        "screen_env_steps": run.screen_env_steps,
        "screens": run.screens,
        "stopped_by": run.stopped_by,
        "validation": run.validation,
        "mean_return": float(returns.mean()) if len(returns) else 0.0,
        "return_variance": float(returns.var()) if len(returns) else 0.0,
        "train_accuracy": _success_rate(episodes),
        "train_unsettled_moves": int(sum(e["unsettled_moves"] for e in episodes)),
        "final_rolling_success": _success_rate(rolling),
        "success_window": window,
        "algorithm": spec.algorithm,
        "dimension": spec.dimension,
        "config": asdict(algorithm_config(spec)),
        "warm_started": init is not None,
    }
    return TrainResult(policy, metrics, learning_curve(episodes, window))


def algorithm_config(spec: JobSpec) -> PPOConfig | SB3Config:
    """The hyper-parameters of the spec's algorithm: ``spec.ppo`` for ours, ``spec.sb3.<peer>``."""
    return spec.ppo if spec.algorithm == "ppo" else spec.sb3.for_algorithm(spec.algorithm)


def learn(spec: JobSpec, on_rollout: OnRollout, init: Policy | None = None) -> Policy:
    """Train the spec's algorithm on fresh environments until ``on_rollout`` returns False."""
    envs = [HandEyeEnv(spec) for _ in range(algorithm_config(spec).n_envs)]
    return learner(spec.algorithm).learn(spec, envs, on_rollout, init)


@dataclass(frozen=True)
class ValidationSet:
    """The stop rule's targets (a seed of their own) and each target's true camera: the spec's, or
    with ``camera.randomise`` a placement of its own drawn from the range; the screen and the
    confirmation both run on them. Each returns its summary (with the ``sim`` it ran in) and the
    env steps its episodes took."""

    spec: JobSpec
    seed: int
    targets_base_m: np.ndarray
    cameras: list[CameraPose]

    @classmethod
    def of(cls, spec: JobSpec) -> ValidationSet:
        seed = spec.eval_seed + 1
        span = spec.camera.randomise
        cameras = (
            [spec.camera.pose()] * VALIDATION_EPISODES
            if span is None
            else random_placements(spec, VALIDATION_EPISODES, span, seed)
        )
        return cls(spec, seed, held_out_targets(spec, VALIDATION_EPISODES, seed), cameras)

    @property
    def seeds(self) -> range:
        return episode_seeds(self.seed, len(self.cameras))

    def screen(self, policy: Actor) -> tuple[dict[str, Any], int]:
        """All targets at once in the kinematic model, each episode with the seed, and so the
        camera noise and static exploration, its confirmation episode has."""
        action_fn = action_function(self.spec)
        episodes = run_kinematic(policy, self.spec, action_fn, self.targets_base_m, self.cameras, self.seeds)
        return summarise(episodes) | {"sim": "kinematic"}, sum(e["steps"] for e in episodes)

    def confirm(self, policy: Actor) -> tuple[dict[str, Any], int]:
        """The same episodes in the job's own simulator: what the stop rule judges."""
        episodes = run_episodes(policy, self.spec, self.targets_base_m, self.seeds, self.cameras)
        return summarise(episodes) | {"sim": self.spec.sim}, sum(e["steps"] for e in episodes)


def _success_rate(episodes) -> float:
    return float(np.mean([e["success"] for e in episodes])) if episodes else 0.0


def meets_stop_rule(summary: dict[str, Any], budget) -> bool:
    """Do these episodes meet the budget's stop rule (success rate, and median error if set)?"""
    if summary["success_rate"] < budget.stop_at_success:
        return False
    limit_mm = budget.stop_at_median_error_mm
    return limit_mm is None or summary["median_error_mm"] <= limit_mm


def _progress(episodes, rolling, run: _RunState, elapsed, budget, rollout) -> Progress:
    n = len(episodes)
    rate = n / elapsed if elapsed > 0 else 0.0
    eta = budget.max_seconds - elapsed
    if rate > 0:
        eta = min(eta, (budget.max_episodes - n) / rate)
    check = run.validation or {}  # the latest stop-rule check (none before the first)
    return Progress(
        episodes=n,
        env_steps=run.env_steps,
        rolling_success=_success_rate(rolling),
        validation_success=check.get("success_rate"),
        validation_median_error_mm=check.get("median_error_mm"),
        validation_sim=check.get("sim"),
        mean_return=float(np.mean([e["return"] for e in rolling])) if rolling else 0.0,
        elapsed_s=elapsed,
        eta_s=max(0.0, eta),
        # ours only: the peers report no such numbers
        log_std=rollout.losses.get("log_std"),
        clip_fraction=rollout.losses.get("clip_fraction"),
        explained_variance=_finite_or_none(rollout.losses.get("explained_variance")),
    )


def _finite_or_none(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None
