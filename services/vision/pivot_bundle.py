"""The tip offset on every tool marker at once, fitted to the pivot poses' corners (a bundle
adjustment of the pivot calibration).

One marker's pose per view is the weak link of :func:`services.vision.pivot.calibrate_pivot`:
a 30 px marker's tilt is uncertain by a degree or so, and that lever turns into millimetres at
the tip (measured on the rendered cell: 0.3 and 1.3 mm off for its two tool markers from 10
poses). The tool's markers are on one flat plate (parallel, as :mod:`services.vision.plate`
assumes), so with the tip fixed at the pivot point every corner of every marker in every view
is a function of few unknowns:

- the tip in the reference marker's frame ``x`` and the pivot point in the camera ``p``;
- each other marker's centre in the reference marker's frame ``c_k``;
- each view's plate rotation ``R_i`` (the translation follows: the tip is at ``p``).

A corner ``q`` of marker k in view i is then at ``R_i (c_k + q) + p - R_i x`` in the camera;
least squares on all corners' reprojection (undistorted normalised coordinates) fits them, from
the linear per-marker fit's start. Each marker's own tip offset is ``x - c_k``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from services.vision.markers import object_corners_m
from services.vision.pivot import PivotError, calibrate_pivot
from services.vision.setup import MarkerSpec
from services.yaml_errors import yaml_problem


@dataclass(frozen=True)
class PivotView:
    """One pivot pose as seen: each visible tool marker's corners (4, 2), undistorted normalised
    coordinates (averaged over the pose's frames), and its pose (R_cam_marker, t_cam_marker_m)."""

    corners_n: dict[int, np.ndarray]
    poses: dict[int, tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class BundlePivotFit:
    """``tip_offsets_marker_m``: the tip in each tool marker's frame (by id), with its standard
    error per axis ``tip_offset_sigma_mm``; ``pivot_cam_m`` the fixed point; the corners'
    reprojection RMS in pixels and the views used."""

    tip_offsets_marker_m: dict[int, np.ndarray]
    tip_offset_sigma_mm: dict[int, np.ndarray]
    pivot_cam_m: np.ndarray
    reprojection_rms_px: float
    views: int
    reference_id: int


def fit_pivot_bundle(
    views: Sequence[PivotView], tool: Sequence[MarkerSpec], focal_px: float
) -> BundlePivotFit:
    """The tip offsets of all ``tool`` markers from the pivot ``views`` (module docstring).
    Raises PivotError when the reference marker (the one seen in most views) was seen in fewer
    than four, or another marker never beside it."""
    counts = {m.id: sum(m.id in v.corners_n for v in views) for m in tool}
    reference = max(tool, key=lambda m: counts[m.id])
    used = [v for v in views if reference.id in v.poses]
    R0 = np.array([v.poses[reference.id][0] for v in used])
    t0 = np.array([v.poses[reference.id][1] for v in used])
    linear = calibrate_pivot(R0, t0)  # raises for too few or too alike poses
    others = [m for m in tool if m.id != reference.id]
    centres0 = []
    for m in others:
        both = [v for v in used if m.id in v.poses]
        if not both:
            raise PivotError(
                f"tool marker {m.id} was never seen beside marker {reference.id} in the pivot views: "
                "their layout on the plate cannot be found"
            )
        # marker k's centre in the reference marker's frame, each view's estimate averaged
        centres0.append(
            np.mean(
                [v.poses[reference.id][0].T @ (v.poses[m.id][1] - v.poses[reference.id][1]) for v in both],
                axis=0,
            )
        )
    corners = {m.id: object_corners_m(m.side_m) for m in tool}

    def unpack(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], np.ndarray]:
        x, p = theta[:3], theta[3:6]
        centres = [theta[6 + 3 * k : 9 + 3 * k] for k in range(len(others))]
        rotations = Rotation.from_rotvec(theta[6 + 3 * len(others) :].reshape(-1, 3)).as_matrix()
        return x, p, centres, rotations

    def residuals(theta: np.ndarray) -> np.ndarray:
        x, p, centres, rotations = unpack(theta)
        out = []
        for view, R in zip(used, rotations, strict=True):
            for m, c in [(reference, np.zeros(3)), *zip(others, centres, strict=True)]:
                seen = view.corners_n.get(m.id)
                if seen is None:
                    continue
                q = (R @ (c + corners[m.id]).T).T + (p - R @ x)
                out.append((q[:, :2] / q[:, 2:3] - seen).ravel())
        return np.concatenate(out)

    theta0 = np.concatenate(
        [
            linear.tip_offset_marker_m,
            linear.pivot_cam_m,
            *centres0,
            Rotation.from_matrix(R0).as_rotvec().ravel(),
        ]
    )
    solution = least_squares(residuals, theta0, method="lm", x_scale="jac")
    x, p, centres, _ = unpack(solution.x)
    r = solution.fun
    dof = max(len(r) - len(solution.x), 1)
    variance = float(r @ r) / dof
    J = solution.jac
    covariance = variance * np.linalg.pinv(J.T @ J)
    offsets = {reference.id: x}
    sigmas = {reference.id: 1e3 * np.sqrt(np.diag(covariance)[:3])}
    for k, (m, c) in enumerate(zip(others, centres, strict=True)):
        offsets[m.id] = x - c
        # x - c_k: its covariance from the blocks of x, c_k and their cross terms
        i = 6 + 3 * k
        block = (
            covariance[:3, :3]
            + covariance[i : i + 3, i : i + 3]
            - covariance[:3, i : i + 3]
            - covariance[i : i + 3, :3]
        )
        sigmas[m.id] = 1e3 * np.sqrt(np.clip(np.diag(block), 0.0, None))
    return BundlePivotFit(
        tip_offsets_marker_m=offsets,
        tip_offset_sigma_mm=sigmas,
        pivot_cam_m=p,
        reprojection_rms_px=float(np.sqrt(np.mean(r**2)) * focal_px),
        views=len(used),
        reference_id=reference.id,
    )


# -- the file ``--tip-offset`` reads ---------------------------------------------------------------


def save_tip_offsets(path: str | Path, fit: BundlePivotFit) -> None:
    """Write each tool marker's tip offset (by marker id) with what vouches for it: its standard
    error, and the fit's reprojection RMS and views (YAML)."""
    document = {
        "tool_markers": {
            int(marker_id): {
                "tip_offset_marker_m": [float(v) for v in offset],
                "tip_offset_sigma_mm": [float(v) for v in fit.tip_offset_sigma_mm[marker_id]],
            }
            for marker_id, offset in fit.tip_offsets_marker_m.items()
        },
        "reprojection_rms_px": fit.reprojection_rms_px,
        "views": fit.views,
    }
    Path(path).write_text(yaml.safe_dump(document, sort_keys=False))


@dataclass(frozen=True)
class TipOffsets:
    """What a ``--tip-offset`` file holds, by tool marker id: the tip in that marker's frame (3,),
    m, and its standard error per axis (3,), m (zeros when the file gives none)."""

    offsets_marker_m: dict[int, np.ndarray]
    sigmas_marker_m: dict[int, np.ndarray]


def load_tip_offsets(path: str | Path) -> TipOffsets:
    """The tip offsets of a file :func:`save_tip_offsets` wrote. Raises PivotError naming the file
    and what is wrong with it."""
    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise PivotError(f"cannot read tip offset file {path}: {exc.strerror or exc}") from exc
    except yaml.YAMLError as exc:
        raise PivotError(f"tip offset file {path} is not YAML: {yaml_problem(exc)}") from exc
    markers = document.get("tool_markers") if isinstance(document, dict) else None
    if not isinstance(markers, dict) or not markers:
        raise PivotError(
            f"tip offset file {path} has no tool_markers (per tool marker id, tip_offset_marker_m: "
            "the needle tip in that marker's frame, [x, y, z] metres)"
        )
    offsets, sigmas = {}, {}
    for key, entry in markers.items():
        marker_id = int(key) if isinstance(key, str) and key.isascii() and key.isdigit() else key  # "4"
        if isinstance(marker_id, bool) or not isinstance(marker_id, int) or marker_id < 0:
            raise PivotError(
                f"tip offset file {path}: the keys of tool_markers are marker ids (integers >= 0), "
                f"got {marker_id!r}"
            )
        entry = entry if isinstance(entry, dict) else {}
        offsets[marker_id] = _vector(path, marker_id, entry, "tip_offset_marker_m", "metres")
        sigma_mm = _vector(path, marker_id, entry, "tip_offset_sigma_mm", "mm", default=(0.0, 0.0, 0.0))
        if np.any(sigma_mm < 0):
            raise PivotError(f"tip offset file {path}: marker {marker_id}: tip_offset_sigma_mm must be >= 0")
        sigmas[marker_id] = sigma_mm / 1000.0
    return TipOffsets(offsets, sigmas)


def _vector(
    path: Path, marker_id: object, entry: dict, key: str, unit: str, default: tuple | None = None
) -> np.ndarray:
    """``entry[key]`` as 3 finite numbers (``default`` when the file gives none)."""
    value = entry.get(key, default)
    try:
        vector = np.asarray(value, float)
    except (TypeError, ValueError) as exc:
        raise PivotError(
            f"tip offset file {path}: marker {marker_id}: {key} must be 3 numbers ({exc})"
        ) from exc
    if vector.shape != (3,) or not np.all(np.isfinite(vector)):
        raise PivotError(
            f"tip offset file {path}: marker {marker_id}: {key} must be 3 finite numbers "
            f"[x, y, z] in {unit}, got {value!r}"
        )
    return vector
