"""The closed loop from pixels, end to end: a randomised-camera model driving rendered cells whose
camera placement only the cell knows, through markers, the way ``handeye drive --camera rendered``
does.

    python benchmarks/bench_pixels.py                               # trains the model through a job
    python benchmarks/bench_pixels.py --api http://127.0.0.1:8000 --model ID

Without ``--api`` it starts its own service (a throwaway redis-server, the API and one worker on
loopback, SQLite in a temporary directory) and trains ``PIXELS_JOB`` there through ``POST /jobs``.
Then for each of ``--placements`` hidden placements (seeds 0..N-1) ``services.cell.drive.drive``
with ``camera="rendered"``: a pivot calibration finds the needle tip on the tool's markers (its
moves counted), ``--targets`` episodes are driven from rendered 1280x960 frames (60 degree
vertical field of view, lens k1 = -0.08, k2 = 0.02, 2 grey levels of sensor noise, ``--frames``
frames a sighting), the sightings with their covariances calibrate the camera, and ``--touches``
targets are touched through that calibration. Everything is judged by the cell's own truth.

Prints a markdown table and one JSON line; writes ``--out`` (benchmarks/results/pixels.json).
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
from stack import Stack, write_result

from services.cell.cells import VisionOptions
from services.cell.drive import drive
from services.recipes import RECIPES

# The model: the pixel-cell recipe (services/recipes.py says why its numbers). 480 s (the robot in
# the loop's) was 0.58M env steps on a loaded machine, and one placement of ten then reached 0.85
# even with a noiseless point camera: the policy, not the vision.
PIXELS_JOB: dict = RECIPES["pixel-cell"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--api", help="a running service (default: start one and train the model)")
    parser.add_argument("--model", help="a model id on --api (default: train PIXELS_JOB)")
    parser.add_argument("--placements", type=int, default=10)
    parser.add_argument("--targets", type=int, default=20)
    parser.add_argument("--touches", type=int, default=10)
    parser.add_argument("--offset-deg", type=float, default=15.0)
    parser.add_argument("--offset-m", type=float, default=0.08)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--train-seconds", type=float, default=PIXELS_JOB["budget"]["max_seconds"])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "pixels.json"))
    args = parser.parse_args(argv)
    if args.model and not args.api:
        parser.error("--model needs --api")

    started = time.perf_counter()
    stack = None
    rows = []
    try:
        if args.api is None:
            stack = Stack(Path(tempfile.mkdtemp(prefix="bench-pixels-")), workers=1)
            base_url = stack.base_url
        else:
            base_url = args.api
        job = PIXELS_JOB | {"budget": {"max_seconds": args.train_seconds}}
        model_id = args.model or train_model(base_url, job)
        for seed in range(args.placements):
            report = drive(
                base_url,
                model_id,
                targets=args.targets,
                camera_offset_deg=args.offset_deg,
                camera_offset_m=args.offset_m,
                seed=seed,
                touches=args.touches,
                progress=False,
                out=io.StringIO(),
                camera="rendered",
                vision=VisionOptions(frames=args.frames),
            )
            rows.append(report)
            print(
                f"placement {seed}: reached {report['reached_fraction']:.3f}, "
                f"median {report['median_error_mm']:.2f} mm, "
                f"done {report['done_fraction']:.2f} ({report['done_but_missed']} wrong), unseen "
                f"{report['unseen_episodes']}, calibration {report['rotation_error_deg']:.4f} deg / "
                f"{report['translation_error_mm']:.3f} mm, tip offset error {report['tip_offset_error_mm']}, "
                f"moves {report['moves']}, {report['wall_s']:.0f} s",
                flush=True,
            )
    finally:
        if stack is not None:
            stack.stop()

    def covered(r: dict) -> bool:
        return bool(r["rotation_within_3_sigma"] and r["translation_within_3_sigma"])

    episodes = [e for r in rows for e in r["episodes"]]
    summary = {
        "placements": len(rows),
        "targets_each": args.targets,
        "reached_fraction_overall": statistics.mean(e["reached"] for e in episodes),
        "reached_fraction_min": min(r["reached_fraction"] for r in rows),
        "median_error_mm": statistics.median(e["error_mm"] for e in episodes),
        "done_fraction": statistics.mean(e["done"] for e in episodes),
        "done_but_missed": sum(r["done_but_missed"] for r in rows),
        "unseen_episodes": sum(r["unseen_episodes"] for r in rows),
        "mean_steps": statistics.mean(e["steps"] for e in episodes),
        "rotation_error_deg_median": statistics.median(r["rotation_error_deg"] for r in rows),
        "rotation_error_deg_max": max(r["rotation_error_deg"] for r in rows),
        "translation_error_mm_median": statistics.median(r["translation_error_mm"] for r in rows),
        "translation_error_mm_max": max(r["translation_error_mm"] for r in rows),
        "sigma_coverage_3sigma": sum(covered(r) for r in rows) / len(rows),
        "tip_offset_error_mm_max": max(max(r["tip_offset_error_mm"].values()) for r in rows),
        "touch_median_error_mm_median": statistics.median(r["touch_median_error_mm"] for r in rows),
        "moves_per_placement": statistics.mean(r["moves"] for r in rows),
        "vision_sigma_mm": {
            k: statistics.median(r["vision_sigma_mm"][k] for r in rows) for k in rows[0]["vision_sigma_mm"]
        },
        "noise_warning": next((r["noise_warning"] for r in rows if r["noise_warning"]), None),
        "seconds": round(time.perf_counter() - started, 1),
    }
    print(
        "\n| placement | reached | median mm | done | unseen | rot err deg | trans err mm | 3 sigma | "
        "tip offset mm | touch mm | moves |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for seed, r in enumerate(rows):
        print(
            f"| {seed} | {r['reached_fraction']:.3f} | {r['median_error_mm']:.2f} | "
            f"{r['done_fraction']:.2f} | "
            f"{r['unseen_episodes']} | {r['rotation_error_deg']:.4f} | {r['translation_error_mm']:.3f} | "
            f"{'yes' if covered(r) else 'no'} | {max(r['tip_offset_error_mm'].values()):.3f} | "
            f"{r['touch_median_error_mm']:.2f} | {r['moves']} |"
        )
    print("\n" + json.dumps(summary))
    for r in rows:
        r.pop("episodes")
    write_result(args.out, args, model_id=model_id, summary=summary, placements=rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
