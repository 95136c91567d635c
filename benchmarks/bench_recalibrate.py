"""A camera that moved after its calibration: found by the check, calibrated anew, moves counted.

    python benchmarks/bench_recalibrate.py --api URL --model ID

For each of ``--placements`` cells (seeds 0..N-1, hidden placements in ``--offset-deg`` /
``--offset-m``, the point camera at ``--noise-mm``): ``handeye drive --mode calibrate`` stores a
calibration; then the camera stands elsewhere (the placement of seed + 100, as a bumped camera
would) and ``--mode reach --calibration-id`` checks the stored calibration (3 moves), finds it
moved and calibrates anew from those 3 samples to ``--sigma-deg`` / ``--sigma-mm``, then reaches
``--targets`` targets through the new calibration. Moves of the re-calibration include the check's;
errors are by the cell's truth.

Prints one line a placement and one JSON line; writes ``--out`` (benchmarks/results/recalibrate.json).
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from stack import write_result

from services.cell.client import HandEyeClient
from services.cell.drive import drive
from services.cell.planned import CalibrationGoal


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--api", required=True, help="a running service")
    parser.add_argument("--model", required=True, help="a randomised-camera model id on --api")
    parser.add_argument("--placements", type=int, default=20)
    parser.add_argument("--noise-mm", type=float, default=0.5)
    parser.add_argument("--offset-deg", type=float, default=15.0)
    parser.add_argument("--offset-m", type=float, default=0.08)
    parser.add_argument("--sigma-deg", type=float, default=0.06)
    parser.add_argument("--sigma-mm", type=float, default=0.8)
    parser.add_argument("--targets", type=int, default=5)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "recalibrate.json"))
    args = parser.parse_args(argv)
    started = time.perf_counter()
    api = HandEyeClient(args.api)
    rows: list[dict[str, Any]] = []
    for seed in range(args.placements):
        common: dict[str, Any] = {
            "camera_offset_deg": args.offset_deg, "camera_offset_m": args.offset_m, "noise_mm": args.noise_mm,
            "progress": False, "out": io.StringIO(), "client": api,
        }  # fmt: skip
        first = drive(args.api, args.model, seed=seed, touches=0, mode="calibrate", **common)
        goal = CalibrationGoal(args.sigma_deg, args.sigma_mm)
        again = drive(args.api, args.model, seed=seed + 100, targets=args.targets, mode="reach",
                      calibration_id=first["calibration_id"], goal=goal, **common)  # fmt: skip
        row = {
            "placement": seed,
            "first_moves": first["calibration_moves"],
            "found_moved": again["check"]["moved"],
            "recalibration_moves": again["check"]["check_moves"] + again["calibration_moves"],
            "rotation_error_deg": again["rotation_error_deg"],
            "translation_error_mm": again["translation_error_mm"],
            "within_3_sigma": bool(again["rotation_within_3_sigma"] and again["translation_within_3_sigma"]),
            "reach_median_error_mm": again["median_error_mm"],
            "reach_moves_per_target": again["reach_moves_per_target"],
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    moves = [r["recalibration_moves"] for r in rows]
    rotation = [r["rotation_error_deg"] for r in rows]
    translation = [r["translation_error_mm"] for r in rows]
    summary = {
        "placements": len(rows),
        "found_moved": sum(r["found_moved"] for r in rows),
        "recalibration_moves_median": statistics.median(moves),
        "recalibration_moves_max": max(moves),
        "rotation_error_deg_median": statistics.median(rotation),
        "rotation_error_deg_max": max(rotation),
        "translation_error_mm_median": statistics.median(translation),
        "translation_error_mm_max": max(translation),
        "within_0.1deg_1mm": sum(a <= 0.1 and b <= 1.0 for a, b in zip(rotation, translation, strict=True)),
        "within_3_sigma": sum(r["within_3_sigma"] for r in rows),
        "reach_median_error_mm": statistics.median(r["reach_median_error_mm"] for r in rows),
        "seconds": round(time.perf_counter() - started, 1),
    }
    print(json.dumps(summary))
    write_result(args.out, args, summary=summary, rows=rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
