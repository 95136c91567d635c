"""The whole cell from pixels, planned: ``handeye drive --camera rendered --mode reach`` on hidden
camera placements, judged by the cell's own truth.

    python benchmarks/bench_pixels_planned.py                        # trains a model through a job
    python benchmarks/bench_pixels_planned.py --api http://127.0.0.1:8000 --model ID

Without ``--api`` it starts its own service (a throwaway redis-server, the API and one worker on
loopback, SQLite in a temporary directory) and trains ``bench_pixels.PIXELS_JOB`` for
``--train-seconds`` (the policy only drives a target the calibration cannot: a short budget
will do). Then for each hidden placement (seeds ``--first-seed`` on, within +-15 deg / 8 cm of the
model's camera; seeds 0-20 were used while building this, the default 100 on were not) one
session, ``services.cell.drive.drive(mode="reach")`` from rendered 1280x960 frames: the pivot
finds the needle tip on the tool's markers, ``POST /calibrations/plan`` chooses the poses until
its sigma goal (each pose sampled once, a pose where the tool is hidden left out), the samples
are fitted, then ``--targets`` targets are reached through the calibration (one sighting, one
movej, a verifying ``/act`` that judges the tip by the camera and by the joints through the
calibration; the policy only if that is not done): each target's error by the truth is a touch.

Prints a markdown table and one JSON line; writes ``--out`` (benchmarks/results/pixels_planned.json).
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bench_drive import train_model
from bench_pixels import PIXELS_JOB
from stack import Stack, write_result

from services.cell.cells import VisionOptions
from services.cell.drive import drive


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--api", help="a running service (default: start one and train the model)")
    parser.add_argument("--model", help="a model id on --api (default: train PIXELS_JOB)")
    parser.add_argument("--placements", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--targets", type=int, default=20)
    parser.add_argument("--offset-deg", type=float, default=15.0)
    parser.add_argument("--offset-m", type=float, default=0.08)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--train-seconds", type=float, default=120.0)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "pixels_planned.json"))
    args = parser.parse_args(argv)
    if args.model and not args.api:
        parser.error("--model needs --api")

    started = time.perf_counter()
    stack = None
    rows = []
    try:
        if args.api is None:
            stack = Stack(Path(tempfile.mkdtemp(prefix="bench-pixels-planned-")), workers=1)
            base_url = stack.base_url
        else:
            base_url = args.api
        job = PIXELS_JOB | {"budget": {"max_seconds": args.train_seconds}}
        model_id = args.model or train_model(base_url, job)
        for seed in range(args.first_seed, args.first_seed + args.placements):
            report = drive(
                base_url,
                model_id,
                targets=args.targets,
                camera_offset_deg=args.offset_deg,
                camera_offset_m=args.offset_m,
                seed=seed,
                touches=0,  # reach mode's targets are its touches
                progress=False,
                out=io.StringIO(),
                camera="rendered",
                vision=VisionOptions(frames=args.frames),
                mode="reach",
            )
            report["calibrated_in_moves"] = report["tip_offset_moves"] + report["calibration_moves"]
            rows.append(report)
            print(
                f"placement {seed}: calibrated in {report['calibrated_in_moves']} moves "
                f"({report['tip_offset_moves']} pivot), {report['rotation_error_deg']:.4f} deg / "
                f"{report['translation_error_mm']:.3f} mm (sigma {report['rotation_sigma_deg']:.4f} / "
                f"{report['translation_sigma_mm']:.3f}); reached {report['reached_fraction']:.2f} at "
                f"{report['reach_moves_per_target']:.2f} moves a target, done {report['done_fraction']:.2f} "
                f"({report['done_but_missed']} wrong), median {report['median_error_mm']:.2f} mm, "
                f"{report['wall_s']:.0f} s",
                flush=True,
            )
    finally:
        if stack is not None:
            stack.stop()

    def covered(r: dict) -> bool:
        return bool(r["rotation_within_3_sigma"] and r["translation_within_3_sigma"])

    episodes = [e for r in rows for e in r["episodes"]]
    ratios = [r["translation_error_mm"] / r["translation_sigma_mm"] for r in rows]
    summary = {
        "placements": len(rows),
        "seeds": [args.first_seed, args.first_seed + args.placements - 1],
        "calibrated_in_moves_median": statistics.median(r["calibrated_in_moves"] for r in rows),
        "calibrated_in_moves_max": max(r["calibrated_in_moves"] for r in rows),
        "rotation_error_deg_median": statistics.median(r["rotation_error_deg"] for r in rows),
        "rotation_error_deg_max": max(r["rotation_error_deg"] for r in rows),
        "translation_error_mm_median": statistics.median(r["translation_error_mm"] for r in rows),
        "translation_error_mm_max": max(r["translation_error_mm"] for r in rows),
        "within_3_sigma": sum(covered(r) for r in rows),
        "translation_error_over_sigma_median": statistics.median(ratios),
        "targets": len(episodes),
        "reached_fraction_overall": statistics.mean(e["reached"] for e in episodes),
        "reach_moves_per_target": statistics.mean(e["steps"] for e in episodes),
        "through_calibration": sum(e["transform_moves"] for e in episodes),
        "done_fraction": statistics.mean(e["done"] for e in episodes),
        "done_but_missed": sum(r["done_but_missed"] for r in rows),
        "reach_median_error_mm": statistics.median(e["error_mm"] for e in episodes),
        "seconds": round(time.perf_counter() - started, 1),
    }
    print(
        "\n| placement | moves to calibrate | rot err deg | trans err mm | 3 sigma | reached | "
        "moves a target | done | median mm |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for seed, r in enumerate(rows, start=args.first_seed):
        print(
            f"| {seed} | {r['calibrated_in_moves']} | {r['rotation_error_deg']:.4f} | "
            f"{r['translation_error_mm']:.3f} | {'yes' if covered(r) else 'no'} | "
            f"{r['reached_fraction']:.2f} | {r['reach_moves_per_target']:.2f} | {r['done_fraction']:.2f} | "
            f"{r['median_error_mm']:.2f} |"
        )
    print("\n" + json.dumps(summary))
    for r in rows:
        r.pop("episodes")
    write_result(args.out, args, model_id=model_id, summary=summary, placements=rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
