"""Are the sightings honest on scenes the vision was not tuned on? Errors and covariances of the
target, the tip and the seen error target - tip on the scene generator's sessions
(benchmarks/scenes.py), by condition and by the tool plate's tilt to the line of sight.

    python benchmarks/bench_sightings.py --seeds 100-159 [--poses 10] [--frames 4] [--workers 2]

Each seed is one session (a camera, a target board, a tool bracket at one orientation, ``--poses``
tool positions with the tip within 10 cm of the target) under one condition, the conditions taken
in turn (seed mod 7). Each pose is one sighting of ``--frames`` frames, through
``services.vision.sighting.sight`` as ``handeye vision check`` runs it. Against the truth:

- the seen error's error |(target - tip) seen - true| (mm): median, 95th percentile, worst;
- its squared Mahalanobis distance d^2 in the sighting's covariance S = S_target + S_tip:
  how often within the 99 % ellipsoid (chi-square, 3 dof: 11.34) and 3 sigma (14.16), and the
  median d^2 / 3 (an honest Gaussian: 0.79; smaller, too wide; larger, too narrow);
- the same for the target and the tip alone;
- sightings lost (a point not seen in enough frames).

Seeds 0-99 are the ones to tune on; report on others. Writes ``--out`` (JSON: every sighting).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer: one thread a worker process

import cv2
import numpy as np
from scenes import CONDITIONS, SessionRenderer, draw_session
from scipy.stats import chi2
from stack import REPO, write_result

sys.path.insert(0, str(REPO))

from services.vision.plate_track import PlateTrack  # noqa: E402
from services.vision.sighting import CORNER_FLOOR_PX, NotSeen, SightingSettings, sight  # noqa: E402

CHI2_99 = float(chi2.ppf(0.99, 3))
CHI2_3SIGMA = float(chi2.ppf(0.9973, 3))
CHI2_MEDIAN = float(chi2.median(3))


def tilt_deg(R_cam_plate: np.ndarray, p_cam_m: np.ndarray) -> float:
    """The plate's tilt to the line of sight: 0 when its face points straight at the camera."""
    toward = -p_cam_m / np.linalg.norm(p_cam_m)
    return float(np.degrees(np.arccos(np.clip(R_cam_plate[:, 2] @ toward, -1, 1))))


def mahalanobis2(error_m: np.ndarray, cov_m2: np.ndarray) -> float:
    return float(error_m @ np.linalg.solve(cov_m2, error_m))


def session_frames(
    session, renderer: SessionRenderer | None, pose: int, frames: int, rng, cache: Path | None
) -> list[np.ndarray]:
    """The pose's frames, rendered, or read from ``cache`` (PNG files) when they are there."""
    path = None if cache is None else cache / f"s{session.seed}_p{pose}_f{frames}.npz"
    if path is not None and path.exists():
        with np.load(path) as stored:
            return [np.asarray(cv2.imdecode(stored[f"f{k}"], cv2.IMREAD_GRAYSCALE)) for k in range(frames)]
    assert renderer is not None
    shots = renderer.frames(renderer.image(pose), frames, rng)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        pngs: dict[str, Any] = {f"f{k}": cv2.imencode(".png", f)[1] for k, f in enumerate(shots)}
        np.savez(path, **pngs)
    return shots


def run_session(
    seed: int, poses: int, frames: int, floor_px: float = CORNER_FLOOR_PX, cache: Path | None = None
) -> list[dict]:
    """Every pose of one session sighted twice on the same frames: ``lone`` (each sighting on its
    own, as ``handeye vision check`` sees images) and ``tracked`` (as a cell sights them, with
    the session's earlier sightings: the tool at one orientation shares its rotation, the still
    target its pose)."""
    condition = list(CONDITIONS.values())[seed % len(CONDITIONS)]
    session = draw_session(seed, condition, poses=poses)
    cached = cache is not None and all(
        (cache / f"s{seed}_p{pose}_f{frames}.npz").exists() for pose in range(poses)
    )
    renderer = None if cached else SessionRenderer(session)
    rng = np.random.default_rng([seed, 7])
    setup, settings = session.setup, SightingSettings(frames=frames, corner_floor_px=floor_px)
    tracks = {"target": PlateTrack("pose"), "tip": PlateTrack("rotation")}
    rows = []
    try:
        for pose in range(poses):
            shots = session_frames(session, renderer, pose, frames, rng, cache)
            base = {
                "seed": seed,
                "condition": condition.name,
                "pose": pose,
                "distance_m": float(np.linalg.norm(session.target_cam_m)),
                "target_tilt_deg": tilt_deg(session.R_cam_target, session.target_cam_m),
                "tool_tilt_deg": tilt_deg(session.R_cam_tool, session.tool_origin_cam_m(pose)),
                "lever_m": float(np.linalg.norm(session.tip_on_plate_m)),
                "tip_distance_m": float(np.linalg.norm(session.tips_cam_m[pose] - session.target_cam_m)),
            }
            truth = {"target": session.target_cam_m, "tip": session.tips_cam_m[pose]}
            for mode, mode_tracks in (("lone", None), ("tracked", tracks)):
                row = base | {"mode": mode}
                try:
                    seen = sight(shots, setup, session.intrinsics, settings, mode_tracks)
                except NotSeen as exc:
                    rows.append(row | {"seen": False, "why": str(exc)})
                    continue
                rows.append(row | {"seen": True} | scored(seen, truth))
    finally:
        if renderer is not None:
            renderer.close()
    return rows


def scored(seen, truth: dict[str, np.ndarray]) -> dict:
    row = {}
    for name, point in (("target", seen.target), ("tip", seen.tip)):
        error = point.p_cam_m - truth[name]
        row[f"{name}_error_mm"] = float(np.linalg.norm(error) * 1e3)
        row[f"{name}_d2"] = mahalanobis2(error, point.cov_cam_m2)
        row[f"{name}_markers"] = len(point.marker_ids)
    error = seen.seen_error_cam_m - (truth["target"] - truth["tip"])
    row["seen_error_mm"] = float(np.linalg.norm(error) * 1e3)
    row["seen_d2"] = mahalanobis2(error, seen.target.cov_cam_m2 + seen.tip.cov_cam_m2)
    row["seen_sigma_mm"] = float(np.sqrt(np.trace(seen.target.cov_cam_m2 + seen.tip.cov_cam_m2)) * 1e3)
    return row


def summary(rows: list[dict], label: str) -> dict:
    seen = [r for r in rows if r["seen"]]
    out: dict = {"label": label, "sightings": len(rows), "sighted": len(seen)}
    if not seen:
        return out
    for name in ("seen", "target", "tip"):
        error = np.array([r[f"{name}_error_mm"] for r in seen])
        d2 = np.array([r[f"{name}_d2"] for r in seen])
        out[name] = {
            "median_mm": float(np.median(error)),
            "p95_mm": float(np.percentile(error, 95)),
            "max_mm": float(error.max()),
            "within_99": float(np.mean(d2 <= CHI2_99)),
            "within_3sigma": float(np.mean(d2 <= CHI2_3SIGMA)),
            "median_d2_over_3": float(np.median(d2) / 3),
        }
    return out


def print_row(s: dict) -> None:
    if "seen" not in s:
        print(f"{s['label']:<30} {s['sighted']:>4}/{s['sightings']:<4} (none seen)")
        return
    e = s["seen"]
    print(
        f"{s['label']:<30} {s['sighted']:>4}/{s['sightings']:<4}  seen error median {e['median_mm']:5.2f}  "
        f"p95 {e['p95_mm']:5.2f}  max {e['max_mm']:6.2f} mm   99%: {e['within_99']:6.1%}  "
        f"3sigma: {e['within_3sigma']:6.1%}  median d2/3 {e['median_d2_over_3']:5.2f}   "
        f"tip p95 {s['tip']['p95_mm']:5.2f} (99%: {s['tip']['within_99']:6.1%})  "
        f"target p95 {s['target']['p95_mm']:5.2f} (99%: {s['target']['within_99']:6.1%})"
    )


def seed_range(text: str) -> list[int]:
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=seed_range, default=seed_range("100-159"))
    parser.add_argument("--poses", type=int, default=10)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--floor-px", type=float, default=CORNER_FLOOR_PX, help="the sightings' corner floor")
    parser.add_argument("--cache", help="a folder for the rendered frames, to run again on the same")
    parser.add_argument("--out", default="benchmarks/results/sightings.json")
    args = parser.parse_args()
    t0 = time.time()
    cache = None if args.cache is None else Path(args.cache)
    rows: list[dict] = []
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [
            pool.submit(run_session, seed, args.poses, args.frames, args.floor_px, cache)
            for seed in args.seeds
        ]
        for k, future in enumerate(futures):
            rows += future.result()
            print(f"\rsessions {k + 1}/{len(futures)}", end="", file=sys.stderr, flush=True)  # noqa
    print(file=sys.stderr)
    summaries = []
    for mode in ("lone", "tracked"):
        of_mode = [r for r in rows if r["mode"] == mode]
        summaries.append(summary(of_mode, f"{mode}: all"))
        summaries += [
            summary([r for r in of_mode if r["condition"] == c], f"{mode}: {c}") for c in CONDITIONS
        ]
        for lo, hi in ((0, 10), (10, 20), (20, 36)):
            tilted = [r for r in of_mode if lo <= r["tool_tilt_deg"] < hi]
            summaries.append(summary(tilted, f"{mode}: tool tilt {lo}-{hi}"))
    write_result(args.out, args, summaries=summaries, sightings=rows)
    for s in summaries:
        print_row(s)
    print(f"{len(rows)} sightings in {time.time() - t0:.0f} s")
    print(json.dumps([s for s in summaries if s["label"].endswith(": all")]))


if __name__ == "__main__":
    main()
