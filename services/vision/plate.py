"""The pose of a plate that carries several markers of one point, fitted to all their corners, and
what the corners leave undecided.

The markers that locate one point (the target's, or the tool's) are printed on one flat plate,
parallel to each other: each marker's offset to the point then says where it sits on the plate,
so the point is the origin of one rigid frame (the plate's, axes parallel to the markers') and
every visible marker's corners fix that frame together.

A flat plate that nearly faces the camera fixes its tilt only at second order (its image shrinks
as cos θ): two poses, tilted either way, fit its corners almost equally well, and a point at a
lever L from the plate moves by L times the difference. One linearised covariance, at whichever
pose fitted best, is blind to that. So the fit looks for every pose the corners allow (a
Gauss-Newton from each marker's two planar solutions), and the point's posterior is the mixture
of those poses' Laplace approximations, each weighted by its evidence (its chi-square, tempered
by the best pose's misfit, and its covariance's volume): :class:`PlateFit` gives the mixture's
mean and covariance. Where one pose fits far better, that is its own mean and covariance.

Several sightings of one plate can be fitted together (:func:`fit_views`): their plate turned the
same way in the camera (the tool at one flange orientation, whose tilt then has every sighting's
corners behind it) or standing still altogether (the target while nobody moves it). The rotation
(or the whole pose) is then one for all views, and each view's own translation is left to its own
corners. The views' noise is independent, so their evidence adds: the wrong tilt, whose image
moves with the line of sight, loses a little more at every sighting. Their floor is not: the
shared rotation's covariance has the noise averaged over the views and one view's floor.

Frames: the plate frame has its origin at the located point and the markers' axes (x right, y up
on the print, z out of the face); ``R_cam_plate``, ``t_cam_plate_m`` map it into the camera frame.
Image coordinates are undistorted and normalised (pixels over the focal length).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import cv2
import numpy as np

from services.vision.markers import MarkerObservation, object_corners_m
from services.vision.setup import MarkerSpec

Shared = Literal["rotation", "pose"]
# Gauss-Newton steps from each start; it converges in 3-6 from a marker's planar solution.
_MAX_STEPS = 30
_STEP_TOLERANCE = 1e-10
# Two fits are one pose when their rotations are closer than this (rad) and their points than this (m).
_SAME_ROTATION_RAD = 1e-4
_SAME_POINT_M = 1e-5
# A pose whose evidence is this far below the best one's is left out of the mixture (e^-25).
_MIN_LOG_WEIGHT = -25.0


@dataclass(frozen=True)
class PlateView:
    """One plate's corners in one sighting: ``obj_m`` (4 M, 3) in the plate frame, their image
    ``img_n`` (4 M, 2), marker by marker, each corner's standard error ``sigma_n`` (4 M,): its
    noise and a floor ``floor_n`` (4 M,) that averaging frames does not remove, in quadrature;
    and the poses to start from."""

    obj_m: np.ndarray
    img_n: np.ndarray
    sigma_n: np.ndarray
    starts: tuple[tuple[np.ndarray, np.ndarray], ...]
    marker_ids: tuple[int, ...]
    floor_n: np.ndarray

    @classmethod
    def of(
        cls,
        observations: Sequence[MarkerObservation],
        specs: Sequence[MarkerSpec],
        corners_n: Sequence[np.ndarray] | None = None,
        noise_n: Sequence[float] | None = None,
        floor_n: float | Sequence[float] = 0.0,
    ) -> PlateView:
        """The view of ``specs``' markers from their ``observations`` (one each), with their
        corners (4, 2) and noise as given (frames averaged) or as observed, and the floor (one for
        all markers, or each one's)."""
        corners = corners_n if corners_n is not None else [o.corners_n for o in observations]
        noise = np.array(noise_n if noise_n is not None else [o.corner_sigma_n for o in observations])
        floor = np.broadcast_to(np.asarray(floor_n, float), noise.shape)
        starts = tuple(
            (R, R @ spec.offset + t)  # the marker's pose moved to the plate's origin, the point
            for o, spec in zip(observations, specs, strict=True)
            for R, t in o.candidates
        )
        return cls(
            obj_m=np.vstack([object_corners_m(spec.side_m) - spec.offset for spec in specs]),
            img_n=np.vstack(corners),
            sigma_n=np.repeat(np.sqrt(noise**2 + floor**2), 4),
            starts=starts,
            marker_ids=tuple(o.marker_id for o in observations),
            floor_n=np.repeat(floor, 4),
        )

    def markers(self) -> dict[int, tuple[np.ndarray, np.ndarray, float, float]]:
        """Each marker's (object corners (4, 3), image corners (4, 2), noise without the floor, floor)."""
        out = {}
        for k, marker_id in enumerate(self.marker_ids):
            rows = slice(4 * k, 4 * k + 4)
            floor = float(self.floor_n[4 * k])
            noise = float(np.sqrt(max(self.sigma_n[4 * k] ** 2 - floor**2, 0.0)))
            out[marker_id] = (self.obj_m[rows], self.img_n[rows], noise, floor)
        return out


@dataclass(frozen=True)
class PlatePose:
    """One pose the corners allow: the shared rotation, each view's translation (the located point),
    the chi-square of all views' corners, and the covariance (Laplace) of the rotation increment
    (rad, left: R <- exp([w]) R) and each view's translation (m): ``cov_w`` (3, 3), ``cov_t`` (K, 3, 3)
    and ``cov_wt`` (K, 3, 3) their cross terms."""

    R_cam_plate: np.ndarray
    t_cam_plate_m: np.ndarray  # (K, 3)
    chi2: float
    cov_w: np.ndarray
    cov_t: np.ndarray
    cov_wt: np.ndarray
    log_volume: float  # log det of the whole covariance

    def log_evidence(self, temper: float) -> float:
        """Laplace's log evidence, its chi-square tempered by the best pose's misfit."""
        return -0.5 * self.chi2 / temper + 0.5 * self.log_volume


@dataclass(frozen=True)
class PlateFit:
    """Every pose the views allow, best first, and their weights; the located point of view k as
    the mixture's mean and covariance (m, m^2, camera frame). ``dof`` counts the corners'
    coordinates less the fitted parameters; ``misfit`` is the best pose's chi-square per degree of
    freedom (at least 1), by which its covariance is already widened."""

    poses: tuple[PlatePose, ...]
    weights: np.ndarray
    dof: int
    misfit: float

    @property
    def best(self) -> PlatePose:
        return self.poses[0]

    def point(self, view: int = -1, offset_cov_m2: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(mean (3,), covariance (3, 3)) of view ``view``'s located point; ``offset_cov_m2`` the
        located point's own offset error in the plate frame (a pivot's), turned with each pose."""
        means = np.array([p.t_cam_plate_m[view] for p in self.poses])
        mean = self.weights @ means
        cov = np.zeros((3, 3))
        for w, pose, m in zip(self.weights, self.poses, means, strict=True):
            c = pose.cov_t[view] * self.misfit
            if offset_cov_m2 is not None:
                c = c + pose.R_cam_plate @ offset_cov_m2 @ pose.R_cam_plate.T
            cov += w * (c + np.outer(m - mean, m - mean))
        return mean, cov

    @property
    def reprojection_rms_sigmas(self) -> float:
        """The best pose's residual RMS in its corners' own standard errors."""
        return math.sqrt(self.best.chi2 / max(self.dof, 1))


def fit_views(
    views: Sequence[PlateView],
    shared: Shared = "rotation",
    starts: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> PlateFit | None:
    """The poses of one plate seen in ``views``, its rotation shared by all (``shared="pose"``: its
    translation too), from ``starts`` (default: every view's own); None when no start converges in
    front of the camera."""
    if not views:
        return None
    starts = starts if starts is not None else [(R, t) for view in views for R, t in view.starts]
    found: list[PlatePose] = []
    for R0, t0 in starts:
        pose = _gauss_newton(views, R0, t0, shared)
        if pose is None or any(_same(pose, other) for other in found):
            continue
        found.append(pose)
    if not found:
        return None
    found.sort(key=lambda p: p.chi2)
    coordinates = 2 * sum(len(v.obj_m) for v in views)
    parameters = 3 + 3 * (1 if shared == "pose" else len(views))
    dof = coordinates - parameters
    misfit = max(1.0, found[0].chi2 / dof) if dof > 0 else 1.0
    logs = np.array([p.log_evidence(misfit) for p in found])
    logs -= logs.max()
    keep = logs >= _MIN_LOG_WEIGHT
    poses = tuple(p for p, k in zip(found, keep, strict=True) if k)
    weights = np.exp(logs[keep])
    return PlateFit(poses, weights / weights.sum(), dof, misfit)


def _same(a: PlatePose, b: PlatePose) -> bool:
    turn = np.linalg.norm(cv2.Rodrigues(a.R_cam_plate @ b.R_cam_plate.T)[0])
    return bool(turn < _SAME_ROTATION_RAD and np.abs(a.t_cam_plate_m - b.t_cam_plate_m).max() < _SAME_POINT_M)


def _projection(view: PlateView, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(weighted residuals (N, 2), their derivative by the rotation increment (N, 2, 3) and by the
    translation (N, 2, 3)) at pose (R, t)."""
    q = view.obj_m @ R.T  # the corners turned, before the translation
    p = q + t
    z = p[:, 2]
    u = p[:, :2] / z[:, None]
    w = 1.0 / view.sigma_n
    r = (u - view.img_n) * w[:, None]
    # d(x/z, y/z)/dp, weighted
    dp = np.zeros((len(p), 2, 3))
    dp[:, 0, 0] = dp[:, 1, 1] = w / z
    dp[:, 0, 2] = -w * p[:, 0] / z**2
    dp[:, 1, 2] = -w * p[:, 1] / z**2
    # dp/dw = -[q]x for R <- exp([w]) R
    skew_q = np.zeros((len(q), 3, 3))
    skew_q[:, 0, 1], skew_q[:, 0, 2], skew_q[:, 1, 2] = -q[:, 2], q[:, 1], -q[:, 0]
    skew_q[:, 1, 0], skew_q[:, 2, 0], skew_q[:, 2, 1] = q[:, 2], -q[:, 1], q[:, 0]
    return r, -dp @ skew_q, dp


def _gauss_newton(
    views: Sequence[PlateView], R0: np.ndarray, t0: np.ndarray, shared: Shared
) -> PlatePose | None:
    """Gauss-Newton (with a Levenberg-Marquardt fallback) on the views' corners from rotation
    ``R0``, every view's point starting at ``t0`` shifted by where its corners say; the normal
    equations solved by eliminating each view's translation (Schur complement)."""
    K = len(views)
    R = np.asarray(R0, float).copy()
    t = np.array([_start_translation(v, R, t0) for v in views]) if shared == "rotation" else np.array([t0])
    if np.any(t[:, 2] <= 0):
        return None
    damping = 0.0
    chi2 = _chi2(views, R, t, shared)
    for _ in range(_MAX_STEPS):
        H_ww, g_w, H_wt, H_tt, g_t = _normal_equations(views, R, t, shared)
        step_w, step_t = _solve(H_ww, g_w, H_wt, H_tt, g_t, damping)
        if step_w is None:
            return None
        R_new = cv2.Rodrigues(step_w)[0] @ R
        t_new = t + step_t
        if np.any(t_new[:, 2] <= 0):
            damping = max(1e-3, 10 * damping)
            continue
        chi2_new = _chi2(views, R_new, t_new, shared)
        if chi2_new > chi2 * (1 + 1e-12):
            damping = max(1e-3, 10 * damping)
            if damping > 1e6:
                break
            continue
        R, t, chi2 = R_new, t_new, chi2_new
        damping *= 0.1 if damping > 1e-3 else 0.0
        if max(np.abs(step_w).max(), np.abs(step_t).max()) < _STEP_TOLERANCE:
            break
    H_ww, g_w, H_wt, H_tt, g_t = _normal_equations(views, R, t, shared)
    cov_w = _rotation_covariance(H_ww, H_wt, H_tt)
    if cov_w is None:
        return None
    log_volume = float(np.linalg.slogdet(cov_w)[1] - sum(np.linalg.slogdet(h)[1] for h in H_tt))
    if shared == "rotation" and K > 1:
        cov_w = _shared_floor_rotation_covariance(views, R, t)
        if cov_w is None:
            return None
    cov_t, cov_wt = _translation_covariance(cov_w, H_wt, H_tt)
    if shared == "pose":  # one translation for all views: view k's point is that one
        cov_t, cov_wt, t = np.repeat(cov_t, K, 0), np.repeat(cov_wt, K, 0), np.repeat(t, K, 0)
    return PlatePose(R, t, chi2, cov_w, cov_t, cov_wt, log_volume)


def _start_translation(view: PlateView, R: np.ndarray, t0: np.ndarray) -> np.ndarray:
    """The translation that puts the view's corners' centroid on its image centroid at the depth of
    ``t0``: where this view's point is when the plate is turned by ``R``."""
    centroid_obj = R @ view.obj_m.mean(axis=0)
    depth = t0[2] + centroid_obj[2]
    ray = np.append(view.img_n.mean(axis=0), 1.0)
    return ray * depth - centroid_obj


def _chi2(views: Sequence[PlateView], R: np.ndarray, t: np.ndarray, shared: Shared) -> float:
    total = 0.0
    for k, view in enumerate(views):
        p = view.obj_m @ R.T + t[0 if shared == "pose" else k]
        if np.any(p[:, 2] <= 0):
            return math.inf
        total += float(np.sum(((p[:, :2] / p[:, 2:3] - view.img_n) / view.sigma_n[:, None]) ** 2))
    return total


def _normal_equations(views: Sequence[PlateView], R: np.ndarray, t: np.ndarray, shared: Shared):
    """H_ww (3, 3), g_w (3,), and per translation block H_wt (T, 3, 3), H_tt (T, 3, 3), g_t (T, 3)."""
    T = len(t)
    H_ww, g_w = np.zeros((3, 3)), np.zeros(3)
    H_wt, H_tt, g_t = np.zeros((T, 3, 3)), np.zeros((T, 3, 3)), np.zeros((T, 3))
    for k, view in enumerate(views):
        b = 0 if shared == "pose" else k
        r, J_w, J_t = _projection(view, R, t[b])
        J_w, J_t, r = J_w.reshape(-1, 3), J_t.reshape(-1, 3), r.reshape(-1)
        H_ww += J_w.T @ J_w
        g_w += J_w.T @ r
        H_wt[b] += J_w.T @ J_t
        H_tt[b] += J_t.T @ J_t
        g_t[b] += J_t.T @ r
    return H_ww, g_w, H_wt, H_tt, g_t


def _solve(H_ww, g_w, H_wt, H_tt, g_t, damping: float):
    """The (damped) Gauss-Newton step, each translation eliminated by its 3x3 block."""
    try:
        D_tt = H_tt + damping * np.einsum("kii->ki", H_tt)[:, :, None] * np.eye(3)
        inv_tt = np.linalg.inv(D_tt)
        S = H_ww + damping * np.diag(np.diag(H_ww)) - np.einsum("kij,kjl,kml->im", H_wt, inv_tt, H_wt)
        rhs = g_w - np.einsum("kij,kjl,kl->i", H_wt, inv_tt, g_t)
        step_w = -np.linalg.solve(S, rhs)
    except np.linalg.LinAlgError:
        return None, None
    step_t = -np.einsum("kij,kj->ki", inv_tt, g_t + np.einsum("kji,j->ki", H_wt, step_w))
    return step_w, step_t


def _rotation_covariance(H_ww, H_wt, H_tt) -> np.ndarray | None:
    """The rotation's block of the inverse normal matrix (each translation eliminated)."""
    try:
        inv_tt = np.linalg.inv(H_tt)
        return np.linalg.inv(H_ww - np.einsum("kij,kjl,kml->im", H_wt, inv_tt, H_wt))
    except np.linalg.LinAlgError:
        return None


def _translation_covariance(cov_w, H_wt, H_tt) -> tuple[np.ndarray, np.ndarray]:
    """Each translation's covariance and its cross terms with the rotation, given the rotation's:
    what its own corners leave, plus the rotation's error carried through its lever."""
    inv_tt = np.linalg.inv(H_tt)
    A = np.einsum("kij,kjl->kil", H_wt, inv_tt)  # H_wt H_tt^-1
    cov_wt = -np.einsum("ij,kjl->kil", cov_w, A)  # cov(w, t_k)
    cov_t = inv_tt + np.einsum("kji,jl,klm->kim", A, cov_w, A)
    return cov_t, cov_wt


def _shared_floor_rotation_covariance(views: Sequence[PlateView], R: np.ndarray, t: np.ndarray):
    """The shared rotation's covariance when the views' floors are one error, not K: their noise
    averages over the views (its information adds), but the floor (the print's geometry, the
    light's shading of an edge, a lens error near the same place) tilts every view of a plate
    turned the same way alike, so the rotation knows no better than one view's floor allows (the
    views' floor information averaged, not added). Without it a track of a plate nearly facing the
    camera under a side light grew sure of a tilt that every view had wrong (benchmarks/
    bench_sightings.py, BENCHMARKS.md)."""
    noise_only = [replace(v, sigma_n=np.sqrt(np.maximum(v.sigma_n**2 - v.floor_n**2, 1e-30))) for v in views]
    H_ww, _, H_wt, H_tt, _ = _normal_equations(noise_only, R, t, "rotation")
    cov_noise = _rotation_covariance(H_ww, H_wt, H_tt)
    floored = [k for k, v in enumerate(views) if np.all(v.floor_n > 0)]
    if cov_noise is None or not floored:
        return cov_noise
    informations = []
    for k in floored:
        floor_only = replace(views[k], sigma_n=views[k].floor_n)
        H_ww, _, H_wt, H_tt, _ = _normal_equations([floor_only], R, t[k : k + 1], "rotation")
        informations.append(H_ww - H_wt[0] @ np.linalg.solve(H_tt[0], H_wt[0].T))
    try:
        return cov_noise + np.linalg.inv(np.mean(informations, axis=0))
    except np.linalg.LinAlgError:
        return None
