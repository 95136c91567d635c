"""The session's calibration as it converges: ``T_base_cam`` by what the session knows so far.

A session starts knowing only the model's nominal camera (the placement its policy was trained
around); once its calibration samples fix a camera, the fit of all of them (the service's own
maths: the tips from the joints on the session's arm, the weighted fit with outlier rejection of
:mod:`services.calibration.fit`, the fit ``POST /calibrations/plan`` reports for the same samples);
once the service has stored the calibration the session goes on with, that one. A recording shows
it as ``base -> camera`` (:mod:`services.cell.drive_recording`).

A fit counts once its own sigmas (from the samples' covariances) are within MAX_SIGMA_DEG and
MAX_SIGMA_MM: samples along one path (an episode's first poses) fit a camera that is tens of
degrees off, which would throw the camera frame about, not converge it (an untrained policy's first
episode on the point camera at 0.5 mm: its fits of 10-18 samples were 5-20 degrees off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from services.calibration.fit import DegeneratePoints, covariance_pose_sigma, fit_rigid_weighted
from services.robot import kinematics
from services.robot.arms import UR10, Arm

# 4 tips off one plane fix a first camera (the plan's SPREAD_SAMPLES).
MIN_SAMPLES = 4
MAX_SIGMA_DEG, MAX_SIGMA_MM = 1.0, 25.0
# Refitted at every sample up to 20, then whenever the samples have grown by a tenth: one fit takes
# ~25 ms whatever their number, so a 500-sample session costs 53 fits, not 500.
_REFIT_GROWTH = 0.1


@dataclass(frozen=True)
class Estimate:
    """``T_base_cam`` (4x4, maps camera-frame points into the base frame) and where it came from:
    ``source`` "nominal" (the model's camera), "fit" (of ``samples`` samples, with its own sigmas)
    or "calibration" (stored by the service as ``calibration_id``; its record has its sigmas)."""

    T_base_cam: np.ndarray
    source: str
    samples: int
    calibration_id: str | None = None
    rotation_sigma_deg: float | None = None
    translation_sigma_mm: float | None = None


class RunningCalibration:
    """The estimate (:attr:`estimate`) from ``prior`` on, as samples come (:meth:`add`) and the
    service stores calibrations (:meth:`stored`)."""

    def __init__(
        self,
        prior_T_base_cam: ArrayLike,
        arm: Arm = UR10,
        tool_offset_m: ArrayLike = kinematics.TOOL_OFFSET_M,
    ):
        self.estimate = Estimate(np.asarray(prior_T_base_cam, float), "nominal", 0)
        self._arm = arm
        self._tool_offset_m = np.asarray(tool_offset_m, float)
        self._tip_cam_m: list[np.ndarray] = []
        self._joints_rad: list[np.ndarray] = []
        self._cov_cam_m2: list[np.ndarray] = []
        self._fitted_at = 0

    def add(self, tip_cam_m: ArrayLike, joints_rad: ArrayLike, cov_cam_m2: ArrayLike) -> bool:
        """One calibration sample: the tip as seen (camera frame), the joints there and the
        sighting's covariance (3x3, m²). True when it gave a new estimate."""
        self._tip_cam_m.append(np.asarray(tip_cam_m, float))
        self._joints_rad.append(np.asarray(joints_rad, float))
        self._cov_cam_m2.append(np.asarray(cov_cam_m2, float))
        n = len(self._tip_cam_m)
        if n < MIN_SAMPLES or n < self._fitted_at + max(1, int(self._fitted_at * _REFIT_GROWTH)):
            return False
        p_cam_m, cov_cam_m2 = np.array(self._tip_cam_m), np.array(self._cov_cam_m2)
        p_base_m = kinematics.fk_batch(np.array(self._joints_rad), self._tool_offset_m, self._arm)
        self._fitted_at = n
        try:
            fit = fit_rigid_weighted(p_cam_m, p_base_m, cov_cam_m2)
        except DegeneratePoints:  # not yet a camera: the estimate stays what it was
            return False
        keep = fit.inliers
        sigma = covariance_pose_sigma(p_cam_m[keep], cov_cam_m2[keep], fit.T_base_cam)
        if sigma.rotation_sigma_deg > MAX_SIGMA_DEG or sigma.translation_sigma_mm > MAX_SIGMA_MM:
            return False
        self.estimate = Estimate(
            fit.T_base_cam, "fit", n, None, sigma.rotation_sigma_deg, sigma.translation_sigma_mm
        )
        return True

    def stored(self, T_base_cam: ArrayLike, calibration_id: str) -> None:
        """The calibration the service stored and the session goes on with."""
        self.estimate = Estimate(
            np.asarray(T_base_cam, float), "calibration", len(self._tip_cam_m), calibration_id
        )
