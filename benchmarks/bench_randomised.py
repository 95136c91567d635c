"""The randomised-camera recipe, measured: trained by ``train(spec)`` to its stop rule, then judged
on unseen camera placements in its range (+-20 deg, +-10 cm) x targets, at its own tolerance.

    python benchmarks/bench_randomised.py --seeds 0 1 2              # 200 placements x 20 targets

The placements come from a seed no training or validation uses.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from typing import Any

import torch._dynamo  # noqa: F401  (the first Adam imports it, 1.7 s: paid at import, as a warm worker has)
from bench_train import as_a_warm_worker, fmt

from services.learning.evaluation import evaluate_placements
from services.learning.training import train
from services.recipes import recipe_spec

COLUMNS = ("train_seconds", "env_steps", "validation_env_steps", "stopped_by")
JUDGED = ("success_rate", "median_error_mm", "p95_error_mm", "placement_success_min")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--placements", type=int, default=200)
    parser.add_argument("--targets", type=int, default=20)
    parser.add_argument("--placement-seed", type=int, default=2_000_003)
    parser.add_argument("--json", help="also write every run to this file")
    args = parser.parse_args()
    as_a_warm_worker()
    print("| seed | " + " | ".join(COLUMNS + JUDGED) + " |\n" + "|---" * (len(COLUMNS + JUDGED) + 1) + "|")
    runs = []
    for seed in args.seeds:
        spec = recipe_spec("randomised-camera", {"seed": seed})
        assert spec.camera.randomise is not None
        result = train(spec)
        judged = evaluate_placements(
            result.policy, spec, spec.camera.randomise, args.placements, args.targets, args.placement_seed
        )
        runs.append({"seed": seed, "metrics": result.metrics, "placements": judged})
        metrics: dict[str, Any] = dict(result.metrics)
        cells = [metrics[c] for c in COLUMNS] + [judged[c] for c in JUDGED]
        print(f"| {seed} | " + " | ".join(fmt(v) for v in cells) + " |", flush=True)
    for key in ("train_seconds", "env_steps"):
        print(f"median {key}: {fmt(statistics.median(r['metrics'][key] for r in runs))}")
    for key in ("success_rate", "median_error_mm"):
        print(f"median {key} on placements: {fmt(statistics.median(r['placements'][key] for r in runs))}")
    print(f"load average at end {os.getloadavg()}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(runs, f, indent=1)


if __name__ == "__main__":
    main()
