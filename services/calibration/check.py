"""Has the camera moved since it was calibrated? A few new samples against a stored ``T_base_cam``.

Each new sample's residual ``r_i = R p_cam_i + t - p_base_i`` (base frame) is, for an unmoved
camera, Gaussian with covariance ``R Sigma_i R^T + sigma_arm^2 I`` (the sighting's noise and the
arm's, as in :func:`services.calibration.fit.pair_weights`) plus the stored fit's own error, which
is common to all of them: ``J_i C J_j^T`` between samples i and j, ``C`` the stored fit's pose
covariance (its normal matrix's inverse, from the stored samples) and ``J_i = [-[q_i]x, I]``. So
the residuals stacked (3n) have one joint covariance ``S``, and ``r^T S^-1 r`` is a chi-square
with 3n degrees of freedom (computed through Woodbury's identity: S is block-diagonal plus rank 6,
so the check takes O(n) time and memory, never the dense 3n x 3n matrix): "moved" when it
exceeds that chi-square's ``1 - false_alarm`` quantile. An unmoved camera is then called moved
in ``false_alarm`` of the checks, whatever n; how far it moved is the new samples' own fit
against the stored one (3 or more samples off one line), or with fewer their mean residual (a
shift).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from services.calibration.fit import (
    DegeneratePoints,
    fit_rigid_weighted,
    normal_matrix,
    pair_jacobians,
    pair_weights,
    pose_errors,
    transform,
)
from services.calibration.samples import sample_covariances_m2, tips_base_m
from services.robot.arms import UR10, Arm

DEFAULT_FALSE_ALARM = 0.01


@dataclass(frozen=True)
class CheckResult:
    """``moved`` when ``statistic`` > ``threshold`` (chi-square, ``dof``); ``p_value`` the chance of a
    statistic this large for an unmoved camera. ``rotation_deg``/``translation_mm``: how far the new
    samples' own fit is from the stored one (None with fewer than 3 samples off a line);
    ``shift_mm`` their mean residual (base frame); ``mahalanobis`` each sample's own residual in
    its noise."""

    moved: bool
    statistic: float
    dof: int
    threshold: float
    p_value: float
    false_alarm: float
    rotation_deg: float | None
    translation_mm: float | None
    shift_mm: float
    mahalanobis: list[float]


def check_camera(
    T_base_cam: np.ndarray,
    stored_cam_m: np.ndarray,
    stored_cov_cam_m2: np.ndarray,
    new_cam_m: np.ndarray,
    new_base_m: np.ndarray,
    new_cov_cam_m2: np.ndarray,
    false_alarm: float = DEFAULT_FALSE_ALARM,
) -> CheckResult:
    """The test of the module docstring: the stored fit ``T_base_cam`` with the samples it was
    fitted to (``stored_cam_m`` (M, 3), their covariances (M, 3, 3), camera frame, m) against the
    new samples (seen ``new_cam_m``, from the joints ``new_base_m``, covariances ``new_cov_cam_m2``)."""
    T = np.asarray(T_base_cam, float)
    R, t = T[:3, :3], T[:3, 3]
    stored_q = np.asarray(stored_cam_m, float) @ R.T
    H_stored = normal_matrix(stored_q, pair_weights(R, stored_cov_cam_m2))  # C^-1
    new_cam_m, new_base_m = np.asarray(new_cam_m, float), np.asarray(new_base_m, float)
    n = len(new_cam_m)
    q = new_cam_m @ R.T
    r = q + t - new_base_m  # (n, 3)
    J = pair_jacobians(q)  # (n, 3, 6)
    W = pair_weights(R, new_cov_cam_m2)  # (n, 3, 3): the inverse of the sighting's and arm's noise D_i
    # S = D + J C J^T is block-diagonal plus rank 6, so by Woodbury
    # r^T S^-1 r = r^T D^-1 r - u^T (C^-1 + J^T D^-1 J)^-1 u with u = J^T D^-1 r: O(n), never 3n x 3n.
    Wr = np.einsum("nij,nj->ni", W, r)
    u = np.einsum("nji,nj->i", J, Wr)
    statistic = float(np.sum(r * Wr) - u @ np.linalg.solve(H_stored + normal_matrix(q, W), u))
    dof = 3 * n
    threshold = float(chi2.ppf(1.0 - false_alarm, dof))
    # Each sample alone: its block of S, J_i C J_i^T + D_i.
    S_own = J @ np.linalg.inv(H_stored) @ J.transpose(0, 2, 1) + np.linalg.inv(W)
    own = np.sqrt(np.einsum("ni,ni->n", r, np.linalg.solve(S_own, r[..., None])[..., 0])).tolist()
    rotation_deg = translation_mm = None
    if n >= 3:
        try:
            new_T = fit_rigid_weighted(new_cam_m, new_base_m, new_cov_cam_m2).T_base_cam
            rotation_deg, translation_mm = pose_errors(new_T, T)
        except DegeneratePoints:
            pass
    return CheckResult(
        moved=statistic > threshold,
        statistic=statistic,
        dof=dof,
        threshold=threshold,
        p_value=float(chi2.sf(statistic, dof)),
        false_alarm=false_alarm,
        rotation_deg=rotation_deg,
        translation_mm=translation_mm,
        shift_mm=float(np.linalg.norm((transform(T, new_cam_m) - new_base_m).mean(axis=0)) * 1e3),
        mahalanobis=own,
    )


def check_samples(
    T_base_cam: np.ndarray,
    stored_tip_cam_m: np.ndarray,
    stored_tip_cov_cam_mm2: np.ndarray | None,
    stored_residual_rms_mm: float,
    tool_offset_m: np.ndarray,
    tip_cam_m: np.ndarray,
    joints_rad: np.ndarray,
    tip_cov_cam_mm2: np.ndarray | None,
    camera_noise_mm: float | None,
    false_alarm: float = DEFAULT_FALSE_ALARM,
    arm: Arm = UR10,
) -> CheckResult:
    """:func:`check_camera` for a stored calibration (its inlier samples' sightings and
    covariances; without covariances its residual RMS says their noise) and a client's new samples
    (``POST /calibrations/{id}/check``): the tips from the joints with the calibration's tool."""
    stored_tip_cam_m = np.asarray(stored_tip_cam_m, float).reshape(-1, 3)
    if stored_tip_cov_cam_mm2 is None:  # an unweighted calibration: RMS of 3-D residuals, per axis
        stored_noise_mm = stored_residual_rms_mm / np.sqrt(3)
        stored_cov = sample_covariances_m2(len(stored_tip_cam_m), camera_noise_mm=stored_noise_mm)
    else:
        stored_cov = sample_covariances_m2(len(stored_tip_cam_m), stored_tip_cov_cam_mm2)
    tip_cam_m = np.asarray(tip_cam_m, float).reshape(-1, 3)
    return check_camera(
        T_base_cam,
        stored_tip_cam_m,
        stored_cov,
        tip_cam_m,
        tips_base_m(joints_rad, tool_offset_m, arm),
        sample_covariances_m2(len(tip_cam_m), tip_cov_cam_mm2, camera_noise_mm),
        false_alarm,
    )
