"""Rigid calibration maths: ``T_base_cam`` from point pairs, robust to outliers, and its spread.

Each pair is one point seen twice: by the camera (``p_cam_m``, camera frame, with its noise) and
by the robot (``p_base_m``, base frame, the tip from the joint readings). ``fit_rigid`` fits
``p_base = R_base_cam p_cam + t_base_cam`` with outlier rejection; ``bootstrap_pose_sigma`` says
how far the fit moves under resampling. The whole path for samples a client collected on its own
robot (``POST /calibrations``) is :mod:`services.calibration.samples`; where the pairs come from
when the policy collects them in the simulator, :mod:`services.calibration.from_policy`.

What bounds the accuracy: the camera noise sigma per axis, the number of pairs N and their
spread s: rotation error ~ sigma / (s sqrt(N)), and the camera *position* error is that rotation
error times the camera's distance from the points (1.7 m for the default camera), so it is the
number that is hardest to get small.

A camera whose noise differs between axes (one camera and markers: 0.7 mm in depth, 0.02 mm
across the image) is fitted better with each pair weighted by its covariance:
``fit_rigid_weighted`` (Gauss-Newton on the Mahalanobis objective from the Kabsch fit, outliers by
their Mahalanobis residual) and ``covariance_pose_sigma`` (the fit's own sigmas from its normal
matrix). Kabsch weighs every direction alike, so the depth noise sets its error; the weighted fit
takes each pair's depth from the others' image positions: 13x closer for that camera
(docs/robot.md).

Frames: ``p_cam_m`` camera frame (OpenCV axes), ``p_base_m`` the UR base frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.spatial.transform import Rotation
from scipy.stats import chi, chi2

from services.work_limit import checkpoint

# A pair is an outlier when its residual is beyond the 99.9 % quantile of the residual norm of
# clean pairs (a 3-D Gaussian error has a chi(3)-distributed norm): 1 in 1000 clean pairs is lost.
_INLIER_QUANTILE = float(chi.ppf(0.999, 3))
_CHI3_MEDIAN = float(chi.median(3))
# Below any camera's resolution: with noiseless points residuals are rounding (1e-15 m), and a
# threshold scaled from them would reject good pairs for rounding differences.
_MIN_THRESHOLD_M = 1e-6
# Least-median-of-squares hypotheses from random triples; 200 find an all-inlier triple with
# probability 1 - 1e-6 even when 30 % of the pairs are outliers ((1 - 0.7^3)^200).
_HYPOTHESES = 200
_MAX_REFITS = 20
# A hypothesis triple thinner than this (its triangle's width over its length, base frame), or
# narrower than _MIN_TRIANGLE_WIDTH_M, is skipped: two of its tips nearly coincide (a pose sampled
# twice, an episode's last steps), so the rotation about its long side is the noise's, and a wrong
# one still fits every sample at those two tips, which can be half of them: the median of a wrong
# fit is then as small as a right one's (a plan's 8 samples, 4 at one pose: 22 mm residuals).
_MIN_TRIANGLE_WIDTH = 0.05
_MIN_TRIANGLE_WIDTH_M = 0.005


class DegeneratePoints(ValueError):
    """The points do not fix a rigid transform (fewer than 3, or all on one line)."""


@dataclass(frozen=True)
class RigidFit:
    """``T_base_cam`` fitted to point pairs, the inlier mask and every pair's residual (m)."""

    T_base_cam: np.ndarray
    inliers: np.ndarray
    residuals_m: np.ndarray

    @property
    def residual_rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_m[self.inliers] ** 2)))


def kabsch(p_cam_m: np.ndarray, p_base_m: np.ndarray) -> np.ndarray:
    """Least-squares rigid ``T_base_cam`` (4x4) with ``p_base ~ R p_cam + t``, no scale.

    Kabsch/Umeyama: with both clouds centred, the rotation maximising sum(p_base . R p_cam) comes
    from the SVD of their cross-covariance; the sign fix keeps it a rotation when the best
    orthogonal matrix would be a reflection (noisy or planar clouds). Raises DegeneratePoints for
    collinear points, whose rotation about their line is not observable.
    """
    p_cam_m = np.asarray(p_cam_m, float)
    p_base_m = np.asarray(p_base_m, float)
    _check_fixes_a_rigid_transform(p_cam_m)
    c_cam, c_base = p_cam_m.mean(axis=0), p_base_m.mean(axis=0)
    q_cam, q_base = p_cam_m - c_cam, p_base_m - c_base
    U, _, Vt = np.linalg.svd(q_cam.T @ q_base)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c_base - R @ c_cam
    return T


def _check_fixes_a_rigid_transform(p_cam_m: np.ndarray) -> None:
    """Raise DegeneratePoints for fewer than 3 points or points on one line."""
    if len(p_cam_m) < 3:
        raise DegeneratePoints(f"a rigid fit needs at least 3 point pairs, got {len(p_cam_m)}")
    spread = np.linalg.svd(p_cam_m - p_cam_m.mean(axis=0), compute_uv=False)
    if spread[1] <= 1e-9 * max(spread[0], 1e-12):
        raise DegeneratePoints(
            "the points lie on one line: the rotation about it is not observable "
            "(a 1-D target box cannot calibrate a camera; use a 2-D or 3-D model)"
        )


def transform(T: np.ndarray, p_m: np.ndarray) -> np.ndarray:
    """Points (N, 3) or one point (3,) through the 4x4 transform ``T``."""
    return np.asarray(p_m, float) @ T[:3, :3].T + T[:3, 3]


def fit_rigid(p_cam_m: np.ndarray, p_base_m: np.ndarray, seed: int = 0) -> RigidFit:
    """``T_base_cam`` by Kabsch with outlier rejection.

    First a least-median-of-squares search (Kabsch on random triples and on all pairs; keep the
    fit whose median residual is smallest), robust to up to half the pairs being outliers without
    knowing the noise level. Its median residual gives the noise scale and the inlier threshold;
    then refit on the inliers and re-threshold from their RMS until the inlier set stops changing.
    """
    p_cam_m = np.asarray(p_cam_m, float)
    p_base_m = np.asarray(p_base_m, float)
    n = len(p_cam_m)

    def residuals(T: np.ndarray) -> np.ndarray:
        return np.linalg.norm(transform(T, p_cam_m) - p_base_m, axis=1)

    best_T = kabsch(p_cam_m, p_base_m)
    best_median = float(np.median(residuals(best_T)))
    rng = np.random.default_rng(seed)
    for _ in range(_HYPOTHESES if n > 3 else 0):
        checkpoint()
        idx = rng.choice(n, 3, replace=False)
        width, length = np.linalg.svd(p_base_m[idx] - p_base_m[idx].mean(axis=0), compute_uv=False)[1::-1]
        if width < max(_MIN_TRIANGLE_WIDTH * length, _MIN_TRIANGLE_WIDTH_M):
            continue
        try:
            T = kabsch(p_cam_m[idx], p_base_m[idx])
        except DegeneratePoints:
            continue
        median = float(np.median(residuals(T)))
        if median < best_median:
            best_T, best_median = T, median

    r = residuals(best_T)
    sigma_m = best_median / _CHI3_MEDIAN
    inliers = r <= max(_INLIER_QUANTILE * sigma_m, _MIN_THRESHOLD_M)
    for _ in range(_MAX_REFITS):
        checkpoint()
        T = kabsch(p_cam_m[inliers], p_base_m[inliers])
        r = residuals(T)
        sigma_m = float(np.sqrt(np.mean(r[inliers] ** 2) / 3.0))  # per-axis noise from the RMS
        new = r <= max(_INLIER_QUANTILE * sigma_m, _MIN_THRESHOLD_M)
        if np.array_equal(new, inliers):
            break
        inliers = new
    return RigidFit(T, inliers, r)


# The base-frame side of every pair is not exact either: the joint readings and the arm's
# repeatability (a UR10e repeats to +-0.05 mm, a CB3 UR10 to +-0.1 mm) put a small isotropic error
# on the tip from the joints, which no camera covariance says. It also keeps every weight finite
# when a client's covariance is singular (a camera that claims to be exact across its image). An
# arm noisier than this makes the covariance sigmas too small, not the bootstrap's.
ARM_SIGMA_MM = 0.05
# The squared Mahalanobis residual of a clean pair is chi-square with 3 dof: as in fit_rigid, 1
# clean pair in 1000 lies beyond the 99.9 % quantile (at the covariances' scale, or the residuals'
# when they scatter more).
_INLIER_CHI2_QUANTILE = float(chi2.ppf(0.999, 3))
_CHI2_3_MEDIAN = float(chi2.median(3))
# Gauss-Newton from Kabsch converges in 4 steps (60 samples, 0.7 / 0.02 mm); it stops when a step
# turns the camera by less than this (rad) and moves it by less than this (m): far below any sigma.
_GN_STEP_TOLERANCE = 1e-12
_GN_MAX_STEPS = 50


@dataclass(frozen=True)
class WeightedRigidFit(RigidFit):
    """A :class:`RigidFit` weighted by each pair's covariance; ``mahalanobis`` is every pair's
    residual in its own noise, sqrt(r^T W r) (dimensionless), which decided the inliers."""

    mahalanobis: np.ndarray


def pair_weights(R_base_cam: np.ndarray, cov_cam_m2: np.ndarray) -> np.ndarray:
    """``W_i = (R Sigma_i R^T + sigma_arm^2 I)^-1`` (N, 3, 3), 1/m^2: the inverse covariance of pair i's
    residual in the base frame, its camera covariance turned into the base frame plus the arm's."""
    return turned(R_base_cam, camera_frame_weights(cov_cam_m2))


def camera_frame_weights(cov_cam_m2: np.ndarray) -> np.ndarray:
    """``(Sigma_i + sigma_arm^2 I)^-1`` (N, 3, 3), camera frame: :func:`pair_weights` before the turn.
    The arm's allowance is isotropic, so ``R (Sigma + s^2 I) R^T = R Sigma R^T + s^2 I`` and the
    inverse turns with the camera: a fit inverts once, not at every step."""
    cov_cam_m2 = np.asarray(cov_cam_m2, float)
    cov_cam_m2 = (cov_cam_m2 + cov_cam_m2.transpose(0, 2, 1)) / 2  # a client's rounding asymmetry
    return np.linalg.inv(cov_cam_m2 + (ARM_SIGMA_MM * 1e-3) ** 2 * np.eye(3))


def turned(R: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``R A_i R^T`` for every 3x3 block of ``A`` (N, 3, 3)."""
    return R @ A @ R.T


def pair_jacobians(q_base_m: np.ndarray) -> np.ndarray:
    """``J_i = [-[q_i]x, I]`` (N, 3, 6): the residual r_i = R p_i + t - b_i's derivative under
    R <- exp([w]) R, t <- t + tau, with q_i = R p_i."""
    J = np.zeros((len(q_base_m), 3, 6))
    J[:, :, :3] = -skew(q_base_m)
    J[:, :, 3:] = np.eye(3)
    return J


def normal_matrix(q_base_m: np.ndarray, W: np.ndarray) -> np.ndarray:
    """``sum J_i^T W_i J_i`` (6x6), J_i of :func:`pair_jacobians`: one matrix product over the
    stacked rows, O(N) time and memory."""
    J = pair_jacobians(q_base_m)
    return J.reshape(-1, 6).T @ (W @ J).reshape(-1, 6)


def camera_normal_matrices(p_cam_m: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Each pair's ``J_i^T A_i J_i`` (N, 6, 6) in the camera frame, ``J_i = [-[p_i]x, I]``: what
    :func:`normal_matrix` sums, turned by D = blockdiag(R^T, R^T) (``H_base = D^T H_cam D``)."""
    J = pair_jacobians(p_cam_m)
    return J.transpose(0, 2, 1) @ (A @ J)


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x for each row of v (N, 3) -> (N, 3, 3): [v]x u = v x u."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    zero = np.zeros_like(x)
    return np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=1).reshape(-1, 3, 3)


class WeightedPairs:
    """Point pairs with their sightings' covariances, as the weighted fit uses them.

    The residual r_i = R p_i + t - b_i weighs by W_i = R A_i R^T, A_i = (Sigma_i + sigma_arm^2 I)^-1
    (:func:`camera_frame_weights`). In the camera frame (s_i = R^T r_i) neither the weights nor the
    Jacobians ``[-[p_i]x, I]`` depend on the fit, so each pair's normal matrix h_i is computed once,
    and a Gauss-Newton step costs a few products over the pairs: O(N) time and memory, even for a
    bootstrap resample (its pairs drawn as counts, not copied)."""

    def __init__(self, p_cam_m: np.ndarray, p_base_m: np.ndarray, cov_cam_m2: np.ndarray) -> None:
        self.p_cam_m = np.asarray(p_cam_m, float)
        self.p_base_m = np.asarray(p_base_m, float)
        self.A = camera_frame_weights(cov_cam_m2)
        self.h = camera_normal_matrices(self.p_cam_m, self.A)

    def __len__(self) -> int:
        return len(self.p_cam_m)

    def subset(self, mask: np.ndarray) -> WeightedPairs:
        pairs = object.__new__(WeightedPairs)
        pairs.p_cam_m, pairs.p_base_m = self.p_cam_m[mask], self.p_base_m[mask]
        pairs.A, pairs.h = self.A[mask], self.h[mask]
        return pairs

    def camera_residuals(self, T: np.ndarray) -> np.ndarray:
        """s_i = R^T r_i (N, 3): each residual in the camera frame, where A_i weighs it."""
        return (transform(T, self.p_cam_m) - self.p_base_m) @ T[:3, :3]

    def mahalanobis(self, T: np.ndarray) -> np.ndarray:
        """Every pair's residual in its own noise, sqrt(r_i^T W_i r_i), at ``T``."""
        s = self.camera_residuals(T)
        return np.sqrt(np.einsum("ni,nij,nj->n", s, self.A, s))

    def normal_matrix_cam(self, counts: np.ndarray | None = None) -> np.ndarray:
        """``sum c_i h_i`` (6x6): the normal matrix in the camera frame. The base frame's is
        ``D^T H D``, D = blockdiag(R^T, R^T), so both give the same sigmas (traces)."""
        flat = self.h.reshape(len(self), 36)
        return (flat.sum(axis=0) if counts is None else counts @ flat).reshape(6, 6)

    def refine(self, T_start: np.ndarray, counts: np.ndarray | None = None) -> np.ndarray:
        """``T_base_cam`` minimising sum c_i r_i^T W_i r_i (``counts`` c_i, 1 each by default),
        by Gauss-Newton from ``T_start``.

        Each step solves the normal equations for a rotation increment w (so3, applied on the
        left: R <- exp([w]) R) and a translation increment, with W at the current R: the camera's
        covariances turn with the camera. (The objective is the Gaussian likelihood of the pairs:
        its log-determinant term does not depend on R, since a rotation keeps the eigenvalues.)
        In the camera frame that system's matrix is the same at every step, so it is factored once."""
        H = cho_factor(self.normal_matrix_cam(counts))
        R, t = T_start[:3, :3].copy(), T_start[:3, 3].copy()
        for _ in range(_GN_MAX_STEPS):
            checkpoint()
            s = (self.p_cam_m @ R.T + t - self.p_base_m) @ R
            As = np.einsum("nij,nj->ni", self.A, s)
            if counts is not None:
                As *= counts[:, None]
            g = np.concatenate([np.cross(self.p_cam_m, As).sum(axis=0), As.sum(axis=0)])
            step_cam = -cho_solve(H, g)
            step = np.concatenate([R @ step_cam[:3], R @ step_cam[3:]])  # the base frame's increments
            R = Rotation.from_rotvec(step[:3]).as_matrix() @ R
            t = t + step[3:]
            if np.abs(step).max() < _GN_STEP_TOLERANCE:
                break
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        return T


def fit_rigid_weighted(
    p_cam_m: np.ndarray, p_base_m: np.ndarray, cov_cam_m2: np.ndarray, seed: int = 0
) -> WeightedRigidFit:
    """``T_base_cam`` weighted by each pair's covariance (m^2, camera frame), with outlier rejection.

    Starts from :func:`fit_rigid` (the robust Kabsch fit), then alternates: the Mahalanobis residual
    d_i of every pair at the current fit; inliers d^2 <= s^2 x the 99.9 % quantile of a chi-square
    with 3 dof; the weighted fit on them (:meth:`WeightedPairs.refine`), until the inlier set stops
    changing. The scale s^2 is 1 (the covariances as sent) unless the residuals show more scatter
    than they claim (the median of d^2 over a chi-square's at the start, the inliers' mean d^2 / 3
    after), then that: covariances that are too small would otherwise reject clean pairs, and
    too large ones (or the ARM_SIGMA_MM allowance on an exact arm) must not tighten the threshold
    beyond what was sent, where the shape of d^2 is no longer a chi-square's. A pair within a
    micrometre (Euclidean) of the fit is always kept, as in :func:`fit_rigid`.
    """
    p_cam_m = np.asarray(p_cam_m, float)
    p_base_m = np.asarray(p_base_m, float)
    pairs = WeightedPairs(p_cam_m, p_base_m, cov_cam_m2)
    T = fit_rigid(p_cam_m, p_base_m, seed).T_base_cam
    # Weights are at most 1 / sigma_arm^2, so a residual of _MIN_THRESHOLD_M has d^2 below this.
    min_d2 = (_MIN_THRESHOLD_M / (ARM_SIGMA_MM * 1e-3)) ** 2
    d = pairs.mahalanobis(T)
    scale2 = max(1.0, float(np.median(d**2)) / _CHI2_3_MEDIAN)
    inliers = d**2 <= max(_INLIER_CHI2_QUANTILE * scale2, min_d2)
    for _ in range(_MAX_REFITS):
        checkpoint()
        _check_fixes_a_rigid_transform(p_cam_m[inliers])  # else the normal matrix is singular
        T = pairs.subset(inliers).refine(T)
        d = pairs.mahalanobis(T)
        scale2 = max(1.0, float(np.mean(d[inliers] ** 2) / 3.0))
        new = d**2 <= max(_INLIER_CHI2_QUANTILE * scale2, min_d2)
        if np.array_equal(new, inliers):
            break
        inliers = new
    residuals_m = np.linalg.norm(transform(T, p_cam_m) - p_base_m, axis=1)
    return WeightedRigidFit(T, inliers, residuals_m, d)


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees: the angle of R_est R_true^T; translation error in mm)."""
    dR = Rotation.from_matrix(T_est[:3, :3] @ T_true[:3, :3].T)
    return float(np.degrees(dR.magnitude())), float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1e3)


BOOTSTRAP_RESAMPLES = 200
# Below this many inliers the pairs bootstrap says little: its resamples repeat the same few pairs
# (with 3 inliers every usable resample is those 3 pairs again, so its spread is 0 by construction).
# Measured on synthetic cells (60-point 3-D box, 0.5 mm camera noise, 100 cells each): the true
# error was within 3 sigma in 90 of 100 cells with 6 inliers, 98 with 10, 100 with 15.
MIN_BOOTSTRAP_INLIERS = 10
_MAX_DRAWS_PER_RESAMPLE = 20


@dataclass(frozen=True)
class PoseSigma:
    """The spread of a fitted ``T_base_cam`` under resampling (see :func:`bootstrap_pose_sigma`)."""

    rotation_sigma_deg: float
    translation_sigma_mm: float
    resamples: int


def bootstrap_pose_sigma(
    p_cam_m: np.ndarray,
    p_base_m: np.ndarray,
    T_base_cam: np.ndarray,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = 0,
    cov_cam_m2: np.ndarray | None = None,
) -> PoseSigma:
    """How far ``T_base_cam`` would move with other samples of the same cell: a pairs bootstrap.

    ``p_cam_m``, ``p_base_m`` are the fit's inlier pairs and ``T_base_cam`` the Kabsch fit of all
    of them (with ``cov_cam_m2``, the pairs' covariances: the weighted fit). Each resample draws as
    many pairs as there are, with replacement (seeded: the same pairs give the same sigmas), and is
    fitted the same way (Kabsch; with covariances :meth:`WeightedPairs.refine` from the full fit); draws
    whose pairs lie on one line are drawn again. With ``dR_k`` the rotation from the full fit's
    ``R_base_cam`` to resample k's and ``dt_k`` the distance between their camera positions
    (``t_base_cam``):

    * ``rotation_sigma_deg = sqrt(mean_k angle(dR_k)^2)`` in degrees, the RMS of the *total*
      rotation angle (not per axis: for an isotropic error it is sqrt(3) times the per-axis sigma);
    * ``translation_sigma_mm = sqrt(mean_k |dt_k|^2)`` in mm, the RMS distance of the camera
      position (again the 3-D norm, not one axis).

    They estimate the RMS of the fit's own error against the true camera, from the samples'
    scatter alone, so they include the camera's noise and the joints' error as they show in the
    residuals, but not a bias every sample shares (a wrong tool offset, a wrong DH table).
    Why a bootstrap and not the fit's covariance: it needs no noise model, and it sees the lever
    of a far camera (position error = rotation error x distance) without linearising.
    """
    p_cam_m = np.asarray(p_cam_m, float)
    p_base_m = np.asarray(p_base_m, float)
    n = len(p_cam_m)
    pairs = None if cov_cam_m2 is None else WeightedPairs(p_cam_m, p_base_m, cov_cam_m2)
    R_full, t_full = T_base_cam[:3, :3], T_base_cam[:3, 3]
    rng = np.random.default_rng(seed)
    angles_rad: list[float] = []
    shifts_m: list[np.floating[Any]] = []
    for _ in range(resamples * _MAX_DRAWS_PER_RESAMPLE):
        checkpoint()
        if len(angles_rad) == resamples:
            break
        idx = rng.integers(0, n, n)
        try:
            if pairs is None:
                T = kabsch(p_cam_m[idx], p_base_m[idx])
            else:  # from the full fit, a few steps from the resample's own optimum
                _check_fixes_a_rigid_transform(p_cam_m[idx])
                T = pairs.refine(T_base_cam, counts=np.bincount(idx, minlength=n).astype(float))
        except DegeneratePoints:
            continue
        angles_rad.append(Rotation.from_matrix(T[:3, :3] @ R_full.T).magnitude())
        shifts_m.append(np.linalg.norm(T[:3, 3] - t_full))
    if not angles_rad:
        raise DegeneratePoints(f"no resample of the {n} pairs fixes a rigid transform")
    return PoseSigma(
        rotation_sigma_deg=float(np.degrees(np.sqrt(np.mean(np.square(angles_rad))))),
        translation_sigma_mm=float(np.sqrt(np.mean(np.square(shifts_m))) * 1e3),
        resamples=len(angles_rad),
    )


# The residuals say whether the covariances were too wide: the squared Mahalanobis residuals summed
# over 3N - 6 degrees of freedom. Sigmas are narrowed by that ratio's one-sided upper bound at this
# confidence, never below it, and never widened (the bootstrap sigmas follow the scatter both ways).
_SCALE_CONFIDENCE = 0.95


def residual_scale2(mahalanobis: np.ndarray) -> float:
    """The factor (<= 1) on the inlier pairs' covariances that their residuals (``mahalanobis``,
    sqrt(r^T W r) each) allow at _SCALE_CONFIDENCE: a camera whose sightings claim more noise than
    they scatter by (a vision's floor that does not show from pose to pose) gets the sigmas its
    samples show, a cell of few samples that happen to fit well is not believed past them."""
    d = np.asarray(mahalanobis, float)
    dof = 3 * len(d) - 6
    if dof <= 0:
        return 1.0
    return min(1.0, float(np.sum(d**2)) / float(chi2.ppf(1.0 - _SCALE_CONFIDENCE, dof)))


def covariance_pose_sigma(
    p_cam_m: np.ndarray, cov_cam_m2: np.ndarray, T_base_cam: np.ndarray, scale2: float = 1.0
) -> PoseSigma:
    """The weighted fit's own uncertainty, from its covariances rather than their scatter.

    The Gauss-Newton normal matrix H = sum J_i^T W_i J_i at ``T_base_cam`` (the fit's inlier pairs,
    their camera-frame covariances in m^2) is the inverse covariance of the fit's rotation
    increment w (R_est = exp([w]) R_true) and camera position, to first order. The sigmas follow
    :func:`bootstrap_pose_sigma`'s definitions: the RMS of the total rotation angle |w| is
    sqrt(trace of H^-1's rotation block), the RMS camera-position distance sqrt(trace of its
    translation block). They are as right as the client's covariances (and ARM_SIGMA_MM) are, times
    ``scale2`` (:func:`residual_scale2`: what the residuals say of them). ``resamples`` is 0.
    """
    H_cam = camera_normal_matrices(np.asarray(p_cam_m, float), camera_frame_weights(cov_cam_m2)).sum(axis=0)
    C = np.linalg.inv(H_cam) * scale2
    rotation_deg, translation_mm = pose_sigmas(C)  # traces: the same in either frame
    return PoseSigma(rotation_sigma_deg=rotation_deg, translation_sigma_mm=translation_mm, resamples=0)


def pose_sigmas(C: np.ndarray) -> tuple[float, float]:
    """(RMS rotation angle in degrees, RMS camera-position distance in mm) of a pose covariance
    ``C`` (6, 6: rotation increment in rad, camera position in m), the inverse normal matrix."""
    return float(np.degrees(np.sqrt(np.trace(C[:3, :3])))), float(np.sqrt(np.trace(C[3:, 3:])) * 1e3)
