"""Held-out evaluation: the deterministic policy on targets drawn from a fixed evaluation seed."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from services.learning.policy import Actor, Episode, Policy, act_padded
from services.spec import CameraRange, JobSpec
from services.task.camera import CameraPose
from services.task.env import HandEyeEnv, random_placement, target_box


class EvaluatedEpisode(Episode):
    """A held-out episode: the learners' record, where the arm ended and how the episode started
    (the environment's reset info), and for a kept episode every step (action, reward, step info)."""

    joints_rad: list[float]
    tip_base_m: list[float]
    target_base_m: list[float]
    start: dict[str, Any]
    trace: list[dict[str, Any]] | None


def run_episodes(
    policy: Actor,
    spec: JobSpec,
    targets_base_m: np.ndarray,
    seed: int,
    camera: CameraPose | Sequence[CameraPose] | None = None,
    n_envs: int = 16,
    keep_steps: int = 0,
) -> list[EvaluatedEpisode]:
    """Run one deterministic episode per target, ``n_envs`` at a time (one policy call per step).

    ``camera`` is the true camera for every episode, or one per target (None: the spec's, or a
    random placement per episode when the spec randomises it). Returns per episode: ``success``,
    ``final_error_m``, ``steps``, ``return``, final ``joints_rad`` and ``tip_base_m``, and for the
    first ``keep_steps`` episodes the per-step ``trace``.
    """
    n = len(targets_base_m)
    envs = [HandEyeEnv(spec) for _ in range(min(n_envs, n))]
    results: list[EvaluatedEpisode | None] = [None] * n
    running: dict[int, tuple[int, np.ndarray, dict]] = {}  # env slot -> (episode, obs, record)
    queue = iter(range(n))

    def start(slot: int, first: bool) -> None:
        ep = next(queue, None)
        if ep is None:
            running.pop(slot, None)
            return
        options: dict[str, Any] = {"target_base_m": targets_base_m[ep]}
        if camera is not None:
            options["camera"] = camera if isinstance(camera, CameraPose) else camera[ep]
        obs, info = envs[slot].reset(seed=seed + slot if first else None, options=options)
        record = {"return": 0.0, "trace": [] if ep < keep_steps else None, "start": info}
        running[slot] = (ep, obs, record)

    for slot in range(len(envs)):
        start(slot, first=True)
    while running:
        slots = sorted(running)
        actions = act_padded(policy, np.stack([running[s][1] for s in slots]))
        for slot, action in zip(slots, actions, strict=True):
            ep, _, record = running[slot]
            obs, reward, terminated, truncated, info = envs[slot].step(action)
            record["return"] += reward
            if record["trace"] is not None:
                record["trace"].append({"action": action.tolist(), "reward": reward, **_jsonable(info)})
            if terminated or truncated:
                results[ep] = {
                    "success": bool(info["success"]),
                    "final_error_m": float(info["ttd_m"]),
                    "steps": int(info["steps"]),
                    "unsettled_moves": int(info["unsettled_moves"]),
                    "return": float(record["return"]),
                    "joints_rad": info["joints_rad"].tolist(),
                    "tip_base_m": info["tip_base_m"].tolist(),
                    "target_base_m": info["target_base_m"].tolist(),
                    "start": _jsonable(record["start"]),
                    "trace": record["trace"],
                }
                start(slot, first=False)
            else:
                running[slot] = (ep, obs, record)
    return cast(list[EvaluatedEpisode], results)  # every slot is filled once the loop ends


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
) -> dict[str, Any]:
    """Held-out success on ``placements`` random unseen camera placements x ``targets`` targets
    each; besides the summary, the worst placements' success rates (what a user should look at)."""
    seed = spec.eval_seed if seed is None else seed
    cameras = random_placements(spec, placements, span, seed)
    per_episode = [camera for camera in cameras for _ in range(targets)]
    results = run_episodes(policy, spec, held_out_targets(spec, len(per_episode), seed), seed, per_episode)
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


def evaluate(policy: Policy, spec: JobSpec, episodes: int | None = None, seed: int | None = None) -> dict:
    """Success rate, median / p95 final error (mm) and mean steps to success on held-out targets."""
    episodes = spec.eval_episodes if episodes is None else episodes
    seed = spec.eval_seed if seed is None else seed
    return summarise(run_episodes(policy, spec, held_out_targets(spec, episodes, seed), seed))


def _jsonable(info: dict[str, Any]) -> dict[str, Any]:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in info.items()}
