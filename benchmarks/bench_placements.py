"""New camera placements, measured: a randomised-camera model against the fixed-camera one on
unseen placements, and warm start against training from scratch for a moved camera.

    python benchmarks/bench_placements.py --out runs/placements            # everything
    python benchmarks/bench_placements.py --out runs/placements --skip-warm-start

1. Trains the default 3-D DASS model (fixed camera) and the ``randomised-camera`` recipe's
   (``camera.randomise`` +-20 deg about each camera axis, +-10 cm along each base axis), both seed
   0, each to its stop rule (validation success 0.99, the recipe's 0.995, with a median <= 2 mm)
   or the budget.
2. Evaluates both on the same 200 random unseen placements x 20 targets (at the spec's tolerance,
   2 mm by default), in the trained range and in two wider ones (+-30 and +-45 deg).
3. Moves the camera ``--move-deg`` (15) about its x axis and 10 cm along base x, and trains for it from
   scratch and warm-started from the fixed model, on the same seeds: the training episodes until
   held-out success first reaches 0.99 at the tolerance, and until the default stop rule (0.99
   with a median <= 2 mm), and their ratios.

Models are kept in ``--out`` (policy.pt, metrics.json), and a finished model is not trained again,
so a run can be resumed; it is reused whatever the flags say, so use a new ``--out`` after
changing ``--max-seconds``. Prints markdown tables and writes ``--out``/results.json.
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

from services.learning.evaluation import evaluate, evaluate_placements
from services.learning.learners import load_policy
from services.learning.training import VALIDATION_EPISODES, train
from services.recipes import recipe_spec
from services.spec import CameraRange, JobSpec
from services.task.camera import quaternion_from_R

SPAN = CameraRange(rotation_deg=20.0, position_m=0.1)
# Beyond the trained range: where a fixed-camera policy's closed loop stops coping.
WIDER = (CameraRange(rotation_deg=30.0, position_m=0.1), CameraRange(rotation_deg=45.0, position_m=0.1))
MOVE_M = (0.1, 0.0, 0.0)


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
    print(
        f"trained {name}: {result.metrics['episodes']} episodes, {time.perf_counter() - t0:.0f} s, "
        f"stopped by {result.metrics['stopped_by']}",
        flush=True,
    )
    return result.policy, dict(result.metrics)


def episodes_to_success(
    spec: JobSpec, init=None, check_every: int = 250, cap_s: float = 300.0
) -> dict[str, Any]:
    """Training episodes until held-out success (300 targets, the validation seed) first reaches
    0.99 at the tolerance, checked before training and every ``check_every`` episodes."""
    from services.learning.training import learn

    if init is not None and evaluate(init, spec, 300, spec.eval_seed + 1)["success_rate"] >= 0.99:
        return {"episodes": 0, "seconds": 0.0}
    state: dict[str, Any] = {"episodes": 0, "next": check_every, "reached": None, "t": 0.0}
    resumed = time.perf_counter()

    def on_rollout(rollout, live) -> bool:
        nonlocal resumed
        state["t"] += time.perf_counter() - resumed
        state["episodes"] += len(rollout.episodes)
        if state["episodes"] >= state["next"]:
            state["next"] = state["episodes"] + check_every
            if evaluate(live, spec, 300, spec.eval_seed + 1)["success_rate"] >= 0.99:
                state["reached"] = {"episodes": state["episodes"], "seconds": state["t"]}
                return False
        resumed = time.perf_counter()
        return state["t"] < cap_s

    learn(spec, on_rollout, init)
    return state["reached"] or {"episodes": None, "seconds": None, "capped_at_episodes": state["episodes"]}


def moved_spec(base: JobSpec, seed: int, move_deg: float) -> JobSpec:
    camera = base.camera.pose()
    moved = camera.moved((move_deg, 0.0, 0.0), MOVE_M)
    return base.model_copy(
        update={
            "seed": seed,
            "camera": base.camera.model_copy(
                update={
                    "position_m": tuple(moved.position_m),
                    "quaternion_wxyz": tuple(quaternion_from_R(moved.R_base_cam)),
                }
            ),
        }
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--placements", type=int, default=200)
    parser.add_argument("--targets", type=int, default=20)
    parser.add_argument("--placement-seed", type=int, default=2_000_003, help="unseen in training")
    parser.add_argument("--warm-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--max-seconds", type=float, default=900.0, help="budget of each training")
    parser.add_argument("--move-deg", type=float, default=15.0, help="warm start: the camera's turn")
    parser.add_argument("--skip-warm-start", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        f"machine: nproc {os.cpu_count()}, {platform.processor() or platform.machine()}, "
        f"python {platform.python_version()}, load {os.getloadavg()}",
        flush=True,
    )
    budget = {"max_seconds": args.max_seconds}
    fixed_spec = JobSpec.model_validate({"budget": budget})
    randomised_spec = recipe_spec("randomised-camera", {"budget": budget})  # the product's recipe
    assert randomised_spec.camera.randomise == SPAN
    results: dict[str, Any] = {"settings": vars(args) | {"out": str(args.out)}}

    rows = []
    for name, spec in (("fixed", fixed_spec), ("randomised", randomised_spec)):
        policy, metrics = trained(args.out, name, spec)
        results[name] = {"training": metrics}
        for span in (SPAN, *WIDER):
            unseen = evaluate_placements(
                policy, spec, span, args.placements, args.targets, args.placement_seed
            )
            rows.append((name, metrics, span, unseen))
            results[name][f"unseen_{span.rotation_deg:g}deg_{span.position_m:g}m"] = unseen
    print(
        f"\n{args.placements} unseen placements x {args.targets} targets, 3-D, "
        f"{fixed_spec.tolerance_m * 1000:g} mm (the randomised model trained on +-{SPAN.rotation_deg:g} "
        f"deg, +-{SPAN.position_m:g} m):\n"
    )
    print(
        "| model | training episodes | training s | placements | success | median mm | p95 mm | "
        "worst placement | placements < 0.95 |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, m, span, u in rows:
        print(
            f"| {name} | {m['episodes']} | {m['train_seconds']:.0f} | +-{span.rotation_deg:g} deg, "
            f"+-{span.position_m:g} m | {u['success_rate']:.3f} | {u['median_error_mm']:.2f} | "
            f"{u['p95_error_mm']:.2f} | {u['placement_success_min']:.2f} | {u['placements_below_0.95']} |"
        )

    if not args.skip_warm_start:
        fixed_policy, _ = trained(args.out, "fixed", fixed_spec)
        runs = []
        for seed in args.warm_seeds:
            spec = moved_spec(fixed_spec, seed, args.move_deg)
            before = evaluate(fixed_policy, spec)
            _, scratch = trained(args.out, f"moved{args.move_deg:g}-scratch-{seed}", spec)
            _, warm = trained(args.out, f"moved{args.move_deg:g}-warm-{seed}", spec, init=fixed_policy)
            first = {"scratch": episodes_to_success(spec), "warm": episodes_to_success(spec, fixed_policy)}
            runs.append(
                {
                    "seed": seed,
                    "fixed_model_on_moved_camera": before,
                    "scratch": scratch,
                    "warm": warm,
                    "to_0.99": first,
                }
            )
        results["warm_start"] = runs
        print(
            f"\nCamera turned {args.move_deg:g} deg about its x axis and moved {MOVE_M} m. 'to 0.99': "
            f"training episodes until held-out success first reaches 0.99 at "
            f"{fixed_spec.tolerance_m * 1000:g} mm (300 targets, checked before training and every 250 "
            "episodes); 'stop rule': until the default stop rule (0.99 and median <= 2 mm on the "
            f"validation's {VALIDATION_EPISODES} targets):\n"
        )
        print(
            "| seed | fixed model before (success, median mm) | scratch to 0.99 | warm to 0.99 | "
            "scratch to stop rule | warm to stop rule | warm / scratch (stop rule) | warm held-out |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for r in runs:
            s, w, b, f = r["scratch"], r["warm"], r["fixed_model_on_moved_camera"], r["to_0.99"]
            print(
                f"| {r['seed']} | {b['success_rate']:.3f}, {b['median_error_mm']:.2f} | "
                f"{f['scratch']['episodes']} | {f['warm']['episodes']} | "
                f"{s['episodes']} ({s['train_seconds']:.0f} s) | "
                f"{w['episodes']} ({w['train_seconds']:.0f} s) | {w['episodes'] / s['episodes']:.3f} | "
                f"{w['success_rate']:.3f}, {w['median_error_mm']:.2f} mm |"
            )
        ratio = statistics.median(r["warm"]["episodes"] / r["scratch"]["episodes"] for r in runs)
        print(f"\nmedian warm / scratch episodes to the stop rule: {ratio:.3f}")
    (args.out / "results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
