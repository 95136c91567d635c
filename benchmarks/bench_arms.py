"""A cell whose arm is off its nominal DH, which the service does not know: the closed loop, the
calibration from its sightings with and without the arm's kinematics, and whether its sigmas say so.

    python benchmarks/bench_arms.py --api URL --model ID      # a randomised-camera model
    python benchmarks/bench_arms.py                            # trains bench_drive's DRIVE_JOB first

For each of ``--placements`` hidden placements (seeds 0..N-1, drawn in ``--offset-deg`` /
``--offset-m``) the simulated cell's arm is the model's arm off its DH by a seeded made-up factory
calibration (services/robot/arm_calibration.perturbed_arm, seed 100 + placement: each a and d by
up to 2 mm, each joint zero by up to 0.05 deg), its point camera at ``--noise-mm``:

1. ``handeye drive --sim-arm-error``: ``--targets`` episodes through ``/act`` (the service knows
   only the nominal arm), reached by the cell's truth; the calibration from every settled pose's
   sighting (nominal DH, with the service's allowance for an uncalibrated arm): its error against
   the true camera, and whether 3 sigma covers it; the touch test through it;
2. the same samples posted again with the cell's true kinematics (its calibration.conf deltas):
   the calibration's error then;
3. a second session on the same cell with those kinematics sent (``handeye drive --kinematics``):
   its touch test through its calibration, whose joint goals /predict solves on that arm.

Prints a table and one JSON line; writes ``--out`` (benchmarks/results/arms.json).
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_drive import DRIVE_JOB, train_model
from stack import Stack, write_result

from services.calibration.fit import pose_errors
from services.cell.client import HandEyeClient, Sample
from services.cell.drive import draw_placement, drive
from services.cell.model_geometry import ModelGeometry
from services.robot.arm_calibration import random_deltas

ARM_SEED_OFFSET = 100


def placement(base_url: str, model_id: str, geometry: ModelGeometry, seed: int, args) -> dict[str, Any]:
    arm_seed = ARM_SEED_OFFSET + seed

    def session(**kwargs: Any) -> dict[str, Any]:  # handeye drive on this placement's cell
        return drive(
            base_url,
            model_id,
            targets=args.targets,
            camera_offset_deg=args.offset_deg,
            camera_offset_m=args.offset_m,
            noise_mm=args.noise_mm,
            seed=seed,
            touches=args.touches,
            progress=False,
            out=io.StringIO(),
            sim_arm_error=arm_seed,
            **kwargs,
        )

    report = session()
    report.pop("episodes")
    camera, _, _ = draw_placement(geometry.nominal_camera, args.offset_deg, args.offset_m, seed)
    api = HandEyeClient(base_url, kinematics={"deltas": random_deltas(arm_seed)})
    stored = api.calibration(report["calibration_id"])
    samples = [Sample(s["tip_cam_m"], s["joints_rad"], s.get("tip_cov_cam_mm2")) for s in stored["samples"]]
    known = api.calibrate(samples, model_id=model_id)
    with_kinematics = session(kinematics={"deltas": random_deltas(arm_seed)})
    rotation_deg, translation_mm = pose_errors(np.asarray(known["T_base_cam"]), camera.T_base_cam)
    covered = (
        report["rotation_error_deg"] <= 3 * report["rotation_sigma_deg"]
        and report["translation_error_mm"] <= 3 * report["translation_sigma_mm"]
    )
    return {
        "seed": seed,
        "arm_seed": arm_seed,
        "reached_fraction": report["reached_fraction"],
        "median_error_mm": report["median_error_mm"],
        "done_but_missed": report["done_but_missed"],
        "moves": report["moves"],
        "nominal": {
            "rotation_error_deg": report["rotation_error_deg"],
            "translation_error_mm": report["translation_error_mm"],
            "rotation_sigma_deg": report["rotation_sigma_deg"],
            "translation_sigma_mm": report["translation_sigma_mm"],
            "kinematic_rotation_sigma_deg": stored["kinematic_rotation_sigma_deg"],
            "kinematic_translation_sigma_mm": stored["kinematic_translation_sigma_mm"],
            "covered_3sigma": covered,
            "touch_median_error_mm": report["touch_median_error_mm"],
        },
        "kinematics_given": {
            "rotation_error_deg": rotation_deg,
            "translation_error_mm": translation_mm,
            "rotation_sigma_deg": known["rotation_sigma_deg"],
            "translation_sigma_mm": known["translation_sigma_mm"],
            "session_touch_median_error_mm": with_kinematics["touch_median_error_mm"],
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--api", help="a running service (default: start one and train DRIVE_JOB)")
    parser.add_argument("--model", help="a randomised-camera model id on --api")
    parser.add_argument("--placements", type=int, default=10)
    parser.add_argument("--targets", type=int, default=20)
    parser.add_argument("--touches", type=int, default=10)
    parser.add_argument("--noise-mm", type=float, default=0.5)
    parser.add_argument("--offset-deg", type=float, default=15.0)
    parser.add_argument("--offset-m", type=float, default=0.08)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "arms.json"))
    args = parser.parse_args(argv)
    if args.model and not args.api:
        parser.error("--model needs --api")
    started = time.perf_counter()
    stack = None
    rows = []
    try:
        if args.api is None:
            stack = Stack(Path(tempfile.mkdtemp(prefix="bench-arms-")), workers=1)
        base_url = args.api or stack.base_url  # type: ignore[union-attr]
        model_id = args.model or train_model(base_url, DRIVE_JOB)
        geometry = ModelGeometry.from_record(HandEyeClient(base_url).model(model_id))
        for seed in range(args.placements):
            row = placement(base_url, model_id, geometry, seed, args)
            rows.append(row)
            n, k = row["nominal"], row["kinematics_given"]
            print(
                f"placement {seed}: reached {row['reached_fraction']:.3f}; nominal DH "
                f"{n['rotation_error_deg']:.3f} deg / {n['translation_error_mm']:.2f} mm (sigma "
                f"{n['rotation_sigma_deg']:.3f} / {n['translation_sigma_mm']:.2f}, "
                f"covered {n['covered_3sigma']}); "
                f"kinematics given {k['rotation_error_deg']:.3f} deg / {k['translation_error_mm']:.2f} mm, "
                f"touches through its session's calibration {k['session_touch_median_error_mm']:.2f} mm",
                flush=True,
            )
    finally:
        if stack is not None:
            stack.stop()

    def median(part: str, key: str) -> float:
        return statistics.median(r[part][key] for r in rows)

    def worst(part: str, key: str) -> float:
        return max(r[part][key] for r in rows)

    summary = {
        "placements": len(rows),
        "targets_each": args.targets,
        "noise_mm": args.noise_mm,
        "reached_fraction_overall": statistics.mean(r["reached_fraction"] for r in rows),
        "done_but_missed": sum(r["done_but_missed"] or 0 for r in rows),
        "nominal_rotation_error_deg_median": median("nominal", "rotation_error_deg"),
        "nominal_translation_error_mm_median": median("nominal", "translation_error_mm"),
        "nominal_rotation_error_deg_worst": worst("nominal", "rotation_error_deg"),
        "nominal_translation_error_mm_worst": worst("nominal", "translation_error_mm"),
        "nominal_covered_3sigma": sum(r["nominal"]["covered_3sigma"] for r in rows),
        "nominal_touch_median_error_mm": median("nominal", "touch_median_error_mm"),
        "known_rotation_error_deg_median": median("kinematics_given", "rotation_error_deg"),
        "known_translation_error_mm_median": median("kinematics_given", "translation_error_mm"),
        "known_rotation_error_deg_worst": worst("kinematics_given", "rotation_error_deg"),
        "known_translation_error_mm_worst": worst("kinematics_given", "translation_error_mm"),
        "known_touch_median_error_mm": median("kinematics_given", "session_touch_median_error_mm"),
        "moves_median": statistics.median(r["moves"] for r in rows),
        "seconds": round(time.perf_counter() - started, 1),
    }
    print(json.dumps(summary))
    write_result(args.out, args, summary=summary, placements=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
