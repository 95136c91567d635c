"""The done rule's geometry: how far a seen error may be from the target, for its noise, and still
be within the tolerance by the truth with probability DONE_CONFIDENCE (the derivation is
services/serving/closed_loop.py's docstring).

Units in the names: ``_m`` metres, ``_mm`` millimetres, ``_mm2`` covariances in mm^2.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import norm

# One check of a tip truly at the tolerance says done with probability 1 - DONE_CONFIDENCE at most.
DONE_CONFIDENCE = 0.99
DONE_Z = float(norm.ppf(DONE_CONFIDENCE))
# Eigenvalues of S this close to the largest count as equal to it (the isotropic case is exact).
_SAME_EIGENVALUE = 1e-9
# Newton on the secular equation converges in at most 8 steps from its lower bound (measured on
# random covariances over 8 orders of magnitude); it stops when a step changes nothing.
_MAX_NEWTON_STEPS = 50


def done_threshold_m(tolerance_m: float, camera_noise_mm: float) -> float:
    """The seen distance at or below which the tip is within ``tolerance_m`` by the truth with
    probability ``DONE_CONFIDENCE``, for ``camera_noise_mm`` on each axis of both points: the
    same in every direction (with covariances see :func:`farthest_seen_distance_mm`)."""
    return tolerance_m - DONE_Z * math.sqrt(2.0) * camera_noise_mm / 1000.0


def farthest_seen_distance_mm(e_mm: np.ndarray, S_mm2: np.ndarray, z: float = DONE_Z) -> np.ndarray:
    """``max |e + v|`` over the ellipsoid ``v^T S^-1 v <= z^2``, for each row of ``e_mm`` (N, 3), or
    for one error (3,) as a 0-d array (done when it is within the tolerance).

    In the eigenbasis of ``z^2 S`` (eigenvalues ``l_k``, the error's components ``c_k``), the
    farthest point is ``x_k = c_k mu / (mu - l_k)`` with ``mu = l_top + s`` and ``s > 0`` the root of
    ``w2(s) = sum_k l_k c_k^2 / (s + l_top - l_k)^2 = 1`` (the trust-region secular equation). Newton
    on ``1 / sqrt(w2) - 1``, concave and increasing in ``s``, climbs to the root monotonically from
    the lower bound ``sqrt(c_top^2 l_top)``. When the error has no component along the noisiest axes
    and ``w2(0) <= 1`` (the "hard case", e.g. e = 0) there is no root: the farthest point is then
    ``x_k = c_k l_top / (l_top - l_k)`` off those axes plus ``sqrt(l_top (1 - w2(0)))`` along them."""
    e = np.asarray(e_mm, float)
    lam, Q = np.linalg.eigh(np.asarray(S_mm2, float) * z * z)
    lam = np.clip(lam, 0.0, None)  # rounding of a PSD matrix: its variances are >= 0
    top = lam[-1]
    if top <= 0:
        return np.linalg.norm(e, axis=-1)
    c = np.atleast_2d(e) @ Q
    at_top = lam >= top * (1.0 - _SAME_EIGENVALUE)
    gap = np.where(at_top, 0.0, top - lam)
    a2 = lam * c**2
    w2_at_0 = np.sum(np.divide(a2, gap**2, out=np.zeros_like(a2), where=~at_top), axis=1)
    c_top2 = np.sum(np.where(at_top, c**2, 0.0), axis=1)
    hard = (c_top2 == 0) & (w2_at_0 <= 1.0)
    s = np.where(hard, 0.0, np.sqrt(c_top2 * top))
    for _ in range(_MAX_NEWTON_STEPS):
        d = s[:, None] + gap
        live = ~hard[:, None] & (a2 > 0)  # d > 0 wherever a2 > 0 off the hard case
        w2 = np.sum(np.divide(a2, d**2, out=np.zeros_like(a2), where=live), axis=1)
        dw2_ds = -2.0 * np.sum(np.divide(a2, d**3, out=np.zeros_like(a2), where=live), axis=1)
        # phi = w2^-1/2 - 1, phi' = -dw2_ds / (2 w2^3/2): the step -phi / phi'.
        step = np.divide(2.0 * w2 * (1.0 - np.sqrt(w2)), dw2_ds, out=np.zeros_like(s), where=w2 > 0)
        s = s + step
        if np.all(np.abs(step) <= 1e-15 * s):
            break
    mu = top + s
    d = s[:, None] + gap
    x = np.divide(c * mu[:, None], d, out=np.zeros_like(c), where=d > 0)
    x_hard = np.divide(c * top, gap, out=np.zeros_like(c), where=~at_top)
    x2 = np.where(hard, np.sum(x_hard**2, axis=1) + top * (1.0 - w2_at_0), np.sum(x**2, axis=1))
    out = np.sqrt(x2)
    return out if e.ndim > 1 else out[0]
