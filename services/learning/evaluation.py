"""Held-out evaluation: the deterministic policy on targets drawn from a fixed evaluation seed."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from services.learning.episodes import EvaluatedEpisode, episode_seeds, run_episodes
from services.learning.policy import Episode, Policy
from services.spec import CameraRange, JobSpec
from services.task.camera import CameraPose
from services.task.env import random_placement, target_box


def held_out_targets(spec: JobSpec, episodes: int, seed: int) -> np.ndarray:
    lo_m, hi_m = target_box(spec)
    return np.random.default_rng(seed).uniform(lo_m, hi_m, (episodes, 3))


def random_placements(spec: JobSpec, n: int, span: CameraRange, seed: int) -> list[CameraPose]:
    """``n`` camera placements drawn uniformly from ``span`` around the spec's camera."""
    nominal = spec.camera.pose()
    rng = np.random.default_rng([seed, 1])  # a stream of its own: held_out_targets draws from seed
    return [random_placement(nominal, span, rng) for _ in range(n)]


def evaluate_placements(
    policy: Policy,
    spec: JobSpec,
    span: CameraRange,
    placements: int = 200,
    targets: int = 20,
    seed: int | None = None,
    on_episode: Callable[[EvaluatedEpisode], None] | None = None,
) -> dict[str, Any]:
    """Held-out success on ``placements`` random unseen camera placements x ``targets`` targets
    each; besides the summary, the worst placements' success rates (what a user should look at)."""
    seed = spec.eval_seed if seed is None else seed
    cameras = random_placements(spec, placements, span, seed)
    per_episode = [camera for camera in cameras for _ in range(targets)]
    n = len(per_episode)
    targets_base_m = held_out_targets(spec, n, seed)
    results = run_episodes(
        policy, spec, targets_base_m, episode_seeds(seed, n), per_episode, on_episode=on_episode
    )
    by_placement = np.array([r["success"] for r in results], float).reshape(placements, targets).mean(axis=1)
    return summarise(results) | {
        "placements": placements,
        "targets_per_placement": targets,
        "range": span.model_dump(),
        "placement_success_min": float(by_placement.min()),
        "placements_below_0.95": int((by_placement < 0.95).sum()),
    }


def summarise(results: Sequence[Episode]) -> dict[str, Any]:
    errors_mm = np.array([r["final_error_m"] for r in results]) * 1000.0
    success = np.array([r["success"] for r in results])
    steps = np.array([r["steps"] for r in results])
    return {
        "episodes": len(results),
        "success_rate": float(success.mean()),
        "median_error_mm": float(np.median(errors_mm)),
        "p95_error_mm": float(np.percentile(errors_mm, 95)),
        "max_error_mm": float(errors_mm.max()),
        "mean_steps_to_success": float(steps[success].mean()) if success.any() else None,
        "unsettled_moves": int(sum(r["unsettled_moves"] for r in results)),
    }


def evaluate(
    policy: Policy,
    spec: JobSpec,
    episodes: int | None = None,
    seed: int | None = None,
    on_episode: Callable[[EvaluatedEpisode], None] | None = None,
) -> dict:
    """Success rate, median / p95 final error (mm) and mean steps to success on held-out targets."""
    episodes = spec.eval_episodes if episodes is None else episodes
    seed = spec.eval_seed if seed is None else seed
    targets_base_m = held_out_targets(spec, episodes, seed)
    seeds = episode_seeds(seed, episodes)
    return summarise(run_episodes(policy, spec, targets_base_m, seeds, on_episode=on_episode))
