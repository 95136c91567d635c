"""The camera side measured on rendered images with known truth: points, corners, intrinsics, tip.

    python benchmarks/bench_vision.py                 # 200 poses, 20 ChArUco views, 5 pivots

1. Points. The rendered cell (services.cell.scene: the UR10 with two 6 cm tool markers, the target
   between two 6 cm markers) at 1280 x 960, 60 degrees vertical field of view, lens k1 = -0.08,
   k2 = 0.02, 2 grey levels of noise, seen from the default camera (1.5-2 m from the 3-D box):
   ``--poses`` random target and tool poses in the box, half with the tip within 10 mm of the
   target; each a sighting of ``--frames`` frames. The error of each point and of the seen error
   target - tip, along and across the line of sight; how often the truth lies inside the
   sighting's 3-sigma ellipsoid (chi-square, 3 degrees of freedom, 99.73 %).
2. Corners. On the same frames: OpenCV's corner refinements (none, SUBPIX, CONTOUR, APRILTAG)
   against ours, each corner's error along the marker's diagonal (negative: the square shrinks).
3. Intrinsics. ``--views`` ChArUco board views (7 x 5 squares of 6 cm) rendered through the same
   lens at 0.8-1.6 m, calibrated by ``services.vision.charuco.calibrate_intrinsics``.
4. Tip offset. ``--pivots`` hidden camera placements (+-15 deg / +-8 cm): the arm's pivot
   calibration (services.cell.tip_offset) against the rig's true offsets.

Prints tables and one JSON line; writes ``--out`` (benchmarks/results/vision.json).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2
from stack import write_result

from services.cell.cameras import MarkerCamera
from services.cell.drive import draw_placement
from services.cell.scene import (
    CameraRenderer,
    MarkerRig,
    RenderSettings,
    board_model,
    mujoco_camera_quaternion,
    rendered_model,
)
from services.cell.simulated import RenderedSource, SimulatedCell
from services.cell.tip_offset import calibrate_tip_offsets
from services.robot import kinematics
from services.robot.sim import ArmSim
from services.spec import JobSpec
from services.task.env import home_joints_rad, target_box
from services.vision.charuco import CharucoBoardSpec, calibrate_intrinsics
from services.vision.markers import dictionary, object_corners_m
from services.vision.sighting import NotSeen, SightingSettings, sight

SETTINGS = RenderSettings(width=1280, height=960, fovy_deg=60.0, distortion=(-0.08, 0.02, 0.0, 0.0, 0.0))
SPEC = JobSpec()
CAMERA = SPEC.camera.pose()
LO_M, HI_M = target_box(SPEC)
HOME_RAD = home_joints_rad(SPEC)
COVERAGE_3SIGMA = float(chi2.ppf(0.9973, 3))
OPENCV_REFINEMENTS = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


def along_across_mm(error_m: np.ndarray, p_cam_m: np.ndarray) -> tuple[float, float]:
    u = p_cam_m / np.linalg.norm(p_cam_m)
    along = float(error_m @ u)
    return abs(along) * 1e3, float(np.linalg.norm(error_m - along * u)) * 1e3


def points(n: int, frames: int, seed: int) -> tuple[dict, dict]:
    rig = MarkerRig.facing(CAMERA, (LO_M + HI_M) / 2)
    model = rendered_model(rig, SETTINGS)
    sim = ArmSim(model)
    sim.set_camera_pose(CAMERA.position_m, mujoco_camera_quaternion(CAMERA))
    renderer = CameraRenderer(model, SETTINGS)
    intrinsics = SETTINGS.intrinsics
    setup = rig.setup.with_tip_offsets(rig.tip_offsets_marker_m)
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {"target": [], "tip": [], "seen_near": [], "seen_far": [], "inside_3sigma": []}
    corner_errors: dict[str, list[float]] = {name: [] for name in [*OPENCV_REFINEMENTS, "ours"]}
    unseen = 0
    for i in range(n):
        target = rng.uniform(LO_M, HI_M)
        near = i % 2 == 0
        direction = rng.normal(size=3)
        tip = target + direction / np.linalg.norm(direction) * (
            rng.uniform(0, 0.01) if near else rng.uniform(0.01, 0.3)
        )
        try:
            q = kinematics.ik(np.clip(tip, LO_M, HI_M), HOME_RAD)
        except kinematics.Unreachable:
            continue
        sim.set_target_marker(*rig.target_pose(target))
        sim.reset(q)
        clean = renderer.render(sim.data).astype(float)
        images = [
            np.clip(np.rint(clean + rng.normal(0, SETTINGS.image_noise, clean.shape)), 0, 255).astype(
                np.uint8
            )
            for _ in range(frames)
        ]
        try:
            s = sight(images, setup, intrinsics, SightingSettings(frames=frames))
        except NotSeen:
            unseen += 1
            continue
        true_target, true_tip = CAMERA.to_camera(target), CAMERA.to_camera(sim.tip_base_m())
        for name, point, truth in (("target", s.target, true_target), ("tip", s.tip, true_tip)):
            e = point.p_cam_m - truth
            rows[name].append((np.linalg.norm(e) * 1e3, *along_across_mm(e, truth)))
            rows["inside_3sigma"].append(float(e @ np.linalg.solve(point.cov_cam_m2, e)) <= COVERAGE_3SIGMA)
        e_seen = s.seen_error_cam_m - (true_target - true_tip)
        rows["seen_near" if near else "seen_far"].append(
            (np.linalg.norm(e_seen) * 1e3, *along_across_mm(e_seen, true_target))
        )
        _corner_comparison(images[0], rig, sim, target, intrinsics, corner_errors)
    summary: dict[str, Any] = {
        name: {
            "n": len(values),
            "median_mm": float(np.median([v[0] for v in values])),
            "median_along_mm": float(np.median([v[1] for v in values])),
            "median_across_mm": float(np.median([v[2] for v in values])),
            "p95_mm": float(np.percentile([v[0] for v in values], 95)),
        }
        for name, values in rows.items()
        if name != "inside_3sigma"
    }
    summary["covariance_3sigma_coverage"] = float(np.mean(rows["inside_3sigma"]))
    summary["unseen_poses"] = unseen
    corners = {
        name: {"mean_outward_px": float(np.mean(v)), "median_abs_px": float(np.median(np.abs(v)))}
        for name, v in corner_errors.items()
    }
    return summary, corners


def _corner_comparison(image, rig, sim, target, intrinsics, errors: dict[str, list[float]]) -> None:
    """Each refinement's corners against the truth, along the diagonal (outward positive)."""
    from services.vision.markers import detect

    T = kinematics.flange_pose(sim.joints_rad())
    truth = {}
    for m in rig.setup.target:
        pts = [target + rig.R_base_target @ (c - m.offset) for c in object_corners_m(m.side_m)]
        truth[m.id] = intrinsics.project([CAMERA.to_camera(p) for p in pts])
    for m, p_flange in zip(rig.setup.tool, rig.p_flange_tool_plates_m, strict=True):
        pts = [T[:3, :3] @ (p_flange + rig.R_flange_plate @ c) + T[:3, 3] for c in object_corners_m(m.side_m)]
        truth[m.id] = intrinsics.project([CAMERA.to_camera(p) for p in pts])

    def outward(found_px: np.ndarray, true_px: np.ndarray) -> np.ndarray:
        radial = true_px - true_px.mean(axis=0)
        return np.sum((found_px - true_px) * radial, axis=1) / np.linalg.norm(radial, axis=1)

    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    for name, method in OPENCV_REFINEMENTS.items():
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = method
        corners, ids, _ = cv2.aruco.ArucoDetector(dictionary(rig.setup.dictionary), params).detectMarkers(
            gray
        )
        for quad, marker_id in zip(corners, [] if ids is None else ids.ravel().tolist(), strict=True):
            if marker_id in truth:
                # OpenCV's corners are in the distorted image: compare in it, as a user would
                errors[name].extend(outward(quad.reshape(4, 2), truth[marker_id]).tolist())
    for marker_id, o in detect(image, rig.setup.dictionary, intrinsics, rig.setup.sides_m).items():
        errors["ours"].extend(outward(o.corners_px, truth[marker_id]).tolist())


def intrinsics_from_rendered_board(views: int, seed: int) -> dict:
    board = CharucoBoardSpec(7, 5, 0.06, 0.045)
    image = board.image(px_per_square=120, margin_px=60)
    width_m = 7 * 0.06 * image.shape[1] / (image.shape[1] - 120)
    height_m = 5 * 0.06 * image.shape[0] / (image.shape[0] - 120)
    model = board_model(image, width_m, height_m, SETTINGS)
    data = mujoco.MjData(model)
    renderer = CameraRenderer(model, SETTINGS)
    rng = np.random.default_rng(seed)
    flip = np.diag([1.0, -1.0, -1.0])  # OpenCV's camera axes in MuJoCo's (the camera body at the origin)
    frames = []
    for _ in range(views):
        distance = rng.uniform(0.8, 1.6)
        t_cam = np.array([rng.uniform(-0.25, 0.25) * distance, rng.uniform(-0.18, 0.18) * distance, distance])
        R_cam_board = Rotation.from_euler(
            "xyz", [180 + rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-20, 20)], degrees=True
        ).as_matrix()
        data.mocap_pos[0] = flip @ t_cam
        data.mocap_quat[0] = Rotation.from_matrix(flip @ R_cam_board).as_quat(scalar_first=True)
        mujoco.mj_forward(model, data)
        clean = renderer.render(data).astype(float)
        frames.append(
            np.clip(np.rint(clean + rng.normal(0, SETTINGS.image_noise, clean.shape)), 0, 255).astype(
                np.uint8
            )
        )
    fit = calibrate_intrinsics(frames, board)
    truth = SETTINGS.intrinsics
    return {
        "views": views,
        "views_used": len(fit.views_used),
        "rms_px": fit.rms_px,
        "fx_error_percent": 100 * (fit.intrinsics.fx / truth.fx - 1),
        "fy_error_percent": 100 * (fit.intrinsics.fy / truth.fy - 1),
        "cx_error_px": float(fit.intrinsics.camera_matrix[0, 2] - truth.camera_matrix[0, 2]),
        "cy_error_px": float(fit.intrinsics.camera_matrix[1, 2] - truth.camera_matrix[1, 2]),
        "k1": float(fit.intrinsics.distortion[0]),
        "k1_true": SETTINGS.distortion[0],
    }


def pivots(n: int, frames: int) -> list[dict]:
    rows = []
    for seed in range(n):
        hidden, _, _ = draw_placement(CAMERA, 15.0, 0.08, seed)
        rig = MarkerRig.facing(CAMERA, (LO_M + HI_M) / 2)
        with SimulatedCell(
            hidden, 0.0, seed=[seed, 3], q_start_rad=HOME_RAD, rig=rig, render=SETTINGS
        ) as cell:
            camera = MarkerCamera(
                RenderedSource(cell), cell.marker_setup(), settings=SightingSettings(frames=frames)
            )
            result = calibrate_tip_offsets(cell, camera, (LO_M + HI_M) / 2, HOME_RAD)
            truth = cell.tip_offsets()
        fit = result.fit
        rows.append(
            {
                "placement": seed,
                "moves": result.moves,
                "error_mm": {
                    str(i): float(np.linalg.norm(o - truth[i]) * 1e3)
                    for i, o in fit.tip_offsets_marker_m.items()
                },
                "sigma_mm": {str(i): float(np.linalg.norm(s)) for i, s in fit.tip_offset_sigma_mm.items()},
                "reprojection_rms_px": fit.reprojection_rms_px,
            }
        )
        print(f"pivot {seed}: {rows[-1]}", flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--poses", type=int, default=200)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--views", type=int, default=20)
    parser.add_argument("--pivots", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "vision.json"))
    args = parser.parse_args(argv)
    started = time.perf_counter()
    point_summary, corners = points(args.poses, args.frames, args.seed)
    print(
        "\n| point | n | median mm | along the line of sight | across | p95 mm |\n|---|---|---|---|---|---|"
    )
    for name in ("target", "tip", "seen_near", "seen_far"):
        r = point_summary[name]
        print(
            f"| {name} | {r['n']} | {r['median_mm']:.3f} | {r['median_along_mm']:.3f} | "
            f"{r['median_across_mm']:.3f} | {r['p95_mm']:.3f} |"
        )
    print(
        f"\ncovariance 3-sigma coverage {point_summary['covariance_3sigma_coverage']:.3f}, "
        f"unseen {point_summary['unseen_poses']}"
    )
    print("\n| corners | mean along the diagonal px | median abs px |\n|---|---|---|")
    for name, r in corners.items():
        print(f"| {name} | {r['mean_outward_px']:+.3f} | {r['median_abs_px']:.3f} |")
    board = intrinsics_from_rendered_board(args.views, args.seed)
    print(f"\nintrinsics: {board}")
    pivot_rows = pivots(args.pivots, args.frames)
    summary = {
        "points": point_summary,
        "corners": corners,
        "intrinsics": board,
        "pivot_error_mm_max": max(max(r["error_mm"].values()) for r in pivot_rows),
        "pivot_moves": pivot_rows[0]["moves"] if pivot_rows else None,
        "seconds": round(time.perf_counter() - started, 1),
    }
    print("\n" + json.dumps(summary))
    write_result(args.out, args, summary=summary, pivots=pivot_rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
