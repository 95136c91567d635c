"""What a stored calibration knows of a point the arm puts somewhere: where its camera sees it.

Reaching through a calibration, the tip is known twice: the camera sees it (with its sighting's
covariance, along the line of sight often ten times the across), and the arm's forward kinematics
put it at ``p_base``, which the calibration maps into the camera frame. The second is as good as
the calibration near its samples, where a reach ends: there the fit's error at a point is its
pose covariance ``C`` through ``J = [-[q]x, I]`` (``q = p_base - t``, the increments of
:func:`services.calibration.fit.pair_jacobians`), small where the first is large. Fused, the tip
is known to better than either, and ``done`` can be certified where the camera's depth noise alone
cannot (services/serving/closed_loop.py).

``C`` is the stored fit's (its inlier samples' normal matrix, inverted, their covariances as the
residuals allow: :func:`services.calibration.fit.residual_scale2`, as the fit's sigmas), plus the
kinematic allowance of a fit made with the nominal DH (its sigmas as an isotropic pose covariance).
A tip seen farther from the prediction than both noises allow is a camera that has moved, or
another tool: it is not fused (:meth:`CalibratedCamera.fuse` says so).

Frames: ``_base`` the arm's base frame, ``_cam`` the camera frame (OpenCV axes); metres, m^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri

from services.calibration.fit import (
    ARM_SIGMA_MM,
    WeightedPairs,
    normal_matrix,
    pair_jacobians,
    pair_weights,
    residual_scale2,
)

# A seen tip whose Mahalanobis distance from the prediction is beyond this chi-square (3 dof)
# quantile does not describe the same camera: 1 clean sighting in 10,000 is left unfused.
CONSISTENCY_QUANTILE = 0.9999
_CONSISTENT_D2 = float(chdtri(3, 1.0 - CONSISTENCY_QUANTILE))


@dataclass(frozen=True)
class CalibratedCamera:
    """A calibration as a predictor: ``T_base_cam`` and its pose covariance ``pose_cov`` (6x6,
    base-frame rotation increment in rad then camera position in m, as check.py's ``C``)."""

    T_base_cam: np.ndarray
    pose_cov: np.ndarray

    @classmethod
    def from_samples(
        cls,
        T_base_cam: np.ndarray,
        tip_cam_m: np.ndarray,
        tip_base_m: np.ndarray,
        cov_cam_m2: np.ndarray,
        kinematic_rotation_sigma_deg: float = 0.0,
        kinematic_translation_sigma_mm: float = 0.0,
    ) -> CalibratedCamera:
        """From the fit's inlier samples (seen, from the joints, their covariances; camera frame)
        and its kinematic sigmas (0 when the arm's own kinematics were used)."""
        T = np.asarray(T_base_cam, float)
        R = T[:3, :3]
        tip_cam_m, cov_cam_m2 = np.asarray(tip_cam_m, float), np.asarray(cov_cam_m2, float)
        mahalanobis = WeightedPairs(tip_cam_m, np.asarray(tip_base_m, float), cov_cam_m2).mahalanobis(T)
        H = normal_matrix(tip_cam_m @ R.T, pair_weights(R, cov_cam_m2))
        C = np.linalg.inv(H) * residual_scale2(mahalanobis)
        rotation_rad2 = np.radians(kinematic_rotation_sigma_deg) ** 2 / 3.0
        translation_m2 = (kinematic_translation_sigma_mm * 1e-3) ** 2 / 3.0
        C = C + np.diag([rotation_rad2] * 3 + [translation_m2] * 3)
        return cls(T, C)

    def sees(self, p_base_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the camera should see a point at ``p_base_m`` (3,), and that prediction's
        covariance (3, 3, camera frame, m^2): the fit's error there plus the arm's."""
        R, t = self.T_base_cam[:3, :3], self.T_base_cam[:3, 3]
        q = np.asarray(p_base_m, float) - t
        J = pair_jacobians(q[None])[0]
        cov_base_m2 = J @ self.pose_cov @ J.T + (ARM_SIGMA_MM * 1e-3) ** 2 * np.eye(3)
        return R.T @ q, R.T @ cov_base_m2 @ R

    def fuse(self, seen_cam_m: np.ndarray, seen_cov_cam_m2: np.ndarray, p_base_m: np.ndarray) -> Fused:
        """The point seen at ``seen_cam_m`` (covariance ``seen_cov_cam_m2``) and put at
        ``p_base_m`` by the arm, as one estimate, the two weighed by their covariances; the
        sighting alone when they disagree beyond both noises (module docstring)."""
        predicted, P = self.sees(p_base_m)
        seen = np.asarray(seen_cam_m, float)
        seen_cov = np.asarray(seen_cov_cam_m2, float)
        S = P + seen_cov
        gap = seen - predicted
        d2 = float(gap @ np.linalg.solve(S, gap))
        if d2 > _CONSISTENT_D2:
            return Fused(seen, seen_cov, d2, fused=False)
        K = P @ np.linalg.inv(S)  # how far towards the sighting: little where the prediction is sure
        cov = P - K @ P
        return Fused(predicted + K @ gap, (cov + cov.T) / 2, d2, fused=True)


@dataclass(frozen=True)
class Fused:
    """A point from a sighting and a calibration's prediction (camera frame, m and m^2); ``d2``
    the sighting's squared Mahalanobis distance from the prediction (chi-square, 3 dof), and
    ``fused`` False when that was too far to join them (the sighting alone)."""

    p_cam_m: np.ndarray
    cov_cam_m2: np.ndarray
    d2: float
    fused: bool
