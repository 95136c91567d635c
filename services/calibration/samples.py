"""A client's calibration samples (joints read from its controller, the tip as its camera saw it)
to ``T_base_cam``: the tips from the joints on the cell's own arm, the spread check, the fit (Kabsch
or, with covariances, the weighted one) and its sigmas (``POST /calibrations``). The maths is
:mod:`services.calibration.fit`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.calibration.fit import (
    MIN_BOOTSTRAP_INLIERS,
    DegeneratePoints,
    PoseSigma,
    WeightedPairs,
    bootstrap_pose_sigma,
    covariance_pose_sigma,
    fit_rigid,
    fit_rigid_weighted,
    residual_scale2,
)
from services.robot import kinematics
from services.robot.arms import UR10, Arm
from services.task.camera import quaternion_from_R

# Tips closer than this (RMS) to one straight line leave the rotation about that line to the
# camera noise: with 0.5 mm noise and 1 mm of spread it is off by tens of degrees. A real cell
# spreads its samples over centimetres, so this refuses only samples that cannot calibrate.
MIN_OFF_LINE_SPREAD_M = 1e-3


def tips_base_m(
    joints_rad: np.ndarray, tool_offset_m: np.ndarray = kinematics.TOOL_OFFSET_M, arm: Arm = UR10
) -> np.ndarray:
    """The tip (N, 3), base frame, of each joint vector of ``joints_rad`` (N, 6), by the arm's
    kinematics (its calibrated chain, or the nominal DH)."""
    return kinematics.fk_batch(np.asarray(joints_rad, float).reshape(-1, 6), tool_offset_m, arm)


def sample_covariances_m2(
    n: int, tip_cov_cam_mm2: np.ndarray | None = None, camera_noise_mm: float | None = None
) -> np.ndarray:
    """``n`` samples' covariances (n, 3, 3), camera frame, m²: as sent (mm²), or ``camera_noise_mm``
    per axis for every one."""
    if tip_cov_cam_mm2 is not None:
        return np.asarray(tip_cov_cam_mm2, float).reshape(n, 3, 3) * 1e-6
    if n == 0:
        return np.zeros((0, 3, 3))
    if camera_noise_mm is None:
        raise ValueError("a sample's noise is its covariance or camera_noise_mm; neither was given")
    return np.broadcast_to(np.eye(3) * (camera_noise_mm * 1e-3) ** 2, (n, 3, 3))


def off_line_spread_m(p_m: np.ndarray) -> float:
    """RMS distance (m) of the points from their best-fit straight line: 0 when collinear."""
    q = np.asarray(p_m, float) - np.mean(p_m, axis=0)
    s = np.linalg.svd(q, compute_uv=False)
    return float(np.sqrt(np.sum(s[1:] ** 2) / len(q)))


def check_samples_spread(p_base_m: np.ndarray, p_cam_m: np.ndarray) -> None:
    """Refuse samples whose tips lie on (or within a millimetre of) one line, in either frame:
    the rotation about that line is not observable, whatever the fit would print."""
    for frame, p_m in (("base frame, from the joints", p_base_m), ("camera frame, as seen", p_cam_m)):
        spread_m = off_line_spread_m(p_m)
        if spread_m < MIN_OFF_LINE_SPREAD_M:
            raise DegeneratePoints(
                f"the samples' tips ({frame}) lie on one line (RMS {spread_m * 1e3:.3f} mm off it; "
                f"at least {MIN_OFF_LINE_SPREAD_M * 1e3:g} mm is needed): the camera's rotation about "
                "that line is not observable; collect samples spread in 2 or 3 dimensions"
            )


def model_sigma(
    T_base_cam: np.ndarray, tip_cam_m: np.ndarray, tip_base_m: np.ndarray, cov_cam_m2: np.ndarray
) -> PoseSigma:
    """The weighted fit's covariance sigmas for its inlier samples (seen, from the joints, their
    covariances in m^2), the covariances as the residuals allow (:func:`residual_scale2`): what
    ``*_sigma_model_*`` report, on the answer and on every read of the stored record."""
    pairs = WeightedPairs(np.asarray(tip_cam_m, float), np.asarray(tip_base_m, float), cov_cam_m2)
    scale2 = residual_scale2(pairs.mahalanobis(np.asarray(T_base_cam, float)))
    return covariance_pose_sigma(tip_cam_m, cov_cam_m2, T_base_cam, scale2)


def fit_samples(
    tip_cam_m: np.ndarray,
    joints_rad: np.ndarray,
    tool_offset_m: np.ndarray = kinematics.TOOL_OFFSET_M,
    seed: int = 0,
    tip_cov_cam_mm2: np.ndarray | None = None,
    arm: Arm = UR10,
) -> dict[str, Any]:
    """``T_base_cam`` from a client's samples: each the camera's sighting of the tip (camera
    frame) and the controller's joints at the same settled pose, and optionally the sighting's
    covariance (``tip_cov_cam_mm2``, (N, 3, 3), camera frame, mm^2: every sample's or none).

    The tip in the base frame comes from the joints through the arm's kinematics (its calibrated
    chain, or its published DH parameters) and ``tool_offset_m`` (the tip in the flange frame);
    :func:`fit_rigid` fits the pairs with outlier rejection (with covariances
    :func:`fit_rigid_weighted`: each pair weighted by its covariance, outliers by their Mahalanobis
    residual), and :func:`bootstrap_pose_sigma` gives the uncertainty
    from the inliers (``None`` sigmas below MIN_BOOTSTRAP_INLIERS inliers). With covariances the
    record also has :func:`covariance_pose_sigma`'s sigmas (``*_sigma_model_*``; ``None`` without).
    There is no truth to compare with: the camera is the client's. Seeded, so the same samples
    always give the same record. Raises DegeneratePoints for samples that cannot fix a rigid
    transform.
    """
    p_cam_m = np.asarray(tip_cam_m, float)
    p_base_m = tips_base_m(joints_rad, tool_offset_m, arm)
    cov_cam_m2 = None if tip_cov_cam_mm2 is None else sample_covariances_m2(len(p_cam_m), tip_cov_cam_mm2)
    if len(p_cam_m) < 3:
        raise DegeneratePoints(f"a rigid fit needs at least 3 samples, got {len(p_cam_m)}")
    check_samples_spread(p_base_m, p_cam_m)
    try:
        if cov_cam_m2 is None:
            fit = fit_rigid(p_cam_m, p_base_m, seed)
        else:
            fit = fit_rigid_weighted(p_cam_m, p_base_m, cov_cam_m2, seed)
    except DegeneratePoints as exc:
        raise DegeneratePoints(
            f"the samples disagree with each other: after outlier rejection fewer than 3 off one "
            f"line are left ({exc}); check that each sample's tip_cam_m and joints_rad were recorded "
            "at the same settled pose, and with the tool_offset_m of the tool the camera sees"
        ) from exc
    # The outliers may have been all that lifted the samples off a line: check what the fit kept.
    try:
        check_samples_spread(p_base_m[fit.inliers], p_cam_m[fit.inliers])
    except DegeneratePoints as exc:
        raise DegeneratePoints(
            f"{exc} (after {int((~fit.inliers).sum())} of {len(p_cam_m)} samples were rejected as outliers)"
        ) from exc
    n_inliers = int(fit.inliers.sum())
    inlier_cov_m2 = None if cov_cam_m2 is None else cov_cam_m2[fit.inliers]
    sigma = None
    if n_inliers >= MIN_BOOTSTRAP_INLIERS:
        sigma = bootstrap_pose_sigma(
            p_cam_m[fit.inliers], p_base_m[fit.inliers], fit.T_base_cam, seed=seed, cov_cam_m2=inlier_cov_m2
        )
    T = fit.T_base_cam
    model = None
    if inlier_cov_m2 is not None:
        model = model_sigma(T, p_cam_m[fit.inliers], p_base_m[fit.inliers], inlier_cov_m2)
    return {
        "T_base_cam": T.tolist(),
        "position_m": T[:3, 3].tolist(),
        "quaternion_wxyz": quaternion_from_R(T[:3, :3]).tolist(),
        "residual_rms_mm": fit.residual_rms_m * 1e3,
        "residual_max_mm": float(fit.residuals_m[fit.inliers].max() * 1e3),
        "residuals_mm": (fit.residuals_m * 1e3).tolist(),
        "inlier_mask": fit.inliers.tolist(),
        "n_samples": len(p_cam_m),
        "n_inliers": n_inliers,
        "rotation_sigma_deg": sigma.rotation_sigma_deg if sigma else None,
        "translation_sigma_mm": sigma.translation_sigma_mm if sigma else None,
        "sigma_method": "bootstrap",
        "bootstrap_resamples": sigma.resamples if sigma else None,
        "rotation_sigma_model_deg": model.rotation_sigma_deg if model else None,
        "translation_sigma_model_mm": model.translation_sigma_mm if model else None,
    }
