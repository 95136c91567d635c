"""Classical eye-to-hand calibration on the same simulated rig, and the comparison with ours.

The classical procedure: a marker plate is bolted to the flange, the robot visits N diverse poses
in the work volume, and at each the camera measures the plate's pose (``T_cam_marker``) while the
controller reports the flange pose (``T_base_flange``, forward kinematics of the joint readings).
Solved with OpenCV: ``cv2.calibrateHandEye`` (AX = XB; Tsai, Park, Horaud, Andreff, Daniilidis)
and ``cv2.calibrateRobotWorldHandEye`` (AX = ZB; Shah, Li). Beside them, point registration of
the needle tip: the camera sees the tip at the same N poses and :func:`calibration.fit_rigid`,
ours, fits the pairs.

The camera model is the environment's: Gaussian noise of ``noise_mm`` per axis on each seen
point, here the plate's origin. The plate's measured orientation gets the matching rotation
noise, ``noise / PLATE_RADIUS_M`` radians per axis: the tilt that one ``noise`` error at the rim
of a plate of that radius produces. So the plate is measured about as well as one point, in
position and at its rim; a pose fitted to many corners does better, by about the square root of
their number, which a larger ``plate_radius_m`` stands for (docs/calibration.md measures one).

Frames: ``T_a_b`` maps points from frame b to frame a (``p_a = T_a_b p_b``); base is the UR base,
cam the camera (OpenCV axes), flange DH frame 6, marker the plate (its z axis is its normal,
pointing out of its face).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from services.calibration.fit import fit_rigid, pose_errors
from services.calibration.from_policy import Pairing, calibrate, physics_spec, touch_test
from services.robot import kinematics
from services.spec import JobSpec
from services.task.camera import CameraPose, look_at
from services.task.env import HandEyeEnv

# A plate 20 cm across: its rim is 0.1 m from its centre.
PLATE_RADIUS_M = 0.1
# The plate on a bracket beside the needle, in the flange frame: 8 cm off the axis, 5 cm out.
PLATE_OFFSET_FLANGE_M = np.array([0.08, 0.0, 0.05])
# Poses tilt the needle up to this far from vertical, about random axes: large rotations between
# poses are what make AX = XB well conditioned; beyond ~40 degrees the plate turns from the camera.
MAX_TILT_DEG = 40.0
# No two poses closer than this in orientation: OpenCV uses every pair of poses as a motion, and
# a pair without rotation carries no information about the rotation (Tsai's axis is undefined).
MIN_ROTATION_DEG = 5.0
# The plate is measurable only facing the camera and near its optical axis.
MAX_VIEW_ANGLE_DEG = 60.0
MAX_OFF_AXIS_DEG = 30.0
MAX_SAMPLING_TRIES = 100_000

HAND_EYE_METHODS = {
    "Tsai": cv2.CALIB_HAND_EYE_TSAI,
    "Park": cv2.CALIB_HAND_EYE_PARK,
    "Horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "Andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "Daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD_METHODS = {
    "Shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    "Li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
}
POINT_METHOD = "tip points (Kabsch)"
OURS = "ours: policy, tip-paired"
OURS_TARGET = "ours: policy, target-paired"
_PAIRINGS: tuple[tuple[str, Pairing], ...] = ((OURS, "tip"), (OURS_TARGET, "target"))


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    T_inv = np.eye(4)
    T_inv[:3, :3] = R.T
    T_inv[:3, 3] = -R.T @ t
    return T_inv


def homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def plate_mount(rig: HandEyeEnv) -> np.ndarray:
    """``T_flange_marker``: the bracket holding the plate face-on to the camera at the home pose."""
    T_base_flange = kinematics.flange_pose(rig.q_home_rad)
    p_marker_base = T_base_flange[:3, :3] @ PLATE_OFFSET_FLANGE_M + T_base_flange[:3, 3]
    # A frame at the plate whose z axis (the plate's normal) points at the camera.
    R_base_marker = look_at(p_marker_base, rig.camera.position_m)
    return homogeneous(T_base_flange[:3, :3].T @ R_base_marker, PLATE_OFFSET_FLANGE_M)


def _visible(T_base_marker: np.ndarray, camera: CameraPose) -> bool:
    to_camera = camera.position_m - T_base_marker[:3, 3]
    distance = np.linalg.norm(to_camera)
    facing = T_base_marker[:3, 2] @ to_camera / distance
    on_axis = -camera.R_base_cam[:, 2] @ to_camera / distance
    return facing >= math.cos(math.radians(MAX_VIEW_ANGLE_DEG)) and on_axis >= math.cos(
        math.radians(MAX_OFF_AXIS_DEG)
    )


def sample_poses(
    rig: HandEyeEnv, T_flange_marker: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """``n`` joint vectors (n, 6): tip anywhere in the target box, needle tilted up to
    MAX_TILT_DEG about a random axis, reachable on the home IK branch, plate visible, and no two
    poses within MIN_ROTATION_DEG of each other in orientation."""
    poses: list[np.ndarray] = []
    quaternions = np.empty((0, 4))
    R_down = Rotation.from_matrix(kinematics.R_BASE_TOOL_DOWN)
    min_cos_half = math.cos(math.radians(MIN_ROTATION_DEG) / 2)
    for _ in range(MAX_SAMPLING_TRIES):
        if len(poses) == n:
            return np.array(poses)
        axis = rng.normal(size=3)
        tilt_rad = math.radians(MAX_TILT_DEG) * rng.uniform() ** (1 / 3)  # uniform in the ball
        R_base_tool = Rotation.from_rotvec(axis / np.linalg.norm(axis) * tilt_rad) * R_down
        q_tool = R_base_tool.as_quat()
        # The angle between two orientations is 2 acos |q1 . q2|.
        if len(quaternions) and np.abs(quaternions @ q_tool).max() > min_cos_half:
            continue
        p_tip_base_m = rng.uniform(rig.box_lo_m, rig.box_hi_m)
        try:
            q = kinematics.ik(p_tip_base_m, rig.q_home_rad, R_base_tool.as_matrix())
        except kinematics.Unreachable:
            continue
        if not _visible(kinematics.flange_pose(q) @ T_flange_marker, rig.camera):
            continue
        poses.append(q)
        quaternions = np.vstack([quaternions, q_tool])
    raise RuntimeError(f"found only {len(poses)} of {n} distinct visible poses in {MAX_SAMPLING_TRIES} tries")


def measure_marker(
    T_cam_marker: np.ndarray,
    noise_m: float,
    rng: np.random.Generator,
    plate_radius_m: float = PLATE_RADIUS_M,
) -> np.ndarray:
    """The plate's pose as the camera measures it: position noise ``noise_m`` per axis, rotation
    noise ``noise_m / plate_radius_m`` rad per axis (a rotation vector, in the camera frame)."""
    dR = Rotation.from_rotvec(rng.normal(0.0, noise_m / plate_radius_m, 3)).as_matrix()
    return homogeneous(dR @ T_cam_marker[:3, :3], T_cam_marker[:3, 3] + rng.normal(0.0, noise_m, 3))


def hand_eye(T_base_flange: list[np.ndarray], T_cam_marker: list[np.ndarray], method: int) -> np.ndarray:
    """``T_base_cam`` by ``cv2.calibrateHandEye``. Eye-to-hand, as OpenCV documents it: give it the
    inverted robot poses (base to gripper, ``T_flange_base``); its "cam2gripper" is then cam2base."""
    T_flange_base = [invert(T) for T in T_base_flange]
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in T_flange_base],
        [T[:3, 3:] for T in T_flange_base],
        [T[:3, :3] for T in T_cam_marker],
        [T[:3, 3:] for T in T_cam_marker],
        method=method,
    )
    return homogeneous(R, t)


def robot_world_hand_eye(
    T_base_flange: list[np.ndarray], T_cam_marker: list[np.ndarray], method: int
) -> np.ndarray:
    """``T_base_cam`` by ``cv2.calibrateRobotWorldHandEye``, which solves the eye-in-hand
    ``T_cam_world T_world_base = T_cam_gripper T_gripper_base``. Eye-to-hand is the same equation
    with the roles swapped, ``T_cam_marker T_marker_flange = T_cam_base T_base_flange``: the plate
    plays its "world", the flange its "base" and our base its "gripper", so its "base2gripper"
    input is our ``T_base_flange`` and its "gripper2cam" output is ``T_cam_base``."""
    _, _, R, t = cv2.calibrateRobotWorldHandEye(
        [T[:3, :3] for T in T_cam_marker],
        [T[:3, 3:] for T in T_cam_marker],
        [T[:3, :3] for T in T_base_flange],
        [T[:3, 3:] for T in T_base_flange],
        method=method,
    )
    return invert(homogeneous(R, t))


def classical_estimates(
    rig: HandEyeEnv, n_poses: int, noise_mm: float, seed: int, plate_radius_m: float = PLATE_RADIUS_M
) -> dict[str, np.ndarray]:
    """Every classical method's ``T_base_cam`` from one set of ``n_poses`` poses, the plate and
    the tip sighted at each with camera noise ``noise_mm`` (plate rotation noise from
    ``plate_radius_m``, see :func:`measure_marker`)."""
    rng = np.random.default_rng([seed, 10])
    noise_m = noise_mm / 1000.0
    T_flange_marker = plate_mount(rig)
    T_cam_base = invert(rig.camera.T_base_cam)
    poses = sample_poses(rig, T_flange_marker, n_poses, rng)
    T_base_flange = [kinematics.flange_pose(q) for q in poses]
    T_cam_marker = [
        measure_marker(T_cam_base @ T @ T_flange_marker, noise_m, rng, plate_radius_m) for T in T_base_flange
    ]
    estimates = {name: hand_eye(T_base_flange, T_cam_marker, m) for name, m in HAND_EYE_METHODS.items()}
    estimates |= {
        name: robot_world_hand_eye(T_base_flange, T_cam_marker, m) for name, m in ROBOT_WORLD_METHODS.items()
    }
    p_tip_base_m = np.array([kinematics.fk(q)[0] for q in poses])
    p_tip_cam_m = np.array([rig.camera.to_camera(p) for p in p_tip_base_m])
    p_tip_cam_m += rng.normal(0.0, noise_m, p_tip_cam_m.shape)
    estimates[POINT_METHOD] = fit_rigid(p_tip_cam_m, p_tip_base_m, seed).T_base_cam
    return estimates


def compare(
    policy,
    spec: JobSpec,
    noise_levels_mm: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0),
    seeds: int = 5,
    n: int = 200,
    n_touches: int = 50,
    plate_radius_m: float = PLATE_RADIUS_M,
) -> list[dict[str, Any]]:
    """One row per (method, noise level, seed): rotation error (deg), translation error (mm) and
    the touch test's median error (mm), for ours (both pairings) and every classical method, each
    from ``n`` pairs or poses on ``spec``'s rig (camera, box, physics arm)."""
    rig = HandEyeEnv(spec)
    rows: list[dict[str, Any]] = []
    for noise_mm in noise_levels_mm:
        noisy_spec = physics_spec(spec, noise_mm)
        for seed in range(seeds):
            reports = {
                name: calibrate(policy, spec, n, seed, noise_mm, n_touches, pairing=pairing)
                for name, pairing in _PAIRINGS
            }
            for name, T_base_cam in classical_estimates(rig, n, noise_mm, seed, plate_radius_m).items():
                rotation_error_deg, translation_error_mm = pose_errors(T_base_cam, rig.camera.T_base_cam)
                touch_mm = touch_test(T_base_cam, noisy_spec, n_touches, seed, rig.camera) * 1e3
                reports[name] = {
                    "rotation_error_deg": rotation_error_deg,
                    "translation_error_mm": translation_error_mm,
                    "touch_median_error_mm": float(np.nanmedian(touch_mm)),
                }
            for method, report in reports.items():
                rows.append(
                    {"method": method, "noise_mm": noise_mm, "seed": seed, **{k: report[k] for k in _ERRORS}}
                )
    return rows


_ERRORS = ("rotation_error_deg", "translation_error_mm", "touch_median_error_mm")


def medians(rows: list[dict[str, Any]]) -> dict[str, dict[float, dict[str, float]]]:
    """method -> noise_mm -> {error name: median over seeds}."""
    out: dict[str, dict[float, dict[str, float]]] = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        for noise in dict.fromkeys(r["noise_mm"] for r in rows):
            sel = [r for r in rows if r["method"] == method and r["noise_mm"] == noise]
            out.setdefault(method, {})[noise] = {k: float(np.median([r[k] for r in sel])) for k in _ERRORS}
    return out


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """Per method (rows) and noise level (columns): median rotation error (deg) / translation
    error (mm) / touch-test median error (mm)."""
    table = medians(rows)
    noises = list(next(iter(table.values())))
    seeds = len({r["seed"] for r in rows})
    head = "| method | " + " | ".join(f"{n:g} mm" for n in noises) + " |"
    lines = [head, "| --- |" + " ---: |" * len(noises)]
    for method, by_noise in table.items():
        cells = [
            "{rotation_error_deg:.4f} / {translation_error_mm:.3f} / {touch_median_error_mm:.3f}".format(**e)
            for e in (by_noise[n] for n in noises)
        ]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "Each cell: rotation error (deg) / translation error (mm) of T_base_cam / touch-test median "
        f"error (mm); medians over {seeds} seeds. Columns: camera noise per axis."
    )
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """Three panels against camera noise, one line a method: median rotation and translation
    error of ``T_base_cam`` and the touch test's median error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib
    import matplotlib.pyplot as plt

    table = medians(rows)
    path = Path(path)
    panels = (
        ("rotation_error_deg", "rotation error of T_base_cam (deg)", 1e-3),
        ("translation_error_mm", "camera position error (mm)", 1e-2),
        ("touch_median_error_mm", "touch-test median tip error (mm)", 1e-2),
    )
    fig, axes = plt.subplots(1, 3, figsize=(16, 6))
    markers = "s^vD<>px*h"
    # tab10 without its grey, which is ours (target-paired).
    colours = iter(c for i, c in enumerate(matplotlib.color_sequences["tab10"]) if i != 7)
    for i, (method, by_noise) in enumerate(table.items()):
        noises = list(by_noise)
        ours = method.startswith("ours")
        colour = {OURS: "black", OURS_TARGET: "darkgrey"}.get(method) or next(colours)
        style = {
            "lw": 2.6 if ours else 1.2,
            "marker": "o" if ours else markers[i % len(markers)],
            "color": colour,
            "ls": "--" if method == POINT_METHOD else "-",
        }
        for ax, (key, _, _) in zip(axes, panels, strict=True):
            ax.plot(noises, [by_noise[n][key] for n in noises], label=method, **style)
    for ax, (_, label, linthresh) in zip(axes, panels, strict=True):
        ax.set_yscale("symlog", linthresh=linthresh)
        ax.set_xlabel("camera noise per axis (mm)")
        ax.set_ylabel(f"median {label}")
        ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=9)
    fig.suptitle(title or "Eye-to-hand calibration on the simulated UR10 rig: medians over seeds")
    fig.tight_layout(rect=(0.0, 0.1, 1.0, 1.0))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
