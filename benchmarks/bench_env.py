"""Environment steps per second, physics vs kinematic mode, against raw ``mj_step`` in the same run.

    python benchmarks/bench_env.py [--steps 3000] [--repeats 5]

Two action streams: a *reaching* one (an oracle that knows the truth steers straight at the target,
as a trained policy does, so moves shrink as the tip closes in) and *random* actions (every step a
large move: the worst case). One process, torch not involved. Prints medians over the repeats.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import mujoco
import numpy as np

from services.robot.sim import ArmSim
from services.task.env import HandEyeEnv


def raw_mj_step_per_s(n: int) -> float:
    sim = ArmSim()
    t = time.perf_counter()
    mujoco.mj_step(sim.model, sim.data, nstep=n)
    return n / (time.perf_counter() - t)


def env_steps_per_s(sim_mode: str, stream: str, n: int, seed: int) -> tuple[float, float]:
    env = HandEyeEnv({"dimension": 3, "sim": sim_mode})
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    substeps = 0
    t = time.perf_counter()
    for _ in range(n):
        if stream == "reaching":
            e_base = env.target_m - env.tip_m
            a = np.clip(e_base / env.action_fn.scale_m(env.ttd_seen_m), -1, 1)
        else:
            a = rng.uniform(-1, 1, 3)
        _, _, terminated, truncated, info = env.step(a.astype(np.float32))
        substeps += info.get("substeps", 0)
        if terminated or truncated:
            env.reset()
    return n / (time.perf_counter() - t), substeps / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    rows: dict[str, list[float]] = {}
    substeps: dict[str, list[float]] = {}
    for r in range(args.repeats):
        rows.setdefault("raw mj_step", []).append(raw_mj_step_per_s(50_000))
        for mode in ("physics", "kinematic"):
            for stream in ("reaching", "random"):
                rate, sub = env_steps_per_s(mode, stream, args.steps, seed=r)
                rows.setdefault(f"{mode}, {stream}", []).append(rate)
                substeps.setdefault(f"{mode}, {stream}", []).append(sub)

    raw = statistics.median(rows["raw mj_step"])
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, "
        f"mujoco {mujoco.__version__}; {args.repeats} repeats of {args.steps} env steps"
    )
    print("| stream | median steps/s | mj_step substeps per env step | raw mj_step / env step |")
    print("|---|---|---|---|")
    print(f"| raw mj_step | {raw:,.0f} | 1 | 1 |")
    for name, rates in rows.items():
        if name == "raw mj_step":
            continue
        med = statistics.median(rates)
        sub = statistics.median(substeps[name])
        print(f"| {name} | {med:,.0f} | {sub:.1f} | {raw / med:.1f} |")


if __name__ == "__main__":
    main()
