"""Does the stop rule's kinematic screen decide as a physics check would? After every rollout of
a training run, the deterministic policy is judged on the stop rule's 300 validation targets (and
placements) twice: in the kinematic array episode (the screen) and in the job's physics (what a
confirmation runs), and the two decisions are compared.

    python benchmarks/bench_screen.py                                   # 3-D default job, seeds 0 1 2
    python benchmarks/bench_screen.py --recipe randomised-camera --seeds 0 --max-env-steps 40000
    python benchmarks/bench_screen.py --spec '{"tolerance_m": 0.001}' --seeds 2

Training is untouched by the checks (they draw from no generator the learner uses), so each run
is the job's own up to ``--max-env-steps``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from typing import Any

import torch._dynamo  # noqa: F401  (the first Adam imports it, 1.7 s: paid at import, as a warm worker has)
from bench_train import as_a_warm_worker

from services.learning.training import ValidationSet, learn, meets_stop_rule
from services.recipes import recipe_spec


def run(spec: Any, max_env_steps: int) -> dict[str, Any]:
    validation = ValidationSet.of(spec)
    rows: list[dict[str, Any]] = []
    env_steps = 0

    def on_rollout(rollout, live) -> bool:
        nonlocal env_steps
        env_steps += rollout.env_steps
        t0 = time.perf_counter()
        screen, _ = validation.screen(live)
        t1 = time.perf_counter()
        physics, _ = validation.confirm(live)
        t2 = time.perf_counter()
        row = {
            "env_steps": env_steps,
            "screen": screen,
            "physics": physics,
            "screen_passes": meets_stop_rule(screen, spec.budget),
            "physics_passes": meets_stop_rule(physics, spec.budget),
            "screen_ms": (t1 - t0) * 1000,
            "physics_s": t2 - t1,
        }
        rows.append(row)
        print(
            f"{env_steps:>7,} env steps: screen {screen['success_rate']:.3f} "
            f"{screen['median_error_mm']:7.2f} mm "
            f"({row['screen_ms']:.0f} ms), physics {physics['success_rate']:.3f} "
            f"{physics['median_error_mm']:7.2f} mm ({row['physics_s']:.2f} s)"
            f"{'' if row['screen_passes'] == row['physics_passes'] else '  DISAGREE'}"
            f"{'  passes' if row['physics_passes'] else ''}",
            flush=True,
        )
        return env_steps < max_env_steps

    learn(spec, on_rollout)
    return {"spec": spec.model_dump(mode="json"), "checks": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--recipe", default="fixed-camera")
    parser.add_argument("--spec", default="{}", help="a partial spec (JSON) merged over the recipe")
    parser.add_argument("--max-env-steps", type=int, default=26_000)
    parser.add_argument("--json", help="also write every check to this file")
    args = parser.parse_args()
    as_a_warm_worker()
    runs = []
    for seed in args.seeds:
        spec = recipe_spec(args.recipe, json.loads(args.spec) | {"seed": seed})
        print(f"-- {args.recipe} {args.spec} seed {seed}")
        runs.append(run(spec, args.max_env_steps))
    checks = [c for r in runs for c in r["checks"]]
    agree = sum(c["screen_passes"] == c["physics_passes"] for c in checks)
    d_success = max(abs(c["screen"]["success_rate"] - c["physics"]["success_rate"]) for c in checks)
    near = [c for c in checks if c["physics"]["median_error_mm"] < 50]  # past the first rollouts
    d_median = max(
        (abs(c["screen"]["median_error_mm"] - c["physics"]["median_error_mm"]) for c in near), default=0.0
    )
    ms = sorted(c["screen_ms"] for c in checks)[len(checks) // 2]
    s = sorted(c["physics_s"] for c in checks)[len(checks) // 2]
    print(
        f"{len(checks)} checks: the screen decided as physics in {agree}; the largest differences were "
        f"{d_success:.3f} in success and {d_median:.2f} mm in median (median below 50 mm); a screen took "
        f"{ms:.0f} ms, a physics check {s:.2f} s (medians); load average at end {os.getloadavg()}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": platform.machine(), "runs": runs}, f, indent=1)


if __name__ == "__main__":
    main()
