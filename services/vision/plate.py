"""The pose of a plate that carries several markers of one point, fitted to all their corners.

The markers that locate one point (the target's, or the tool's) are printed on one flat plate,
parallel to each other: each marker's offset to the point then says where it sits on the plate,
so the point is the origin of one rigid frame (the plate's, axes parallel to the markers') and
every visible marker's corners fix that frame together. Against one marker's own pose that removes
the planar ambiguity (a square of 30 px has two poses that fit it nearly as well, a tilt of twice
the viewing angle apart: at a 0.2 m lever, centimetres) and spreads the corners over the plate,
not one marker. With one marker in view it is that marker's pose, its better solution.

Frames: the plate frame has its origin at the located point and the markers' axes (x right, y up
on the print, z out of the face); ``R_cam_plate``, ``t_cam_plate_m`` map it into the camera frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from services.vision.markers import MarkerObservation, object_corners_m
from services.vision.setup import MarkerSpec


@dataclass(frozen=True)
class PlatePose:
    """The plate's pose: ``t_cam_plate_m`` is the located point. ``cov`` (6, 6): (rotation vector,
    rad; translation, m) for corners of ``corner_sigma_n`` (normalised units) each."""

    R_cam_plate: np.ndarray
    t_cam_plate_m: np.ndarray
    cov: np.ndarray
    corner_sigma_n: float
    reprojection_rms_n: float
    marker_ids: tuple[int, ...]

    def point_cov_cam_m2(self, corner_sigma_n: float | None = None) -> np.ndarray:
        """Covariance (3, 3), m², of the located point, for corners of ``corner_sigma_n`` (default:
        the fit's own)."""
        cov = self.cov[3:, 3:]
        if corner_sigma_n is None:
            return cov
        return cov * (corner_sigma_n / self.corner_sigma_n) ** 2 if self.corner_sigma_n > 0 else cov * 0.0


def fit_plate(observations: Sequence[MarkerObservation], specs: Sequence[MarkerSpec]) -> PlatePose | None:
    """The plate of ``specs`` from the ``observations`` of its markers (one each, any subset);
    None when none is given or no pose fits."""
    if len(observations) != len(specs) or not observations:
        return None
    obj = np.vstack([object_corners_m(spec.side_m) - spec.offset for spec in specs])
    img = np.vstack([o.corners_n for o in observations]).reshape(-1, 1, 2)
    K = np.eye(3)
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    # Every marker's every candidate, moved from the marker to the plate's origin, seeds one fit.
    for observation, spec in zip(observations, specs, strict=True):
        for R_cam_marker, t_cam_marker_m in observation.candidates:
            rvec0, _ = cv2.Rodrigues(R_cam_marker)
            tvec0 = (R_cam_marker @ spec.offset + t_cam_marker_m).reshape(3, 1)
            rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec0, tvec0)
            if tvec[2, 0] <= 0:
                continue
            projected, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
            rms = float(np.sqrt(np.mean(np.sum((projected - img).reshape(-1, 2) ** 2, axis=1))))
            if best is None or rms < best[0]:
                best = (rms, rvec, tvec)
    if best is None:
        return None
    rms, rvec, tvec = best
    sigma_n = float(np.sqrt(np.mean([o.corner_sigma_n**2 for o in observations])))
    _, jacobian = cv2.projectPoints(obj, rvec, tvec, K, None)
    J = jacobian[:, :6]
    try:
        cov = sigma_n**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
    return PlatePose(
        R_cam_plate=cv2.Rodrigues(rvec)[0],
        t_cam_plate_m=tvec.ravel(),
        cov=cov,
        corner_sigma_n=sigma_n,
        reprojection_rms_n=rms,
        marker_ids=tuple(o.marker_id for o in observations),
    )
