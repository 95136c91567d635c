"""The calibration as a predictor of where its camera sees the tip (services/calibration/prior.py),
and the fits and plans that feed it: a fit that a pose sampled over and over does not fool, a
prediction whose covariance holds, and a sighting fused with it, on synthetic cells whose truth the
test knows."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from services.calibration.fit import ARM_SIGMA_MM, fit_rigid_weighted, pose_errors, transform
from services.calibration.plan import Candidate, SigmaGoal, plan_next
from services.calibration.prior import CalibratedCamera

# A marker camera's noise: 0.7 mm along the line of sight, 0.05 mm across (camera frame, m).
COV_CAM_M2 = np.diag([0.05e-3, 0.05e-3, 0.7e-3]) ** 2


def cell(seed: int, n: int = 25):
    """A camera 1.7 m from a 40 cm box, ``n`` tips in it: the truth, the tips from the joints (the
    arm's repeatability on them) and their sightings."""
    rng = np.random.default_rng(seed)
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = Rotation.from_euler("xyz", [170, 5, -30], degrees=True).as_matrix()
    T_base_cam[:3, 3] = [-0.4, 0.9, 1.2]
    p_cam_true_m = rng.uniform(-0.2, 0.2, (n, 3)) + [0.0, 0.0, 1.7]
    p_base_m = transform(T_base_cam, p_cam_true_m) + arm_noise_m(rng, n)
    seen_m = p_cam_true_m + rng.multivariate_normal(np.zeros(3), COV_CAM_M2, n)
    return rng, T_base_cam, p_base_m, seen_m


def arm_noise_m(rng: np.random.Generator, n: int) -> np.ndarray:
    """How far the joints' tip is from the true one: the arm's repeatability, ARM_SIGMA_MM an axis."""
    return rng.normal(0.0, ARM_SIGMA_MM * 1e-3, (n, 3))


def test_a_pose_sampled_again_and_again_does_not_fool_the_robust_fit():
    """Four spread corners and a fifth sampled four times (what a plan did before it sampled a
    marker camera once a pose): a triple of two of that pose's tips and one other fits five of
    eight samples, at two tips, with any rotation about their line, and the search took it for
    the consensus (tens of degrees off; on a rendered cell 22 mm residuals on every sample). The
    repeated sightings see the same pixels (0.01 mm apart), so their error is one, counted four
    times: the fit stays within a fraction of a degree, not exact."""
    corners = np.array([[-1, -1, -1], [1, 1, -1], [1, -1, 1], [-1, 1, 1], [-1, -1, 1]])
    corners_cam_m = corners * 0.2 + [0.0, 0.0, 1.7]
    cov = np.broadcast_to(COV_CAM_M2, (8, 3, 3))
    for seed in range(20):
        rng, T_base_cam, _, _ = cell(seed, n=1)
        p_cam_true_m = np.vstack([corners_cam_m[:4], np.repeat(corners_cam_m[4:], 4, axis=0)])
        p_base_m = transform(T_base_cam, p_cam_true_m) + arm_noise_m(rng, 8)
        seen_m = corners_cam_m + rng.multivariate_normal(np.zeros(3), COV_CAM_M2, 5)
        seen_m = np.vstack([seen_m[:4], seen_m[4] + rng.normal(0.0, 1e-5, (4, 3))])
        weighted = fit_rigid_weighted(seen_m, p_base_m, cov, seed)
        rotation_deg, translation_mm = pose_errors(weighted.T_base_cam, T_base_cam)
        assert rotation_deg < 0.5 and translation_mm < 15.0, (seed, rotation_deg, translation_mm)


def test_the_prediction_covariance_holds_over_many_cells():
    """Where a fitted calibration says the camera sees a tip in the box: its error by the truth,
    in the prediction's own covariance, is a chi-square with 3 degrees of freedom (mean 3, 99 %
    of cells inside its 99 % quantile), over 300 cells."""
    d2 = []
    for seed in range(300):
        rng, T_base_cam, p_base_m, seen_m = cell(seed)
        cov = np.broadcast_to(COV_CAM_M2, (len(seen_m), 3, 3))
        fit = fit_rigid_weighted(seen_m, p_base_m, cov)
        calibrated = CalibratedCamera.from_samples(fit.T_base_cam, seen_m, p_base_m, cov)
        point_cam_m = rng.uniform(-0.2, 0.2, 3) + [0.0, 0.0, 1.7]
        predicted, P = calibrated.sees(transform(T_base_cam, point_cam_m) + arm_noise_m(rng, 1)[0])
        error = predicted - point_cam_m
        d2.append(float(error @ np.linalg.solve(P, error)))
    assert 2.4 < np.mean(d2) < 3.6, np.mean(d2)
    assert np.mean(np.array(d2) <= chi2.ppf(0.99, 3)) >= 0.97


def test_a_sighting_fused_with_the_calibration_is_surer_and_still_honest():
    """The tip seen with its depth noise and put by the arm through the calibration: the fused
    tip's covariance is far below the sighting's along the line of sight, its error by the truth
    still a chi-square's; a tip seen 20 mm from where the calibration puts it is not fused."""
    d2, depth_sigma_mm = [], []
    for seed in range(200):
        rng, T_base_cam, p_base_m, seen_m = cell(seed)
        cov = np.broadcast_to(COV_CAM_M2, (len(seen_m), 3, 3))
        fit = fit_rigid_weighted(seen_m, p_base_m, cov)
        calibrated = CalibratedCamera.from_samples(fit.T_base_cam, seen_m, p_base_m, cov)
        tip_true_cam_m = rng.uniform(-0.1, 0.1, 3) + [0.0, 0.0, 1.7]
        tip_seen_m = tip_true_cam_m + rng.multivariate_normal(np.zeros(3), COV_CAM_M2)
        tip_base_m = transform(T_base_cam, tip_true_cam_m) + arm_noise_m(rng, 1)[0]
        fused = calibrated.fuse(tip_seen_m, COV_CAM_M2, tip_base_m)
        assert fused.fused
        error = fused.p_cam_m - tip_true_cam_m
        d2.append(float(error @ np.linalg.solve(fused.cov_cam_m2, error)))
        depth_sigma_mm.append(np.sqrt(fused.cov_cam_m2[2, 2]) * 1e3)
    assert 2.4 < np.mean(d2) < 3.6, np.mean(d2)
    assert np.median(depth_sigma_mm) < 0.3  # the sighting's alone: 0.7 mm
    moved = calibrated.fuse(tip_seen_m + [0.02, 0.0, 0.0], COV_CAM_M2, tip_base_m)
    assert not moved.fused and moved.d2 > 100 and np.array_equal(moved.p_cam_m, tip_seen_m + [0.02, 0.0, 0.0])


def test_a_marker_camera_is_planned_once_a_pose_and_the_point_camera_may_come_back():
    """With covariances per sample (a marker camera) the plan never sends the arm to a pose it has
    sampled while another is left; the point camera's fresh noise may take it back to one."""
    _, T_base_cam, _, _ = cell(0)
    grid = np.stack(np.meshgrid(*[np.linspace(-0.2, 0.2, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pool = [Candidate(transform(T_base_cam, p + [0.0, 0.0, 1.7]), np.zeros(6)) for p in grid]
    goal = SigmaGoal(1e-6, 1e-6)  # never met: every answer is a pose
    for once, expect_repeat in ((True, False), (False, True)):
        tips: list[np.ndarray] = []
        for _ in range(len(pool)):
            tips_base_m = np.array(tips).reshape(-1, 3)
            seen_m = transform(np.linalg.inv(T_base_cam), tips_base_m)
            cov = np.broadcast_to(COV_CAM_M2, (len(tips), 3, 3))
            step = plan_next(tips_base_m, seen_m, cov, pool, goal, COV_CAM_M2, once_a_pose=once)
            tips.append(step.next.tip_base_m)
        distinct = len({tuple(np.round(t, 6)) for t in tips})
        assert (distinct < len(pool)) == expect_repeat, (once, distinct)
