"""Robot moves to a calibration, by the cell's truth: planned poses against random ones and against
the policy's episodes, then reach through the calibration, and a camera bump found.

    python benchmarks/bench_calibrate.py --api URL --model ID      # a randomised-camera model
    python benchmarks/bench_calibrate.py                            # trains bench_drive's DRIVE_JOB first

For each of ``--placements`` hidden placements (seeds 0..N-1, drawn in ``--offset-deg`` /
``--offset-m``) and each camera noise of ``--noise-mm`` (std per axis of each seen point, the
simulated cell's point camera), over HTTP:

1. planned: ``handeye drive --mode calibrate`` (``POST /calibrations/plan`` until the sigma goal,
   ``--sigma-deg`` / ``--sigma-mm``), no touches: moves, error, whether 3 sigma covers it;
2. random: ``--random-poses`` tips uniform in the box (what an easy_handeye user takes), one move
   each, posted with their covariances;
3. episodes: ``handeye drive`` (today's mode) with ``--episode-targets`` targets, every settled
   pose's sighting posted: moves, error;
4. reach: after the planned calibration, ``--reach-targets`` targets through it
   (``--mode reach`` with that calibration's id: a 3-move check, then one move a target);
5. bump: the camera turned 1 degree, or shifted 5 mm, then ``POST /calibrations/{id}/check``
   with 1, 3 and 5 new samples; and ``--unmoved-checks`` checks of the unmoved camera (5 samples
   each), counted as false alarms.

Prints tables and one JSON line; writes ``--out`` (benchmarks/results/calibrate.json).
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
from typing import Any

import numpy as np
from bench_drive import DRIVE_JOB, train_model
from stack import Stack, write_result

from services.calibration.fit import pose_errors
from services.cell.client import HandEyeClient, Sample
from services.cell.drive import draw_placement, drive
from services.cell.model_geometry import ModelGeometry
from services.cell.planned import CalibrationGoal
from services.cell.simulated import SimulatedCell
from services.robot import kinematics
from services.task.camera import CameraPose


def cell_samples(
    cell: SimulatedCell, tips_base_m: np.ndarray, home: np.ndarray, noise_mm: float
) -> list[Sample]:
    """One move and one sighting at each tip (needle vertical, IK from home)."""
    samples = []
    cov = np.eye(3) * noise_mm**2
    for tip in tips_base_m:
        cell.movej(kinematics.ik(tip, home), long_move=True)
        _, tip_cam_m = cell.see()
        samples.append(Sample(tip_cam_m, cell.joints_rad(), cov))
    return samples


def random_poses(api: HandEyeClient, model_id: str, geometry: ModelGeometry, camera: CameraPose,
                 noise_mm: float, n: int, seed: int) -> dict[str, Any]:  # fmt: skip
    tips = np.random.default_rng([seed, 7]).uniform(geometry.box_lo_m, geometry.box_hi_m, (n, 3))
    with SimulatedCell(camera, noise_mm, seed=[seed, 8], q_start_rad=geometry.home_joints_rad) as cell:
        cell.place_target(geometry.box_centre_m)
        samples = cell_samples(cell, tips, geometry.home_joints_rad, noise_mm)
    answer = api.calibrate(samples, model_id=model_id)
    rotation, translation = pose_errors(np.asarray(answer["T_base_cam"]), camera.T_base_cam)
    return {"moves": n, "rotation_error_deg": rotation, "translation_error_mm": translation,
            "rotation_sigma_deg": answer["rotation_sigma_model_deg"],
            "translation_sigma_mm": answer["translation_sigma_model_mm"]}  # fmt: skip


def bump_checks(api: HandEyeClient, calibration_id: str, geometry: ModelGeometry, camera: CameraPose,
                noise_mm: float, seed: int, unmoved: int) -> dict[str, Any]:  # fmt: skip
    """Which bumps a check finds from 1, 3, 5 samples, and the unmoved camera's false alarms."""
    rng = np.random.default_rng([seed, 9])
    found: dict[str, dict[int, bool]] = {}
    bumps = {
        "turned_1deg": camera.moved((1.0, 0, 0), (0, 0, 0)),
        "shifted_5mm": camera.moved((0, 0, 0), (0.005, 0, 0)),
    }
    alarms = 0
    for name, moved in [*bumps.items(), ("unmoved", camera)]:
        with SimulatedCell(moved, noise_mm, seed=[seed, 10], q_start_rad=geometry.home_joints_rad) as cell:
            cell.place_target(geometry.box_centre_m)
            rounds = [(n, 1) for n in (1, 3, 5)] if name != "unmoved" else [(5, unmoved)]
            for n, repeats in rounds:
                for _ in range(repeats):
                    tips = rng.uniform(geometry.box_lo_m, geometry.box_hi_m, (n, 3))
                    answer = api.check(
                        calibration_id, cell_samples(cell, tips, geometry.home_joints_rad, noise_mm)
                    )
                    if name == "unmoved":
                        alarms += answer["moved"]
                    else:
                        found.setdefault(name, {})[n] = answer["moved"]
    return {"found": found, "false_alarms": alarms, "unmoved_checks": unmoved}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--api", help="a running service (default: start one and train DRIVE_JOB)")
    parser.add_argument("--model", help="a randomised-camera model id on --api")
    parser.add_argument("--placements", type=int, default=20)
    parser.add_argument("--noise-mm", type=float, nargs="+", default=[0.5, 1.0])
    parser.add_argument("--offset-deg", type=float, default=15.0)
    parser.add_argument("--offset-m", type=float, default=0.08)
    parser.add_argument("--sigma-deg", type=float, default=CalibrationGoal().sigma_deg)
    parser.add_argument("--sigma-mm", type=float, default=CalibrationGoal().sigma_mm)
    parser.add_argument("--max-moves", type=int, default=200)
    parser.add_argument("--random-poses", type=int, default=20)
    parser.add_argument("--episode-targets", type=int, default=20)
    parser.add_argument("--reach-targets", type=int, default=10)
    parser.add_argument("--unmoved-checks", type=int, default=50)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "calibrate.json"))
    args = parser.parse_args(argv)
    if args.model and not args.api:
        parser.error("--model needs --api")
    started = time.perf_counter()
    stack = None
    rows: list[dict[str, Any]] = []
    try:
        if args.api is None:
            stack = Stack(Path(tempfile.mkdtemp(prefix="bench-calibrate-")), workers=1)
        base_url = args.api or stack.base_url  # type: ignore[union-attr]
        model_id = args.model or train_model(base_url, DRIVE_JOB)
        api = HandEyeClient(base_url)
        geometry = ModelGeometry.from_record(api.model(model_id))
        goal = CalibrationGoal(args.sigma_deg, args.sigma_mm, args.max_moves)
        for noise_mm in args.noise_mm:
            for seed in range(args.placements):
                camera, _, _ = draw_placement(geometry.nominal_camera, args.offset_deg, args.offset_m, seed)
                common: dict[str, Any] = {
                    "camera_offset_deg": args.offset_deg, "camera_offset_m": args.offset_m,
                    "noise_mm": noise_mm, "seed": seed, "progress": False, "out": io.StringIO(),
                    "client": api,
                }  # fmt: skip
                planned = drive(base_url, model_id, touches=0, mode="calibrate", goal=goal, **common)
                reach = drive(base_url, model_id, targets=args.reach_targets, mode="reach",
                              calibration_id=planned["calibration_id"], **common)  # fmt: skip
                episodes = drive(base_url, model_id, targets=args.episode_targets, touches=0, **common)
                row = {
                    "noise_mm": noise_mm,
                    "placement": seed,
                    "planned": {
                        k: planned[k]
                        for k in (
                            "calibration_moves",
                            "goal_met",
                            "rotation_error_deg",
                            "translation_error_mm",
                            "rotation_sigma_deg",
                            "translation_sigma_mm",
                            "rotation_within_3_sigma",
                            "translation_within_3_sigma",
                        )
                    },  # fmt: skip
                    "random": random_poses(
                        api, model_id, geometry, camera, noise_mm, args.random_poses, seed
                    ),
                    "episodes": {
                        "moves": episodes["moves"],
                        "rotation_error_deg": episodes["rotation_error_deg"],
                        "translation_error_mm": episodes["translation_error_mm"],
                    },  # fmt: skip
                    "reach": {
                        k: reach[k]
                        for k in (
                            "reach_moves_per_target",
                            "median_error_mm",
                            "reached_fraction",
                            "through_calibration",
                            "check",
                        )
                    }
                    | {
                        "errors_mm": [e["error_mm"] for e in reach["episodes"]],
                        "steps": [e["steps"] for e in reach["episodes"]],
                    },  # fmt: skip
                    "bump": bump_checks(
                        api, planned["calibration_id"], geometry, camera, noise_mm, seed, args.unmoved_checks
                    ),  # fmt: skip
                }
                rows.append(row)
                p, r, e = row["planned"], row["random"], row["episodes"]
                print(
                    f"noise {noise_mm} mm, placement {seed}: planned {p['calibration_moves']} moves "
                    f"{p['rotation_error_deg']:.4f} deg / {p['translation_error_mm']:.3f} mm; "
                    f"random {r['moves']} {r['rotation_error_deg']:.4f} / {r['translation_error_mm']:.3f}; "
                    f"episodes {e['moves']} "
                    f"{e['rotation_error_deg']:.4f} / {e['translation_error_mm']:.3f}; reach "
                    f"{row['reach']['reach_moves_per_target']:.2f} moves a target, median "
                    f"{row['reach']['median_error_mm']:.3f} mm; bump {row['bump']['found']}, "
                    f"{row['bump']['false_alarms']} false alarms",
                    flush=True,
                )
    finally:
        if stack is not None:
            stack.stop()
    summary: dict[str, Any] = {
        str(noise): summarise([r for r in rows if r["noise_mm"] == noise]) for noise in args.noise_mm
    }
    summary["seconds"] = round(time.perf_counter() - started, 1)
    for noise in args.noise_mm:
        s = summary[str(noise)]
        print(f"\n{noise} mm of camera noise, {args.placements} placements (medians; worst in brackets):")
        print("| poses | moves | rotation error deg | translation error mm | 3 sigma covers |")
        print("|---|---|---|---|---|")
        for way in ("planned", "random", "episodes"):
            w = s[way]
            print(f"| {way} | {w['moves']:.0f} ({w['moves_max']:.0f}) | {w['rotation_error_deg']:.4f} "
                  f"({w['rotation_error_deg_max']:.4f}) | {w['translation_error_mm']:.3f} "
                  f"({w['translation_error_mm_max']:.3f}) | {w.get('covered', '')} |")  # fmt: skip
        print(f"reach: {s['reach']}")
        print(f"bump: {s['bump']}")
    print(json.dumps(summary))
    write_result(args.out, args, model_id=model_id, summary=summary, rows=rows)
    return 0


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for way, moves_key in (("planned", "calibration_moves"), ("random", "moves"), ("episodes", "moves")):
        moves = [r[way][moves_key] for r in rows]
        rot = [r[way]["rotation_error_deg"] for r in rows]
        trans = [r[way]["translation_error_mm"] for r in rows]
        out[way] = {"moves": statistics.median(moves), "moves_max": max(moves),
                    "rotation_error_deg": statistics.median(rot), "rotation_error_deg_max": max(rot),
                    "translation_error_mm": statistics.median(trans), "translation_error_mm_max": max(trans),
                    "within_0.1deg_1mm": sum(a <= 0.1 and b <= 1.0
                                             for a, b in zip(rot, trans, strict=True))}  # fmt: skip
    covered = [
        r["planned"]["rotation_within_3_sigma"] and r["planned"]["translation_within_3_sigma"] for r in rows
    ]
    out["planned"]["covered"] = f"{sum(covered)} of {len(covered)}"
    out["planned"]["goal_met"] = sum(r["planned"]["goal_met"] for r in rows)
    errors = [e for r in rows for e in r["reach"]["errors_mm"]]
    steps = [s for r in rows for s in r["reach"]["steps"]]
    out["reach"] = {"targets": len(errors), "moves_per_target": statistics.mean(steps),
                    "median_error_mm": statistics.median(errors), "max_error_mm": max(errors),
                    "checks_unmoved": sum(not r["reach"]["check"]["moved"] for r in rows)}  # fmt: skip
    found = {name: {n: sum(r["bump"]["found"][name][n] for r in rows) for n in (1, 3, 5)}
             for name in ("turned_1deg", "shifted_5mm")}  # fmt: skip
    alarms = sum(r["bump"]["false_alarms"] for r in rows)
    checks = sum(r["bump"]["unmoved_checks"] for r in rows)
    out["bump"] = {"found_of": len(rows), "found": found, "false_alarms": alarms, "unmoved_checks": checks}
    return out


if __name__ == "__main__":
    sys.exit(main())
