"""Training to the floors: wall time and held-out accuracy of `train(spec)` on this machine.

    python benchmarks/bench_train.py                  # every run below, seed 0
    python benchmarks/bench_train.py --runs 1d-dass 2d-dass 3d-dass 3d-dass-1mm --seeds 0 1 2

Each run is the default job spec (the paper's DASS shaping, the default camera, physics, 2 mm
tolerance, 1,000 held-out targets) with only what the run's name says changed. Runs go one after
another in this process, so they are measured side by side on the same machine state.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
from dataclasses import asdict
from typing import Any

import torch
import torch._dynamo  # noqa: F401  (the first Adam imports it, 1.7 s: paid at import, as a warm worker has)

from services.learning.configs import PPOConfig
from services.learning.training import train
from services.runtime import freeze_start_up_heap

RUNS: dict[str, dict[str, Any]] = {
    "1d-dass": {"dimension": 1},
    "2d-dass": {"dimension": 2},
    "3d-dass": {"dimension": 3},
    # A precision job: 1 mm, stopped when the deterministic policy is there.
    "3d-dass-1mm": {"dimension": 3, "tolerance_m": 0.001},
    "3d-static": {
        "dimension": 3,
        "shaping": {"reward": "static", "action": "static"},
        "budget": {"max_seconds": 300, "stop_at_success": None},
    },
    # Ablations of our PPO choices, one change each from the default.
    "3d-dass-gamma0.99": {"dimension": 3, "ppo": {"gamma": 0.99}},
    "3d-dass-learned-logstd": {"dimension": 3, "ppo": {"log_std_final": None}},
    # The exploration schedule before "achieved": std 0.6 -> 0.03 over 300k env steps.
    "3d-dass-scheduled-std": {
        "dimension": 3,
        "ppo": {"exploration": "scheduled", "log_std_final": -3.5, "log_std_decay_steps": 300_000},
    },
    # Our learner with Table 1's hyper-parameters exactly, for the same five minutes.
    "3d-dass-table1": {
        "dimension": 3,
        "ppo": asdict(PPOConfig.table1()),
        "budget": {"max_seconds": 300, "stop_at_success": None},
    },
}
COLUMNS = (
    "success_rate",
    "median_error_mm",
    "p95_error_mm",
    "train_seconds",
    "episodes",
    "env_steps",
    "validation_env_steps",
    "env_steps_per_second",
    "train_unsettled_moves",
    "stopped_by",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--json", help="also write all metrics to this file")
    args = parser.parse_args()
    as_a_warm_worker()
    print(f"seeds {args.seeds}")
    print("| run | seed | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 2) + "|")
    results = []
    for name in args.runs:
        per_seed = []
        for seed in args.seeds:
            m: dict[str, Any] = dict(train({**RUNS[name], "seed": seed}).metrics)
            per_seed.append(m)
            results.append({"run": name, "seed": seed, **m})
            print(f"| {name} | {seed} | " + " | ".join(fmt(m[c]) for c in COLUMNS) + " |", flush=True)
        if len(per_seed) > 1:
            med = {c: statistics.median(m[c] for m in per_seed) for c in COLUMNS if c != "stopped_by"}
            med["stopped_by"] = "/".join(sorted({m["stopped_by"] for m in per_seed}))
            print(f"| {name} | median | " + " | ".join(fmt(med.get(c, "")) for c in COLUMNS) + " |")
    print(f"load average at end {os.getloadavg()}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


def as_a_warm_worker() -> None:
    """This process as a worker is before its first job: torch on one thread and its start-up
    heap frozen (worker/__main__.py); then the machine line a result file starts with."""
    torch.set_num_threads(1)
    freeze_start_up_heap()
    print(
        f"machine: nproc {os.cpu_count()}, {platform.machine()}, python {platform.python_version()}; "
        f"load average at start {os.getloadavg()}"
    )


def fmt(v) -> str:
    """A table cell: floats to 3 decimals below 10, else whole with thousands separators."""
    if isinstance(v, float):
        return f"{v:,.3f}" if abs(v) < 10 else f"{v:,.0f}"
    return f"{v:,}" if isinstance(v, int) else str(v)


if __name__ == "__main__":
    main()
