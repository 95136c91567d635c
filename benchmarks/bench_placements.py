"""New camera placements, measured: a randomised-camera model against the fixed-camera one on
unseen placements, and warm start against training from scratch for a moved camera.

    python benchmarks/bench_placements.py --out runs/placements            # everything
    python benchmarks/bench_placements.py --out runs/placements --skip-warm-start

1. Trains the default 3-D DASS model (fixed camera) and one with ``camera.randomise`` (+-20 deg
   about each camera axis, +-10 cm along each base axis), both seed 0, both to the default stop
   rule (held-out success 0.99 with median <= 2 mm) or the budget.
2. Evaluates both on the same 200 random unseen placements x 20 targets (5 mm).
3. Moves the camera 15 deg (about its x axis) and 10 cm (along base x), and trains for it from
   scratch and warm-started from the fixed model, on the same seeds, to the same stop rule:
   the episodes each needed, and their ratio.

Models are kept in ``--out`` (policy.pt, metrics.json), and a finished model is not trained again,
so a run can be resumed. Prints markdown tables and writes ``--out``/results.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from services.agents import load_policy
from services.camera import CameraPose, quaternion_from_R
from services.evaluation import evaluate, evaluate_placements
from services.spec import CameraRange, JobSpec
from services.training import train

SPAN = CameraRange(rotation_deg=20.0, position_m=0.1)
MOVE_DEG, MOVE_M = (15.0, 0.0, 0.0), (0.1, 0.0, 0.0)


def trained(out: Path, name: str, spec: JobSpec, init=None) -> tuple[Any, dict[str, Any]]:
    """The model in ``out/name``, trained now unless it is there already."""
    folder = out / name
    if (folder / "metrics.json").exists():
        return load_policy(folder / "policy.pt"), json.loads((folder / "metrics.json").read_text())
    t0 = time.perf_counter()
    result = train(spec, init=init)
    folder.mkdir(parents=True, exist_ok=True)
    result.policy.save(folder / "policy.pt")
    (folder / "metrics.json").write_text(json.dumps(result.metrics, indent=1))
    print(f"trained {name}: {result.metrics['episodes']} episodes, {time.perf_counter() - t0:.0f} s, "
          f"stopped by {result.metrics['stopped_by']}", flush=True)  # fmt: skip
    return result.policy, result.metrics


def moved_spec(base: JobSpec, seed: int) -> JobSpec:
    camera = CameraPose.from_quaternion(base.camera.position_m, base.camera.quaternion_wxyz)
    moved = camera.moved(MOVE_DEG, MOVE_M)
    return base.model_copy(update={
        "seed": seed,
        "camera": base.camera.model_copy(update={
            "position_m": tuple(moved.position_m), "quaternion_wxyz": tuple(quaternion_from_R(moved.R_base_cam)),
        }),
    })  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--placements", type=int, default=200)
    parser.add_argument("--targets", type=int, default=20)
    parser.add_argument("--placement-seed", type=int, default=2_000_003, help="unseen in training")
    parser.add_argument("--warm-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--max-seconds", type=float, default=900.0, help="budget of each training")
    parser.add_argument("--skip-warm-start", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"machine: nproc {os.cpu_count()}, {platform.processor() or platform.machine()}, "
          f"python {platform.python_version()}, load {os.getloadavg()}", flush=True)  # fmt: skip
    budget = {"max_seconds": args.max_seconds}
    fixed_spec = JobSpec.model_validate({"budget": budget})
    randomised_spec = JobSpec.model_validate({"budget": budget, "camera": {"randomise": SPAN.model_dump()}})
    results: dict[str, Any] = {"settings": vars(args) | {"out": str(args.out)}}

    rows = []
    for name, spec in (("fixed", fixed_spec), ("randomised", randomised_spec)):
        policy, metrics = trained(args.out, name, spec)
        unseen = evaluate_placements(policy, spec, SPAN, args.placements, args.targets, args.placement_seed)
        rows.append((name, metrics, unseen))
        results[name] = {"training": metrics, "unseen_placements": unseen}
    print(f"\n{args.placements} unseen placements (+-{SPAN.rotation_deg:g} deg, +-{SPAN.position_m:g} m) "
          f"x {args.targets} targets, 3-D, 5 mm:\n")  # fmt: skip
    print("| model | training episodes | training s | success | median mm | p95 mm | worst placement | placements < 0.95 |")
    print("|---|---|---|---|---|---|---|---|")
    for name, m, u in rows:
        print(f"| {name} | {m['episodes']} | {m['train_seconds']:.0f} | {u['success_rate']:.3f} | "
              f"{u['median_error_mm']:.2f} | {u['p95_error_mm']:.2f} | {u['placement_success_min']:.2f} | "
              f"{u['placements_below_0.95']} |")  # fmt: skip

    if not args.skip_warm_start:
        fixed_policy, _ = trained(args.out, "fixed", fixed_spec)
        runs = []
        for seed in args.warm_seeds:
            spec = moved_spec(fixed_spec, seed)
            before = evaluate(fixed_policy, spec)
            _, scratch = trained(args.out, f"moved-scratch-{seed}", spec)
            _, warm = trained(args.out, f"moved-warm-{seed}", spec, init=fixed_policy)
            runs.append({"seed": seed, "fixed_model_on_moved_camera": before, "scratch": scratch, "warm": warm})
        results["warm_start"] = runs
        print(f"\nCamera moved {MOVE_DEG} deg (intrinsic x-y-z) and {MOVE_M} m; both to the stop rule "
              "(held-out 0.99, median <= 2 mm):\n")  # fmt: skip
        print("| seed | fixed model before | scratch episodes | scratch s | warm episodes | warm s | warm / scratch | warm held-out |")
        print("|---|---|---|---|---|---|---|---|")
        for r in runs:
            s, w = r["scratch"], r["warm"]
            print(f"| {r['seed']} | {r['fixed_model_on_moved_camera']['success_rate']:.3f} | {s['episodes']} | "
                  f"{s['train_seconds']:.0f} | {w['episodes']} | {w['train_seconds']:.0f} | "
                  f"{w['episodes'] / s['episodes']:.3f} | {w['success_rate']:.3f} |")  # fmt: skip
        ratio = statistics.median(r["warm"]["episodes"] / r["scratch"]["episodes"] for r in runs)
        print(f"\nmedian warm / scratch episodes: {ratio:.3f}")
    (args.out / "results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
