"""services.vision.pivot: the tip offset from synthetic marker poses turned about a known pivot."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.vision.pivot import (
    PivotError,
    calibrate_pivot,
    rotation_spread,
)

TIP_MARKER_M = np.array([0.012, -0.018, 0.155])  # a 15 cm needle, a little off the marker's axis
PIVOT_CAM_M = np.array([0.08, -0.05, 0.85])
R_CAM_MARKER_MEAN = Rotation.from_euler("xyz", [165, 10, 30], degrees=True)  # marker facing the camera


def pivot_poses(
    n: int, seed: int, max_tilt_deg: float = 25.0, noise_mm: float = 0.0, noise_deg: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` marker poses turned up to ``max_tilt_deg`` about each axis with the tip on PIVOT_CAM_M,
    then seen with Gaussian noise of ``noise_mm`` per axis and ``noise_deg`` about each axis."""
    rng = np.random.default_rng(seed)
    tilts = Rotation.from_rotvec(rng.uniform(-max_tilt_deg, max_tilt_deg, (n, 3)), degrees=True)
    R_cam_marker = (R_CAM_MARKER_MEAN * tilts).as_matrix()
    t_cam_marker_m = PIVOT_CAM_M - R_cam_marker @ TIP_MARKER_M
    seen = Rotation.from_rotvec(rng.normal(0.0, noise_deg, (n, 3)), degrees=True).as_matrix() @ R_cam_marker
    return seen, t_cam_marker_m + rng.normal(0.0, noise_mm / 1e3, (n, 3))


def test_exact_poses_give_the_exact_offset() -> None:
    fit = calibrate_pivot(*pivot_poses(12, seed=1))
    assert np.allclose(fit.tip_offset_marker_m, TIP_MARKER_M, atol=1e-12)
    assert np.allclose(fit.pivot_cam_m, PIVOT_CAM_M, atol=1e-12)
    assert fit.inliers.all() and fit.residual_rms_mm < 1e-9 and fit.residuals_mm.shape == (12,)


def test_low_noise_recovers_the_offset_within_a_tenth_of_a_millimetre() -> None:
    fit = calibrate_pivot(*pivot_poses(40, seed=2, noise_mm=0.05, noise_deg=0.02))
    error_mm = 1e3 * (fit.tip_offset_marker_m - TIP_MARKER_M)
    assert np.abs(error_mm).max() < 0.1
    assert np.all(np.abs(error_mm) < 4 * fit.tip_offset_sigma_mm)
    assert np.linalg.norm(1e3 * (fit.pivot_cam_m - PIVOT_CAM_M)) < 0.1
    # 0.05 mm per axis and 0.02 degrees at a 15 cm lever: about 0.1 mm of residual
    assert 0.03 < fit.residual_rms_mm < 0.2
    assert fit.rotation_spread_deg > 30


def test_the_standard_error_matches_the_scatter_of_repeated_calibrations() -> None:
    offsets_mm, sigmas_mm = [], []
    for seed in range(300):
        fit = calibrate_pivot(*pivot_poses(20, seed=seed, noise_mm=0.2), outlier_factor=math.inf)
        offsets_mm.append(1e3 * fit.tip_offset_marker_m)
        sigmas_mm.append(fit.tip_offset_sigma_mm)
    ratio = np.std(offsets_mm, axis=0) / np.sqrt(np.mean(np.square(sigmas_mm), axis=0))
    assert np.all((ratio > 0.8) & (ratio < 1.25))


def test_outlying_poses_are_rejected_and_the_rest_refitted() -> None:
    R_cam_marker, t_cam_marker_m = pivot_poses(40, seed=3, noise_mm=0.05, noise_deg=0.02)
    slipped = [4, 11, 25, 33]
    t_cam_marker_m[slipped] += np.random.default_rng(4).normal(0.0, 5e-3, (4, 3))  # the tip slipped ~5 mm
    fit = calibrate_pivot(R_cam_marker, t_cam_marker_m)
    assert np.flatnonzero(~fit.inliers).tolist() == slipped
    assert np.abs(1e3 * (fit.tip_offset_marker_m - TIP_MARKER_M)).max() < 0.1
    assert fit.residuals_mm[slipped].min() > 10 * fit.residual_rms_mm
    kept_all = calibrate_pivot(R_cam_marker, t_cam_marker_m, outlier_factor=math.inf)
    assert kept_all.inliers.all()
    assert np.abs(1e3 * (kept_all.tip_offset_marker_m - TIP_MARKER_M)).max() > 0.1


def test_fewer_than_four_poses_are_refused() -> None:
    with pytest.raises(PivotError, match="at least 4 poses, got 3"):
        calibrate_pivot(*pivot_poses(3, seed=5))


def test_poses_all_alike_are_refused() -> None:
    R_cam_marker, t_cam_marker_m = pivot_poses(10, seed=6, max_tilt_deg=2.0)
    with pytest.raises(PivotError, match=r"orientations spread \d\.\d degrees, at least 10 are needed"):
        calibrate_pivot(R_cam_marker, t_cam_marker_m)
    assert calibrate_pivot(R_cam_marker, t_cam_marker_m, min_spread_deg=1.0).inliers.all()


def test_spinning_about_one_axis_is_refused_naming_it() -> None:
    spins = Rotation.from_euler("z", np.linspace(-60, 60, 10)[:, None], degrees=True)
    R_cam_marker = (R_CAM_MARKER_MEAN * spins).as_matrix()
    t_cam_marker_m = PIVOT_CAM_M - R_cam_marker @ TIP_MARKER_M
    with pytest.raises(PivotError, match=r"spread 0\.0 degrees.*marker axis \[-?0\.0, -?0\.0, -?1\.0\]"):
        calibrate_pivot(R_cam_marker, t_cam_marker_m)


def test_the_spread_of_tilts_about_two_axes() -> None:
    theta = math.radians(10)
    tilts = Rotation.from_rotvec([[theta, 0, 0], [-theta, 0, 0], [0, theta, 0], [0, -theta, 0]])
    spread_deg, weakest = rotation_spread(tilts.as_matrix())
    assert spread_deg == pytest.approx(math.sqrt(2) * 10, rel=0.01)
    assert abs(weakest[2]) < 1e-9  # the needle axis z is seen by both tilts; x and y by one each


def test_too_few_poses_left_after_rejection_are_refused() -> None:
    # with five poses two slips leave three that agree: too few to fit
    R_cam_marker, t_cam_marker_m = pivot_poses(5, seed=5, noise_mm=0.05)
    t_cam_marker_m[[3, 4]] += np.random.default_rng(5).normal(0.0, 5e-3, (2, 3))
    with pytest.raises(PivotError, match="only 3 of 5 poses agree on one pivot point"):
        calibrate_pivot(R_cam_marker, t_cam_marker_m)


def test_malformed_poses_are_refused() -> None:
    R_cam_marker, t_cam_marker_m = pivot_poses(6, seed=9)
    with pytest.raises(PivotError, match=r"got \(6, 3, 3\) and \(5, 3\)"):
        calibrate_pivot(R_cam_marker, t_cam_marker_m[:5])
    scaled = R_cam_marker.copy()
    scaled[2] *= 1.01
    with pytest.raises(PivotError, match=r"R_cam_marker\[2\] is not a rotation matrix"):
        calibrate_pivot(scaled, t_cam_marker_m)
    mirrored = R_cam_marker.copy()
    mirrored[3] *= -1
    with pytest.raises(PivotError, match=r"R_cam_marker\[3\] is not a rotation matrix"):
        calibrate_pivot(mirrored, t_cam_marker_m)
    t_cam_marker_m[0, 0] = np.nan
    with pytest.raises(PivotError, match="NaN"):
        calibrate_pivot(R_cam_marker, t_cam_marker_m)
    with pytest.raises(PivotError, match="outlier_factor must exceed 1"):
        calibrate_pivot(R_cam_marker, t_cam_marker_m, outlier_factor=0.5)
    with pytest.raises(PivotError, match="min_spread_deg must be positive"):
        calibrate_pivot(R_cam_marker, t_cam_marker_m, min_spread_deg=0.0)
