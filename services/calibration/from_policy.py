"""Explicit calibration from a trained policy: ``T_base_cam`` you can hold in your hand.

The policy reaches camera-seen targets without ever knowing the camera pose. Each episode it runs
leaves one point that both sides know: the camera sees the needle tip (camera frame, with the
camera's measurement noise) and the robot knows the same tip from its joint readings through the
forward kinematics (base frame). N episodes give N such pairs; a rigid fit of them is ``T_base_cam``
(``p_base = R_base_cam p_cam + t_base_cam``), with outlier rejection.

Why the camera-seen *tip*, not the target: the policy stops as soon as the tip is within the
tolerance (2 mm by default), so the tip is not on the target; it ends anywhere in a ball of that
radius around it.
Pairing the camera-seen target with the tip's base-frame position would put that miss (a few mm,
direction unknown) into every pair, and the fit could never beat it. The camera sees the tip
itself where it stopped, so pairing (camera-seen tip, fk tip) leaves only the camera's noise and
the joint readings' accuracy in each pair: the policy's job is to bring the tip to well-spread,
camera-visible points of the work volume, not to hit them exactly. ``pairing="target"`` builds
the other pairs, to measure what they cost.

What bounds the accuracy then: the camera noise sigma per axis, the number of pairs N and their
spread s: rotation error ~ sigma / (s sqrt(N)), and the camera *position* error is that rotation
error times the camera's distance from the points (1.7 m for the default camera), so it is the
number that is hardest to get small. Points near the calibrated volume, which is what a robot
touches, map with an error close to sigma / sqrt(N) plus the noise of the point's own sighting;
the touch test measures exactly that.

The fit itself is :mod:`services.calibration.fit`. Frames: ``p_cam_m`` camera frame (OpenCV
axes), ``p_base_m`` the UR base frame, metres.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from services.calibration.fit import DegeneratePoints, fit_rigid, pose_errors, transform
from services.learning.episodes import EvaluatedEpisode, episode_seeds, run_episodes
from services.learning.policy import Actor
from services.robot import kinematics
from services.robot.sim import MAX_STEPS, ArmSim
from services.spec import JobSpec
from services.task.camera import CameraPose, quaternion_from_R
from services.task.env import HandEyeEnv, target_box

Pairing = Literal["tip", "target"]


def check_spread(spec: JobSpec) -> None:
    """Refuse a target box that spans fewer than two axes: its tips lie on one line.

    Kabsch's own collinearity test is not enough here: on the physics simulator the servos settle
    a few micrometres off the line, so with a noiseless camera the points pass it and the fit looks
    exact, while with any camera noise the rotation about the line is noise (8 deg, 0.2 m off at
    0.5 mm). The box, not the measured points, says whether that rotation is observable.
    """
    lo, hi = target_box(spec)
    spanned = int(np.count_nonzero(hi > lo))
    if spanned < 2:
        raise DegeneratePoints(
            f"the model's target box spans {spanned} of 3 axes, so its targets lie on a line: the "
            "rotation about that line is not observable, and a rigid transform needs points spread "
            "in 2 or 3 dimensions; train a 2-D or 3-D model to calibrate the camera"
        )


def physics_spec(spec: JobSpec, noise_mm: float | None = None) -> JobSpec:
    """The spec on the physics simulator (servos, as on the robot), with optional camera noise."""
    camera = spec.camera if noise_mm is None else spec.camera.model_copy(update={"noise_mm": noise_mm})
    return spec.model_copy(update={"sim": "physics", "camera": camera})


def collect_pairs(
    policy: Actor,
    spec: JobSpec,
    n_targets: int,
    seed: int,
    camera: CameraPose,
    pairing: Pairing = "tip",
) -> tuple[np.ndarray, np.ndarray, list[EvaluatedEpisode]]:
    """Run the policy once per held-out target; returns (p_cam_m, p_base_m, episodes).

    ``p_base_m`` is the final tip from the joint readings (fk), what the robot controller reports.
    ``p_cam_m`` is the camera's (noisy) sighting of the final tip, or of the target with
    ``pairing="target"``. The targets come from the box with ``seed``'s own random stream.
    """
    lo, hi = target_box(spec)
    targets_base_m = np.random.default_rng([seed, 0]).uniform(lo, hi, (n_targets, 3))
    episodes = run_episodes(policy, spec, targets_base_m, episode_seeds(seed, n_targets), camera=camera)
    eye = _camera_rig(spec, camera, seed=[seed, 1])
    p_base_m = np.array([kinematics.fk(e["joints_rad"])[0] for e in episodes])
    seen_base_m = [e["tip_base_m"] if pairing == "tip" else e["target_base_m"] for e in episodes]
    p_cam_m = np.array([eye.seen_camera_m(np.asarray(p)) for p in seen_base_m])
    return p_cam_m, p_base_m, episodes


def touch_targets(spec: JobSpec, n_touches: int, seed: int) -> np.ndarray:
    """The touch test's targets (n, 3), base frame: new points of the box, not the calibration's."""
    lo, hi = target_box(spec)
    return np.random.default_rng([seed, 2]).uniform(lo, hi, (n_touches, 3))


def touch_test(
    T_base_cam: np.ndarray, spec: JobSpec, n_touches: int, seed: int, camera: CameraPose
) -> np.ndarray:
    """Tip errors (m) touching new targets through the calibration, without the policy.

    Each target is sighted by the camera (with its noise), mapped to the base frame through
    ``T_base_cam``, solved by IK from the home pose, and the UR10's servos drive the arm there in
    MuJoCo; the error is the settled tip's distance from the true target. NaN where IK fails.
    """
    targets_base_m = touch_targets(spec, n_touches, seed)
    rig = _camera_rig(spec, camera, seed=[seed, 3])
    errors_m = np.full(n_touches, np.nan)
    for i, target in enumerate(targets_base_m):
        goal_base_m = transform(T_base_cam, rig.seen_camera_m(target))
        try:
            q_goal = kinematics.ik(goal_base_m, rig.q_home_rad)
        except kinematics.Unreachable:
            continue
        errors_m[i] = np.linalg.norm(movej_from_home(rig.sim, rig.q_home_rad, q_goal) - target)
    return errors_m


def movej_from_home(sim: ArmSim, q_home_rad: np.ndarray, q_goal_rad: np.ndarray) -> np.ndarray:
    """The arm at rest at home, then one ``movej`` to ``q_goal_rad``; returns the settled tip
    (base frame, m). Each move starts from home, so no move depends on the one before it."""
    sim.reset(q_home_rad)
    _movej(sim, q_goal_rad)
    return sim.tip_base_m()


def _movej(sim: ArmSim, q_goal_rad: np.ndarray, max_calls: int = 8) -> None:
    """Drive the servos to ``q_goal_rad`` until they settle, as a controller's ``movej`` does.

    One ``move_to`` gives up after 4 s of simulated time, enough for the policy's short steps but
    not always for a move from home across the whole box; the servos keep their goal, so calling
    it again continues the same motion.
    """
    for _ in range(max_calls):
        if sim.move_to(q_goal_rad) < MAX_STEPS:
            return


def calibrate(
    policy: Actor,
    spec: JobSpec,
    n_targets: int = 200,
    seed: int = 0,
    noise_mm: float | None = None,
    n_touches: int = 100,
    camera: CameraPose | None = None,
    pairing: Pairing = "tip",
) -> dict[str, Any]:
    """Fit ``T_base_cam`` from ``n_targets`` policy episodes and report its accuracy.

    ``spec`` is the policy's; ``noise_mm`` overrides its camera noise (the policy then sees that
    noise too), ``camera`` its true camera pose. Everything runs on the physics simulator. The
    report: ``T_base_cam`` (4x4), its position and quaternion (w, x, y, z), the fit's residuals,
    the pairs used and the inliers kept, the touch test's median / p95 / max error, and, since
    the simulator knows the truth, the rotation (deg) and translation (mm) errors. Raises
    DegeneratePoints for a model whose target box is a line (1-D).
    """
    check_spread(spec)
    spec = physics_spec(spec, noise_mm)
    camera = camera or spec.camera.pose()
    p_cam_m, p_base_m, episodes = collect_pairs(policy, spec, n_targets, seed, camera, pairing)
    fit = fit_rigid(p_cam_m, p_base_m, seed)
    rotation_error_deg, translation_error_mm = pose_errors(fit.T_base_cam, camera.T_base_cam)
    touch_mm = touch_test(fit.T_base_cam, spec, n_touches, seed, camera) * 1e3
    reached = touch_mm[np.isfinite(touch_mm)]
    # The part of the touch error that is the calibration's own: the touch targets as a noiseless
    # camera would see them, mapped through the fit. The rest is the sighting noise and the servos.
    targets_base_m = touch_targets(spec, n_touches, seed)
    seen_true_cam_m = np.array([camera.to_camera(p) for p in targets_base_m])
    mapping_mm = np.linalg.norm(transform(fit.T_base_cam, seen_true_cam_m) - targets_base_m, axis=1) * 1e3
    return {
        "T_base_cam": fit.T_base_cam.tolist(),
        "position_m": fit.T_base_cam[:3, 3].tolist(),
        "quaternion_wxyz": quaternion_from_R(fit.T_base_cam[:3, :3]).tolist(),
        "rotation_error_deg": rotation_error_deg,
        "translation_error_mm": translation_error_mm,
        "residual_rms_mm": fit.residual_rms_m * 1e3,
        "residual_max_mm": float(fit.residuals_m[fit.inliers].max() * 1e3),
        "pairs_used": len(p_cam_m),
        "inliers": int(fit.inliers.sum()),
        "touch_median_error_mm": float(np.median(reached)) if len(reached) else None,
        "touch_p95_error_mm": float(np.percentile(reached, 95)) if len(reached) else None,
        "touch_max_error_mm": float(reached.max()) if len(reached) else None,
        "mapping_median_error_mm": float(np.median(mapping_mm)),
        "touches": n_touches,
        "touches_unreachable": int(n_touches - len(reached)),
        "policy_success_rate": float(np.mean([e["success"] for e in episodes])),
        "noise_mm": spec.camera.noise_mm,
        "pairing": pairing,
        "seed": seed,
    }


def _camera_rig(spec: JobSpec, camera: CameraPose, seed: list[int]) -> HandEyeEnv:
    """An environment used as the rig: its camera model (pose, noise) and its physics arm."""
    rig = HandEyeEnv(spec)
    rig.reset(seed=int(np.random.SeedSequence(seed).generate_state(1)[0]), options={"camera": camera})
    return rig
