"""Covariances of seen points, as /act and /calibrations take them.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import Field, StrictFloat

# No variance beyond (50 mm)^2, camera_noise_mm's bound; no entry of a covariance exceeds its
# largest eigenvalue, so entries beyond it are refused before the eigenvalues are computed.
MAX_VARIANCE_MM2 = 50.0**2
# The schema states that bound on each entry; covariance_problem enforces it with its own message
# (what a covariance's unit is), which pydantic's "less than or equal to 2500" would replace.
_Entry = Annotated[
    StrictFloat, Field(json_schema_extra={"minimum": -MAX_VARIANCE_MM2, "maximum": MAX_VARIANCE_MM2})
]
Cov3 = tuple[tuple[_Entry, _Entry, _Entry], tuple[_Entry, _Entry, _Entry], tuple[_Entry, _Entry, _Entry]]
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
    """Why ``cov`` is not a covariance of one seen point this API takes, or None. Plain Python on
    nine numbers: a calibration body checks 10,000 of them, and numpy's per-call cost would be
    most of the request."""
    C = [[float(x) for x in row] for row in cov]
    largest_mm2 = max(abs(x) for row in C for x in row)
    if largest_mm2 > MAX_VARIANCE_MM2:
        return (
            f"an entry of {largest_mm2:.4g} mm^2 is beyond the largest variance allowed, (50 mm)^2 = "
            f"{MAX_VARIANCE_MM2:g} mm^2 (no entry of a covariance exceeds its largest eigenvalue): "
            "a covariance is in mm^2, e.g. 0.49 on the diagonal for 0.7 mm of noise"
        )
    rounding_mm2 = _COVARIANCE_ROUNDING * max(1.0, largest_mm2)
    asymmetry, i, j = max((abs(C[i][j] - C[j][i]), i, j) for i in range(3) for j in range(3) if i != j)
    if asymmetry > rounding_mm2:
        i, j = min(i, j), max(i, j)
        return (
            f"not symmetric: entries [{i}][{j}] and [{j}][{i}] differ by {asymmetry:.3g} mm^2 "
            f"(at most {rounding_mm2:.3g} mm^2 of rounding is allowed)"
        )
    smallest_mm2, _, largest_eigenvalue_mm2 = symmetric_eigenvalues(C)
    if smallest_mm2 < -rounding_mm2:
        return (
            f"not positive semi-definite: its smallest eigenvalue is {smallest_mm2:.4g} mm^2, and "
            f"a covariance's eigenvalues are variances, >= 0 (down to -{rounding_mm2:.3g} for rounding)"
        )
    if largest_eigenvalue_mm2 > MAX_VARIANCE_MM2:
        return (
            f"its largest eigenvalue is {largest_eigenvalue_mm2:.4g} mm^2 "
            f"({math.sqrt(largest_eigenvalue_mm2):.3g} mm of noise): at most (50 mm)^2 = "
            f"{MAX_VARIANCE_MM2:g} mm^2 is allowed"
        )
    return None


def symmetric_eigenvalues(C: list[list[float]]) -> tuple[float, float, float]:
    """The eigenvalues, ascending, of the symmetric part of a 3x3 matrix, in closed form (the
    trigonometric solution of its characteristic cubic): to ~1e-12 of its largest entry, far
    inside the rounding a covariance is allowed."""
    a, b, c = C[0][0], C[1][1], C[2][2]
    d, e, f = (C[0][1] + C[1][0]) / 2, (C[0][2] + C[2][0]) / 2, (C[1][2] + C[2][1]) / 2
    off = d * d + e * e + f * f
    if off == 0.0:
        low, mid, high = sorted((a, b, c))
        return low, mid, high
    q = (a + b + c) / 3
    p = math.sqrt(((a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2 * off) / 6)
    # det((C - q I) / p) / 2, in [-1, 1] up to rounding
    A, B, K = (a - q) / p, (b - q) / p, (c - q) / p
    D, E, F = d / p, e / p, f / p
    r = (A * (B * K - F * F) - D * (D * K - F * E) + E * (D * F - B * E)) / 2
    phi = math.acos(min(1.0, max(-1.0, r))) / 3
    high = q + 2 * p * math.cos(phi)
    low = q + 2 * p * math.cos(phi + 2 * math.pi / 3)
    return low, 3 * q - high - low, high


def valid_covariance(cov: Cov3 | None) -> Cov3 | None:
    problem = None if cov is None else covariance_problem(cov)
    if problem:
        raise ValueError(problem)
    return cov
