"""The episode runner: one deterministic episode of a policy per target, from the home pose until
the tip is within tolerance or time is up, every running episode stepped together (one padded
policy call a step). Held-out evaluation, the stop rule's confirmation, the std probe, the
calibration from a policy, the worker's recording and ``/predict``'s physics answers all run their
episodes here; the stop rule's screen and ``/predict``'s default answers run the same episode as
arrays (``kinematic_episodes.run_kinematic``), with the same record and the same seeding rule.

The seeding rule: each episode is reset with a seed of its own, which the caller gives (``seeds``:
consecutive ones from a base seed, or one seed for all where an answer must not depend on its
company). An episode's camera noise and exploration draws are then the same in whichever
environment, slot or round it runs, and in both runners.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from services.learning.policy import Actor, Episode, act_padded, episode_record
from services.spec import JobSpec
from services.task.camera import CameraPose
from services.task.env import HandEyeEnv


class EvaluatedEpisode(Episode):
    """A finished deterministic episode: the learners' record (``return`` is NaN for an array
    episode, which computes no reward), where the arm ended, how the episode started (the
    environment's reset info), and for a kept episode every step (action, reward, step info)."""

    joints_rad: list[float]
    tip_base_m: list[float]
    target_base_m: list[float]
    start: dict[str, Any]
    trace: list[dict[str, Any]] | None


@dataclass
class StepCounts:
    """Machine-independent cost of running episodes: policy calls and environment steps."""

    policy_calls: int = 0
    env_steps: int = 0


def episode_seeds(seed: int, n: int) -> range:
    """The seeds of ``n`` episodes drawn from a base seed: consecutive ones, episode ``i`` gets
    ``seed + i``."""
    return range(seed, seed + n)


def run_episodes(
    policy: Actor,
    spec: JobSpec,
    targets_base_m: np.ndarray,
    seeds: Sequence[int],
    camera: CameraPose | Sequence[CameraPose] | None = None,
    *,
    envs: Sequence[HandEyeEnv] | None = None,
    n_envs: int = 16,
    keep_steps: int = 0,
    counts: StepCounts | None = None,
    on_episode: Callable[[EvaluatedEpisode], None] | None = None,
) -> list[EvaluatedEpisode]:
    """One deterministic episode per target (base frame), episode ``i`` reset with ``seeds[i]``,
    in ``envs`` (a pool the caller keeps: every episode is reset with its seed and, if given, its
    camera, so a pooled environment carries nothing over) or ``n_envs`` new ones of ``spec``.

    ``camera`` is the true camera of every episode, or one per target (None: the spec's, or with
    ``camera.randomise`` a placement the episode's seed draws). The first ``keep_steps`` episodes
    keep their per-step ``trace``; ``on_episode`` hears of each episode as it ends (a progress bar).
    """
    n = len(targets_base_m)
    if len(seeds) != n:
        raise ValueError(f"{len(seeds)} seeds for {n} targets: give one seed per episode")
    slots = list(envs) if envs is not None else [HandEyeEnv(spec) for _ in range(min(n_envs, n))]
    results: list[EvaluatedEpisode | None] = [None] * n
    running: dict[int, tuple[int, np.ndarray, dict]] = {}  # env slot -> (episode, obs, record)
    queue = iter(range(n))

    def start(slot: int) -> None:
        ep = next(queue, None)
        if ep is None:
            running.pop(slot, None)
            return
        options: dict[str, Any] = {"target_base_m": targets_base_m[ep]}
        if camera is not None:
            options["camera"] = camera if isinstance(camera, CameraPose) else camera[ep]
        obs, info = slots[slot].reset(seed=int(seeds[ep]), options=options)
        record = {"return": 0.0, "trace": [] if ep < keep_steps else None, "start": info}
        running[slot] = (ep, obs, record)

    for slot in range(min(len(slots), n)):
        start(slot)
    while running:
        active = sorted(running)
        actions = act_padded(policy, np.stack([running[s][1] for s in active]))
        if counts is not None:
            counts.policy_calls += 1
            counts.env_steps += len(active)
        for slot, action in zip(active, actions, strict=True):
            ep, _, record = running[slot]
            obs, reward, terminated, truncated, info = slots[slot].step(action)
            record["return"] += reward
            if record["trace"] is not None:
                record["trace"].append({"action": action.tolist(), "reward": reward, **jsonable(info)})
            if terminated or truncated:
                results[ep] = done = finished(
                    info, float(record["return"]), jsonable(record["start"]), record["trace"]
                )
                if on_episode is not None:
                    on_episode(done)
                start(slot)
            else:
                running[slot] = (ep, obs, record)
    return cast(list[EvaluatedEpisode], results)  # every slot is filled once the loop ends


def finished(
    info: dict[str, Any], ep_return: float, start: dict[str, Any], trace: list[dict[str, Any]] | None
) -> EvaluatedEpisode:
    """The record of an episode that ended with the environment's (or the arrays') last ``info``:
    the learners' own record, and where the arm ended."""
    return EvaluatedEpisode(
        **episode_record(ep_return, info["steps"], info),
        joints_rad=np.asarray(info["joints_rad"]).tolist(),
        tip_base_m=np.asarray(info["tip_base_m"]).tolist(),
        target_base_m=np.asarray(info["target_base_m"]).tolist(),
        start=start,
        trace=trace,
    )


def jsonable(info: dict[str, Any]) -> dict[str, Any]:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in info.items()}
