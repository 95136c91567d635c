"""Covariances of seen points, as /act and /calibrations take them.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

import math

import numpy as np

from api.schemas.common import Vec3

Cov3 = tuple[Vec3, Vec3, Vec3]
# No variance beyond (50 mm)^2, camera_noise_mm's bound; no entry of a covariance exceeds its
# largest eigenvalue, so entries beyond it are refused before the eigenvalues are computed.
MAX_VARIANCE_MM2 = 50.0**2
# A client's covariance from its own maths is symmetric and PSD only to rounding (~1e-16 of its
# size); this much (relative to its largest entry, at least (1 um)^2) is let through as rounding.
_COVARIANCE_ROUNDING = 1e-6
COVARIANCE_DESCRIPTION = (
    "3x3, row by row, camera frame (OpenCV axes: x right, y down, z forward), mm^2: symmetric, "
    "positive semi-definite, eigenvalues (variances) at most (50 mm)^2 = 2500 mm^2. A camera whose "
    "depth is noisier than its image (one camera and markers, e.g. 0.7 mm along the optical axis "
    "and 0.02 mm across at 1.7 m) sends [[0.0004, 0, 0], [0, 0.0004, 0], [0, 0, 0.49]]"
)


def covariance_problem(cov: Cov3) -> str | None:
    """Why ``cov`` is not a covariance of one seen point this API takes, or None."""
    C = np.array(cov, float)
    largest_mm2 = float(np.abs(C).max())
    if largest_mm2 > MAX_VARIANCE_MM2:
        return (
            f"an entry of {largest_mm2:.4g} mm^2 is beyond the largest variance allowed, (50 mm)^2 = "
            f"{MAX_VARIANCE_MM2:g} mm^2 (no entry of a covariance exceeds its largest eigenvalue): "
            "a covariance is in mm^2, e.g. 0.49 on the diagonal for 0.7 mm of noise"
        )
    rounding_mm2 = _COVARIANCE_ROUNDING * max(1.0, largest_mm2)
    asymmetry = np.abs(C - C.T)
    if asymmetry.max() > rounding_mm2:
        i, j = np.unravel_index(int(asymmetry.argmax()), C.shape)
        return (
            f"not symmetric: entries [{i}][{j}] and [{j}][{i}] differ by {asymmetry.max():.3g} mm^2 "
            f"(at most {rounding_mm2:.3g} mm^2 of rounding is allowed)"
        )
    eigenvalues_mm2 = np.linalg.eigvalsh((C + C.T) / 2)
    if eigenvalues_mm2[0] < -rounding_mm2:
        return (
            f"not positive semi-definite: its smallest eigenvalue is {eigenvalues_mm2[0]:.4g} mm^2, and "
            f"a covariance's eigenvalues are variances, >= 0 (down to -{rounding_mm2:.3g} for rounding)"
        )
    if eigenvalues_mm2[-1] > MAX_VARIANCE_MM2:
        return (
            f"its largest eigenvalue is {eigenvalues_mm2[-1]:.4g} mm^2 ({math.sqrt(eigenvalues_mm2[-1]):.3g} "
            f"mm of noise): at most (50 mm)^2 = {MAX_VARIANCE_MM2:g} mm^2 is allowed"
        )
    return None


def valid_covariance(cov: Cov3 | None) -> Cov3 | None:
    problem = None if cov is None else covariance_problem(cov)
    if problem:
        raise ValueError(problem)
    return cov
