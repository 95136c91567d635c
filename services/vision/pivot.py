"""The needle tip's offset in the tool marker's frame, by pivot calibration.

The tool is turned about its tip while the tip rests in one divot: every sighting of the marker,
``R_cam_marker[i]``, ``t_cam_marker_m[i]``, then puts the same tip offset ``x`` (marker frame) at the
same pivot point ``p`` (camera frame), ``R_i x + t_i = p``. Stacked, ``[R_i, -I] [x; p] = -t_i`` is
linear least squares in six unknowns; poses that break it (the tip slipped, a marker misread) are
found by their residuals and left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

MIN_POSES = 4
# The offset's standard error is about a pose's noise / (spread_rad / 2 * sqrt(N)): at 10 degrees and
# 20 poses 2.5 times that noise, unbounded as the spread goes to 0 (the offset then slides with the
# pivot point unobserved).
MIN_SPREAD_DEG = 10.0
# Noise-free residuals are rounding (1e-12 mm); none this small marks a bad pose.
_RESIDUAL_FLOOR_MM = 1e-3
_MAX_REFITS = 10
_ROTATION_TOLERANCE = 1e-6


class PivotError(ValueError):
    """Poses that cannot give a tip offset, or a tip offset file that cannot be read; the message
    says why."""


@dataclass(frozen=True)
class PivotFit:
    """A pivot calibration.

    ``tip_offset_marker_m`` (3,) is the tip in the marker frame and ``pivot_cam_m`` (3,) the point
    it rested on in the camera frame, fitted to the poses ``inliers`` (N,) marks.
    ``tip_offset_sigma_mm`` (3,) is the offset's standard error per axis, from the inliers'
    residual scatter. ``residuals_mm`` (N,) is each pose's distance ``|R_i x + t_i - p|`` under the
    fit, rejected poses included; ``residual_rms_mm`` its RMS over the inliers.
    ``rotation_spread_deg`` is how far the inliers' orientations spread (see :func:`rotation_spread`).
    """

    tip_offset_marker_m: np.ndarray
    pivot_cam_m: np.ndarray
    tip_offset_sigma_mm: np.ndarray
    residual_rms_mm: float
    residuals_mm: np.ndarray
    inliers: np.ndarray
    rotation_spread_deg: float


def calibrate_pivot(
    R_cam_marker: ArrayLike,
    t_cam_marker_m: ArrayLike,
    min_spread_deg: float = MIN_SPREAD_DEG,
    outlier_factor: float = 3.0,
) -> PivotFit:
    """The tip offset from N >= 4 marker poses (``R_cam_marker`` (N, 3, 3), ``t_cam_marker_m``
    (N, 3)) taken with the tip on one point.

    Poses whose residual exceeds ``outlier_factor`` times the median residual are left out and the
    rest refitted until the set holds still (at 3, Gaussian noise alone puts a good pose over it
    once in 10^4 when isotropic, once in 500 when in one plane as rotation noise at the tip's lever
    is; ``math.inf`` keeps every pose). Raises PivotError for fewer than four poses, for
    poses that are not rotations, or when the poses fitted spread less than ``min_spread_deg``.
    """
    if not outlier_factor > 1:
        raise PivotError(f"outlier_factor must exceed 1 (the median pose is an inlier), got {outlier_factor}")
    if not min_spread_deg > 0:
        raise PivotError(
            f"min_spread_deg must be positive (at 0 the offset is unobservable), got {min_spread_deg}"
        )
    R, t = _checked_poses(R_cam_marker, t_cam_marker_m)
    inliers = np.ones(len(R), bool)
    for _ in range(_MAX_REFITS):
        fit = _fit(R, t, inliers, min_spread_deg)
        threshold_mm = max(outlier_factor * float(np.median(fit.residuals_mm)), _RESIDUAL_FLOOR_MM)
        kept = fit.residuals_mm <= threshold_mm
        if np.array_equal(kept, inliers):
            break
        inliers = kept
    return fit


def rotation_spread(R_cam_marker: np.ndarray) -> tuple[float, np.ndarray]:
    """How far the orientations (N, 3, 3) spread, in degrees, in the direction of the tip offset they
    observe least, and that direction (a unit vector in the marker frame).

    Eliminating the pivot point leaves ``sum (R_i - R_mean)^T (R_i - R_mean) x = ...``: the offset
    along a direction ``u`` is observed by how far the rotations move ``u``. The spread is
    ``2 asin(sqrt(lambda_min))`` of the mean of ``(R_i - R_mean)^T (R_i - R_mean)``, ``u`` its
    eigenvector: about twice the RMS angle by which the poses turn away from their mean about the
    axes perpendicular to ``u`` (tilts of +-theta about two axes give about 1.4 theta), and 0 when
    every pose turns about one axis (the offset along that axis is then not observable).
    """
    deviation = R_cam_marker - R_cam_marker.mean(axis=0)
    scatter = np.einsum("nji,njk->ik", deviation, deviation) / len(R_cam_marker)
    eigenvalues, eigenvectors = np.linalg.eigh(scatter)
    spread_deg = math.degrees(2 * math.asin(min(1.0, math.sqrt(max(eigenvalues[0], 0.0)))))
    return spread_deg, eigenvectors[:, 0]


def _checked_poses(R_cam_marker: ArrayLike, t_cam_marker_m: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R_cam_marker, float)
    t = np.asarray(t_cam_marker_m, float)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (len(R), 3):
        raise PivotError(
            f"poses must be R_cam_marker (N, 3, 3) and t_cam_marker_m (N, 3), got {R.shape} and {t.shape}"
        )
    if len(R) < MIN_POSES:
        raise PivotError(f"pivot calibration needs at least {MIN_POSES} poses, got {len(R)}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise PivotError("the poses hold NaN or infinite numbers")
    orthonormal = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)) < _ROTATION_TOLERANCE
    bad = np.flatnonzero(~orthonormal | (np.linalg.det(R) < 0))
    if bad.size:
        raise PivotError(f"R_cam_marker[{bad[0]}] is not a rotation matrix: {R[bad[0]].tolist()}")
    return R, t


def _fit(R: np.ndarray, t: np.ndarray, inliers: np.ndarray, min_spread_deg: float) -> PivotFit:
    """Least squares on the poses ``inliers`` marks; residuals for all of them."""
    R_in, t_in = R[inliers], t[inliers]
    if len(R_in) < MIN_POSES:
        raise PivotError(
            f"only {len(R_in)} of {len(R)} poses agree on one pivot point; at least {MIN_POSES} are needed"
        )
    spread_deg, weakest_marker = rotation_spread(R_in)
    if spread_deg < min_spread_deg:
        raise PivotError(
            f"the {len(R_in)} poses' orientations spread {spread_deg:.1f} degrees, at least "
            f"{min_spread_deg:g} are needed: the tip offset along the marker axis "
            f"{np.round(weakest_marker, 2).tolist()} is hardly observable; turn the tool about its tip "
            "in two directions, well apart"
        )
    A = np.concatenate([R_in, np.broadcast_to(-np.eye(3), R_in.shape)], axis=2).reshape(-1, 6)
    solution, *_ = np.linalg.lstsq(A, -t_in.reshape(-1), rcond=None)
    tip_m, pivot_m = solution[:3], solution[3:]
    residuals_m = np.linalg.norm(R @ tip_m + t - pivot_m, axis=1)
    # the standard error of least squares: the residual variance per equation times (A^T A)^-1
    dof = A.shape[0] - A.shape[1]
    variance_m2 = float(np.sum(residuals_m[inliers] ** 2)) / dof
    covariance_m2 = variance_m2 * np.linalg.inv(A.T @ A)
    return PivotFit(
        tip_offset_marker_m=tip_m,
        pivot_cam_m=pivot_m,
        tip_offset_sigma_mm=1e3 * np.sqrt(np.diag(covariance_m2)[:3]),
        residual_rms_mm=1e3 * float(np.sqrt(np.mean(residuals_m[inliers] ** 2))),
        residuals_mm=1e3 * residuals_m,
        inliers=inliers.copy(),
        rotation_spread_deg=spread_deg,
    )
