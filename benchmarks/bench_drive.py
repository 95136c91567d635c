"""The robot in the loop, measured: a randomised-camera model driving simulated cells whose camera
placement only the cell knows, over HTTP, the way ``handeye drive`` does.

    python benchmarks/bench_drive.py                              # trains the model through a job
    python benchmarks/bench_drive.py --api http://127.0.0.1:8000 --model ID   # a model you have

Without ``--api`` it starts its own service (a throwaway redis-server, the API and one worker on
loopback, SQLite in a temporary directory) and trains the randomised-camera recipe there through
``POST /jobs``: the product's own path. Then, for each of ``--placements`` hidden placements
(seeds 0..N-1), ``services.cell.drive.drive`` draws a camera placement within +-``--offset-deg``
/ +-``--offset-m`` of the model's nominal camera, reaches ``--targets`` targets with
``--noise-mm`` of camera noise, posts the sightings as a calibration and touches ``--touches``
new targets through it (``/predict?mode=transform&calibration_id=``). Everything is judged by the
cell's own ground truth. Last, ``/act`` latency: ``services.serving.closed_loop.next_move`` in this
process, and one HTTP client on loopback.

Prints markdown tables and one JSON line; writes ``--out`` (benchmarks/results/drive.json).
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

import httpx
import numpy as np
from stack import Stack, write_result

from services.cell.drive import drive
from services.robot import kinematics
from services.serving.closed_loop import Measurement, next_move
from services.serving.loaded_model import load_model

# The randomised-camera recipe a real cell uses: +-20 deg about each camera axis, +-10 cm along
# each base axis, trained with the camera noise it will see.
# At 5 mm, the tolerance its documented figures were made with (the default is now 2 mm; at 0.5 mm
# of noise /act's done threshold would then be 0.36 mm).
DRIVE_JOB = {
    "camera": {"randomise": {"rotation_deg": 20.0, "position_m": 0.1}, "noise_mm": 0.5},
    "tolerance_m": 0.005,
    "budget": {"max_seconds": 480},
}


def train_model(base_url: str, spec: dict) -> str:
    job = httpx.post(f"{base_url}/jobs", json=spec, timeout=30).json()
    print(f"training job {job['id']} (randomised camera, 3-D, physics)", flush=True)
    while True:
        state = httpx.get(f"{base_url}/jobs/{job['id']}", timeout=30).json()
        if state["status"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(5)
    if state["status"] != "succeeded":
        raise SystemExit(f"training failed: {state['error']}")
    p = state["progress"]
    print(
        f"trained in {p['elapsed_s']:.0f} s, {p['env_steps']} env steps, {p['episodes']} episodes", flush=True
    )
    return state["model_id"]


def act_latency(base_url: str, model_id: str, calls: int) -> dict:
    """p50/p95 of ``/act`` at the home pose: in this process (the domain call on the loaded
    model, as the route makes it) and over HTTP loopback with one keep-alive client."""

    model = httpx.get(f"{base_url}/models/{model_id}", timeout=30).json()
    weights = httpx.get(f"{base_url}/models/{model_id}/weights", timeout=30).content
    loaded = load_model(model_id, model["weights_sha256"], weights)
    camera = loaded.camera
    q_home = np.array(model["home_joints_rad"])
    tip_base_m = kinematics.fk(q_home)[0]
    target_base_m = tip_base_m + [0.05, -0.04, 0.03]
    body = {
        "target_cam_m": camera.to_camera(target_base_m).tolist(),
        "tip_cam_m": camera.to_camera(tip_base_m).tolist(),
        "joints_rad": q_home.tolist(),
        "prev_action": None,
    }
    seen = Measurement(np.array(body["target_cam_m"]), np.array(body["tip_cam_m"]), q_home, None)
    in_process, over_http = [], []
    for _ in range(calls):
        t0 = time.perf_counter()
        next_move(loaded, seen)
        in_process.append(time.perf_counter() - t0)
    with httpx.Client(base_url=base_url, timeout=30) as client:
        for _ in range(calls):
            t0 = time.perf_counter()
            client.post(f"/models/{model_id}/act", json=body).raise_for_status()
            over_http.append(time.perf_counter() - t0)

    def ms(x: list[float]) -> dict:
        return {
            "p50_ms": round(float(np.percentile(x, 50)) * 1e3, 3),
            "p95_ms": round(float(np.percentile(x, 95)) * 1e3, 3),
        }

    return {"calls": calls, "in_process": ms(in_process), "http": ms(over_http)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--api", help="a running service (default: start one and train the model)")
    parser.add_argument("--model", help="a model id on --api (default: train the randomised recipe)")
    parser.add_argument("--placements", type=int, default=20)
    parser.add_argument("--targets", type=int, default=50)
    parser.add_argument("--touches", type=int, default=20)
    parser.add_argument("--offset-deg", type=float, default=20.0)
    parser.add_argument("--offset-m", type=float, default=0.1)
    parser.add_argument("--noise-mm", type=float, default=0.5)
    parser.add_argument("--samples", choices=("all", "final"), default="all")
    parser.add_argument("--latency-calls", type=int, default=2000)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "drive.json"))
    args = parser.parse_args(argv)
    if args.model and not args.api:
        parser.error("--model needs --api")

    started = time.perf_counter()
    stack = None
    try:
        if args.api is None:
            stack = Stack(Path(tempfile.mkdtemp(prefix="bench-drive-")), workers=1)
            base_url = stack.base_url
        else:
            base_url = args.api
        model_id = args.model or train_model(base_url, DRIVE_JOB)
        rows = []
        for seed in range(args.placements):
            report = drive(
                base_url,
                model_id,
                targets=args.targets,
                camera_offset_deg=args.offset_deg,
                camera_offset_m=args.offset_m,
                noise_mm=args.noise_mm,
                seed=seed,
                touches=args.touches,
                samples=args.samples,
                progress=False,
                out=io.StringIO(),
            )
            report.pop("episodes")
            rows.append(report)
            print(
                f"placement {seed}: reached {report['reached_fraction']:.3f}, median "
                f"{report['median_error_mm']:.2f} mm, max steps {report['max_steps_taken']}, calibration "
                f"{report['rotation_error_deg']:.4f} deg / {report['translation_error_mm']:.3f} mm "
                f"(sigma {report['rotation_sigma_deg']:.4f} / {report['translation_sigma_mm']:.3f}), "
                f"touch {report['touch_median_error_mm']:.2f} mm",
                flush=True,
            )
        latency = act_latency(base_url, model_id, args.latency_calls)
    finally:
        if stack is not None:
            stack.stop()

    def covered(r: dict) -> bool:
        return (
            r["rotation_error_deg"] <= 3 * r["rotation_sigma_deg"]
            and r["translation_error_mm"] <= 3 * r["translation_sigma_mm"]
        )

    reached = [r["reached_fraction"] for r in rows]
    summary = {
        "placements": len(rows),
        "targets_each": args.targets,
        "reached_fraction_overall": statistics.mean(reached),
        "reached_fraction_min": min(reached),
        "median_error_mm_median": statistics.median(r["median_error_mm"] for r in rows),
        "max_steps_taken": max(r["max_steps_taken"] for r in rows),
        "mean_steps": statistics.mean(r["mean_steps"] for r in rows),
        "done_fraction": statistics.mean(r["done_fraction"] for r in rows),
        "done_but_missed": sum(r["done_but_missed"] for r in rows),
        "rotation_error_deg_median": statistics.median(r["rotation_error_deg"] for r in rows),
        "translation_error_mm_median": statistics.median(r["translation_error_mm"] for r in rows),
        "sigma_coverage_3sigma": sum(covered(r) for r in rows) / len(rows),
        "touch_median_error_mm_median": statistics.median(r["touch_median_error_mm"] for r in rows),
        "act_latency": latency,
        "seconds": round(time.perf_counter() - started, 1),
    }
    print(
        "\n| placement | reached | median mm | max steps | rot err deg | 3 sigma "
        "| trans err mm | 3 sigma | touch mm |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for seed, r in enumerate(rows):
        print(
            f"| {seed} | {r['reached_fraction']:.3f} | {r['median_error_mm']:.2f} | {r['max_steps_taken']} | "
            f"{r['rotation_error_deg']:.4f} | {3 * r['rotation_sigma_deg']:.4f} | "
            f"{r['translation_error_mm']:.3f} | "
            f"{3 * r['translation_sigma_mm']:.3f} | {r['touch_median_error_mm']:.2f} |"
        )
    print("\n" + json.dumps(summary))
    write_result(args.out, args, model_id=model_id, summary=summary, placements=rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
