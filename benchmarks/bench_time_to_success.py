"""Time to success, side by side (issue 12): ours against SB3 PPO, plain and tuned, on 3-D DASS.

    nice -n 10 .venv/bin/python benchmarks/bench_time_to_success.py              # seeds 0 1 2, 600 s cap
    .venv/bin/python benchmarks/bench_time_to_success.py --off-policy             # also SAC and DDPG
    .venv/bin/python benchmarks/bench_time_to_success.py --seeds 0 --cap-seconds 20 \\
        --json /tmp/tts.json --txt /tmp/tts.txt                                   # a smoke run
    .venv/bin/python benchmarks/bench_time_to_success.py --robot ur10e --seeds 0 1 2 3 4 5 6 7 8 9 10 11 \\
        --contestants ours sb3-ppo-plain --targets rule                           # every seed, another arm

Two targets, two tasks: **0.99**, the paper's task (deterministic success >= 0.99 at its 5 mm
tolerance, no median rule), and **rule**, the default job (the full stop rule a job uses, 0.99 and
median final error <= 2 mm, at the default 2 mm tolerance). Contestants, every one on the default
job spec (3-D, DASS, physics; ``--robot``'s arm, the UR10 by default) with only the target's task,
the seed (and algorithm) changed:

* ``ours``: ``train(spec)``, the product's path, once per target. Time is its ``train_seconds``:
  wall time including its own validation checks, the time a job takes. Reached only when
  ``stopped_by == "stop_at_success"``.
* ``sb3-ppo-tuned``: the same ``train(spec)`` with ``algorithm="sb3-ppo"`` and the spec's default
  ``sb3.ppo`` (our tuned peer settings), so the very same stop rule and clock.
* ``sb3-ppo-plain``: ``PPO("MlpPolicy", gym.make("HandEye-v0", spec=spec), seed=s)``, every SB3
  default, one env, once per target. After each of its rollouts (2,048 env steps, i.e. after the
  update) the clock is paused and its deterministic policy runs on 200 targets of ``eval_seed + 1``
  (the seed of our screen); the first check that meets the target is its time. Its time EXCLUDES
  those checks (reported apart), so it is flattered against ours.
* ``sac``, ``ddpg`` (``--off-policy``): through ``train(spec)`` as ``sb3-ppo-tuned``.

A run stops at its target or at ``--cap-seconds`` (train(spec): ``budget.max_seconds``; plain:
training seconds); one that never gets there shows "> time", and a ratio against it is a lower
bound. Held-out success and median are on the spec's final held-out targets (``eval_seed``,
``eval_episodes``), as train() reports them; the plain peer is confirmed the same way, clock
paused, when it gets there (or at the cap). All runs are in this one invocation, ``--workers``
spawned processes with one torch thread each, interleaved by seed. Each process imports torch's
compiler and freezes its start-up heap before any clock starts (Adam's first construction imports
the compiler, ~1.7 s, once per process; a worker freezes what it loaded before its first job), for
every contestant alike.
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing
import os
import platform
import statistics
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

TARGETS = ("0.99", "rule")
ALGORITHM = {"ours": "ppo", "sb3-ppo-tuned": "sb3-ppo", "sac": "sac", "ddpg": "ddpg"}
PLAIN = "sb3-ppo-plain"
PLAIN_CHECK_EPISODES = 200
RULE_SUCCESS, RULE_MEDIAN_MM = 0.99, 2.0  # the default budget's stop rule (checked in main)


@dataclass
class Record:
    """One contestant, seed and target: when (or whether) it got there, and what it cost."""

    contestant: str
    seed: int
    target: str  # "0.99" or "rule"
    reached: bool
    seconds: float  # to the target, or until the run gave up
    env_steps: int  # training env steps, likewise
    episodes: int
    check_env_steps: int  # env steps of the checks (train: its validations), not in env_steps
    checks: int
    check_seconds: float | None  # None: inside `seconds` (train(spec) validates on its clock)
    stopped_by: str
    held_out_success: float
    held_out_median_mm: float


def _spec(contestant: str, seed: int, target: str, cap_s: float, robot: str) -> Any:
    from services.spec import PAPER_TOLERANCE_M, JobSpec

    raw: dict[str, Any] = {"algorithm": ALGORITHM.get(contestant, "ppo"), "seed": seed, "robot": robot}
    raw["budget"] = {"max_seconds": cap_s}
    if target == "0.99":  # the paper's task
        raw["tolerance_m"] = PAPER_TOLERANCE_M
        raw["budget"]["stop_at_median_error_mm"] = None
    return JobSpec.model_validate(raw)


def run_train(contestant: str, seed: int, target: str, cap_s: float, robot: str) -> list[Record]:
    """The product's path: ``train(spec)`` and its stop rule, as a job runs it."""
    import torch

    from services.learning.training import train

    torch.set_num_threads(1)
    m = train(_spec(contestant, seed, target, cap_s, robot)).metrics
    reached = m["stopped_by"] == "stop_at_success"
    counts = (m["train_seconds"], m["env_steps"], m["episodes"], m["validation_env_steps"], m["validations"])
    held = (m["success_rate"], m["median_error_mm"])
    return [Record(contestant, seed, target, reached, *counts, None, str(m["stopped_by"]), *held)]


def run_plain(seed: int, target: str, cap_s: float, robot: str) -> list[Record]:
    """SB3 PPO at every one of its own defaults, one env, checked after each rollout (clock paused)."""
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback

    import services.task.env  # noqa: F401  (registers HandEye-v0)
    from services.learning.episodes import episode_seeds, run_episodes
    from services.learning.evaluation import held_out_targets, summarise

    torch.set_num_threads(1)
    spec = _spec(PLAIN, seed, target, cap_s, robot)
    median_mm = spec.budget.stop_at_median_error_mm
    check_targets = held_out_targets(spec, PLAIN_CHECK_EPISODES, spec.eval_seed + 1)
    final_targets = held_out_targets(spec, spec.eval_episodes, spec.eval_seed)

    class Deterministic:  # a services.learning.policy.Actor
        def __init__(self, model: BaseAlgorithm):
            self.model = model

        def act(self, obs: np.ndarray) -> np.ndarray:
            return self.model.predict(obs, deterministic=True)[0]

    class Checks(BaseCallback):
        def __init__(self, started: float):
            super().__init__()
            self.resumed, self.train_s, self.check_s = started, 0.0, 0.0
            self.episodes = self.check_env_steps = self.checks = 0
            self.done = False
            self.record: Record | None = None

        def _on_step(self) -> bool:
            self.episodes += int(np.sum(self.locals["dones"]))
            return not self.done

        def _record(self, reached: bool, stopped_by: str) -> None:
            seeds = episode_seeds(spec.eval_seed, len(final_targets))
            runs = run_episodes(Deterministic(self.model), spec, final_targets, seeds)
            held = summarise(runs)
            counts = (self.train_s, self.num_timesteps, self.episodes, self.check_env_steps, self.checks)
            self.record = Record(
                PLAIN, seed, target, reached, *counts, self.check_s, stopped_by,
                held["success_rate"], held["median_error_mm"],
            )  # fmt: skip

        def _on_rollout_start(self) -> None:  # after the update on the previous rollout
            if self.num_timesteps == 0:
                return
            paused = time.perf_counter()
            self.train_s += paused - self.resumed
            seeds = episode_seeds(spec.eval_seed + 1, len(check_targets))
            runs = run_episodes(Deterministic(self.model), spec, check_targets, seeds)
            check = summarise(runs)
            self.check_env_steps += sum(r["steps"] for r in runs)
            self.checks += 1
            self.check_s += time.perf_counter() - paused
            if check["success_rate"] >= RULE_SUCCESS and (
                median_mm is None or check["median_error_mm"] <= median_mm
            ):
                self._record(True, "stop_at_success")
            elif self.train_s >= cap_s:
                self._record(False, "max_seconds")
            self.done = self.record is not None
            self.resumed = time.perf_counter()

    started = time.perf_counter()  # the clock includes making the env and the model, as train's
    model = PPO("MlpPolicy", gym.make("HandEye-v0", spec=spec), seed=seed)
    checks = Checks(started)
    model.learn(total_timesteps=1 << 40, callback=checks)
    assert checks.record is not None  # learn() returns only once the callback has one
    return [checks.record]


def _job(contestant: str, seed: int, target: str, cap_s: float, robot: str) -> list[Record]:
    run = run_plain if contestant == PLAIN else functools.partial(run_train, contestant)
    return run(seed, target, cap_s, robot)


def _warm() -> None:
    """Each pool process, before any clock, is a warm worker: torch's compiler imported (Adam's
    first construction imports it, ~1.7 s), then its start-up heap frozen (worker/__main__.py)."""
    import stable_baselines3  # noqa: F401  (the peers' libraries, frozen with ours)
    import torch._dynamo  # noqa: F401

    import services.learning.training  # noqa: F401
    from services.runtime import freeze_start_up_heap

    freeze_start_up_heap()


def _median(runs: list[Record], key: Callable[[Record], float]) -> tuple[float, bool]:
    """Median over seeds, and whether it is only a lower bound (a run that never got there, whose
    value is a lower bound, sits at or below the median)."""
    ranked = sorted(runs, key=key)
    return statistics.median(key(r) for r in ranked), any(
        not r.reached for r in ranked[: len(ranked) // 2 + 1]
    )


def _cell(value: float, reached: bool, fmt: str = ",.0f") -> str:
    return f"{'' if reached else '> '}{value:{fmt}}"


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--cap-seconds", type=float, default=600.0, help="per run (see the docstring)")
    parser.add_argument("--off-policy", action="store_true", help="also SAC and DDPG through train(spec)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--robot", default="ur10", help="the arm of every run (services/robot/arms.py)")
    parser.add_argument(
        "--contestants", nargs="+", help="a subset of ours, sb3-ppo-tuned, sb3-ppo-plain, sac, ddpg"
    )
    parser.add_argument("--targets", nargs="+", choices=TARGETS, default=list(TARGETS))
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/time_to_success.json"))
    parser.add_argument("--txt", type=Path, default=Path("benchmarks/results/time_to_success.txt"))
    args = parser.parse_args()

    from services.learning import training
    from services.spec import JobSpec

    default = JobSpec()
    rule = (default.budget.stop_at_success, default.budget.stop_at_median_error_mm)
    assert rule == (RULE_SUCCESS, RULE_MEDIAN_MM), f"the default stop rule moved: {rule}"
    contestants = args.contestants or ["ours", "sb3-ppo-tuned", PLAIN] + (
        ["sac", "ddpg"] if args.off_policy else []
    )
    targets = tuple(args.targets)
    jobs = [
        (c, s, t)
        for s in args.seeds  # interleaved by seed: every contestant's seed s runs before any seed s+1
        for c in contestants
        for t in targets
    ]
    settings = {
        "robot": args.robot,
        "seeds": args.seeds,
        "cap_seconds": args.cap_seconds,
        "workers": args.workers,
        "stop_rule": {
            "stop_at_success": default.budget.stop_at_success,
            "stop_at_median_error_mm": default.budget.stop_at_median_error_mm,
            "screen_every_env_steps": training.SCREEN_EVERY_ENV_STEPS,
            "screen": "kinematic, on the validation targets",
            "validation_episodes": training.VALIDATION_EPISODES,
        },
        "plain_check": {"every_env_steps": 2048, "episodes": PLAIN_CHECK_EPISODES, "clock": "paused"},
        "held_out": {"episodes": default.eval_episodes, "seed": default.eval_seed},
        "ours_ppo": asdict(default.ppo),
        "tuned_sb3_ppo": asdict(default.sb3.ppo),
    }
    args.txt.parent.mkdir(parents=True, exist_ok=True)
    txt = args.txt.open("w")

    def say(line: str = "") -> None:
        print(line, flush=True)
        txt.write(line + "\n")

    machine = (
        f"nproc {os.cpu_count()}, processor {platform.processor() or platform.machine()!r}, "
        f"python {platform.python_version()}"
    )
    load_start = os.getloadavg()
    say(f"machine: {machine}; load average at start {tuple(round(x, 2) for x in load_start)}")
    say(f"settings: {settings}")
    t0 = time.perf_counter()
    records: list[Record] = []
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(args.workers, mp_context=spawn, initializer=_warm) as pool:
        futures = [pool.submit(_job, c, s, t, args.cap_seconds, args.robot) for c, s, t in jobs]
        for future in futures:  # in submission order: the log reads as the schedule
            for r in future.result():
                records.append(r)
                say(
                    f"done {r.contestant} seed {r.seed} to {r.target}: "
                    f"{_cell(r.seconds, r.reached, '.1f')} s, {_cell(r.env_steps, r.reached)} env steps, "
                    f"stopped by {r.stopped_by}"
                )
    load_end = os.getloadavg()
    say(
        f"benchmark wall time {time.perf_counter() - t0:.0f} s; load average at end "
        f"{tuple(round(x, 2) for x in load_end)}"
    )

    say("\nTimes are wall seconds: train(spec)'s train_seconds include its validation checks; the plain")
    say("peer's exclude its checks (their cost is the check columns). Env steps and episodes are training")
    say("only; check env steps are the checks' (or validations'). Held-out: success, median mm.\n")
    head = " | ".join(f"s to {t} | env steps | episodes" for t in targets)
    say(f"| contestant | seed | {head} | check env steps | check s | held-out (success, median mm) |")
    say("|---|---|" + "---|---|---|" * len(targets) + "---|---|---|")
    by = {(r.contestant, r.seed, r.target): r for r in records}
    for c in contestants:
        for s in args.seeds:
            runs = [by[c, s, t] for t in targets]
            cells = [f"{c} | {s}"]
            for r in runs:
                cells += [
                    _cell(r.seconds, r.reached, ".1f"),
                    _cell(r.env_steps, r.reached),
                    f"{r.episodes:,}",
                ]
            cells.append(" / ".join(f"{r.check_env_steps:,}" for r in runs))
            cells.append(
                " / ".join("in time" if r.check_seconds is None else f"{r.check_seconds:.1f}" for r in runs)
            )
            cells.append(" / ".join(f"{r.held_out_success:.3f}, {r.held_out_median_mm:.2f}" for r in runs))
            say("| " + " | ".join(cells) + " |")

    head = " | ".join(f"median s to {t} | env steps | worst env steps" for t in targets)
    say(f"\n| contestant | runs | {head} |")
    say("|---|---|" + "---|---|---|" * len(targets))
    medians: dict[tuple[str, str], tuple[float, bool, float, bool]] = {}
    for c in contestants:
        cells = [c, str(len(args.seeds))]
        for t in targets:
            runs = [by[c, s, t] for s in args.seeds]
            sec, sec_lb = _median(runs, lambda r: r.seconds)
            steps, steps_lb = _median(runs, lambda r: r.env_steps)
            worst = max(runs, key=lambda r: (not r.reached, r.env_steps))
            medians[c, t] = (sec, sec_lb, steps, steps_lb)
            cells += [
                _cell(sec, not sec_lb, ".1f"),
                _cell(steps, not steps_lb),
                _cell(worst.env_steps, worst.reached),
            ]
        say("| " + " | ".join(cells) + " |")

    say()
    for peer in contestants[1:]:
        for t in targets:
            ours, ours_lb, ours_steps, _ = medians["ours", t]
            sec, sec_lb, steps, steps_lb = medians[peer, t]
            label = f"to {t}: {peer} / ours"
            if ours_lb:
                say(f"{label}: ours did not get there within the cap ({args.cap_seconds:.0f} s); no ratio")
                continue
            ratio = f"{'> ' if sec_lb else ''}{sec / ours:.1f}"
            line = f"{label} = {_cell(sec, not sec_lb, '.1f')} / {ours:.1f} s: ours is {ratio}x faster"
            line += (
                f" (env steps {_cell(steps, not steps_lb)} / {ours_steps:,.0f} = {steps / ours_steps:.2f})"
            )
            if sec_lb:
                line += f"; the peer never got there within the cap ({args.cap_seconds / ours:.1f}x our time)"
            verdict = "met" if sec / ours >= 3 else ("not shown" if sec_lb else "not met")
            say(f"{line}; issue 12's >= 3x: {verdict}")

    args.json.parent.mkdir(parents=True, exist_ok=True)
    out = {"machine": machine, "load_start": load_start, "load_end": load_end, "settings": settings}
    args.json.write_text(json.dumps(out | {"runs": [asdict(r) for r in records]}, indent=1))
    txt.close()


if __name__ == "__main__":
    main()
