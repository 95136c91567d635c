"""Square fiducial markers (ArUco or AprilTag) in an image: which are there, their corners to a
few hundredths of a pixel, and their pose in the camera frame with its covariance.

Why the corners are refined here and not by OpenCV. A marker's pose at 1.7 m hangs on its
apparent size: 0.1 px on a 40 px marker is 0.25 % of it, 4 mm of depth. OpenCV's refinements
are biased on a marker's outer corners (each an L-junction, not the X-junction of a chessboard
that ``cornerSubPix`` is made for): on MuJoCo-rendered markers at 1.5-1.9 m they put the corners
inside the true square by 0.17 px (``CORNER_REFINE_SUBPIX``; 0.12 px for a 15 cm marker), 0.70 px
(``CORNER_REFINE_CONTOUR``, which fits lines to the dark pixels' contour, half a pixel inside the
edge), 0.58 px (no refinement), while ``CORNER_REFINE_APRILTAG`` is unbiased in size but shifts
the whole marker by +0.43 px (its pixel-centre convention). So OpenCV only finds and decodes the
markers here; each of the four edges is then located along its normal at one point a pixel (the
centroid of the intensity gradient, which a symmetric blur, the lens's or the renderer's, does not
move), a straight line is fitted to each edge in undistorted coordinates (a straight edge is
straight there, whatever the lens), and the corners are the lines' intersections: 0.003 px
outward on average on the same renders, median |error| 0.005 px (``benchmarks/bench_vision.py``).
The centroid's window is recentred on the edge it finds: a window fixed on the detector's guess
cut an axis-aligned edge's gradient unevenly and moved it 0.15-0.3 px.

Frames: the marker frame is OpenCV's (origin at the centre of the black square, x to the right of
the marker image, y up, z out of its face); ``R_cam_marker``, ``t_cam_marker_m`` map marker
points into the camera frame (OpenCV optical axes: x right, y down, z forward), metres.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from services.vision.intrinsics import Intrinsics

# Every dictionary OpenCV knows, by its constant's name in capitals (ArUco, and AprilTag as
# DICT_APRILTAG_*; OpenCV spells those both ways, DICT_APRILTAG_36h11 too, and so may a file).
DICTIONARIES: dict[str, int] = {
    name.upper(): getattr(cv2.aruco, name) for name in dir(cv2.aruco) if name.startswith("DICT_")
}
# Edge samples: one per pixel of side, this share of each side's ends left out (the corners are
# rounded by the blur, and a neighbouring edge's gradient leaks in there).
_EDGE_TRIM = 0.12
_MIN_EDGE_SAMPLES = 8
# The intensity profile across an edge: +-this many px about the current line, at this step.
_PROFILE_HALF_PX = 3.5
_PROFILE_STEP_PX = 0.2
# The gradient's centroid is taken in a window of +-this many px about itself (found by moving the
# window to the centroid it gives, from the gradient's peak): wide enough for a blurred edge's whole
# response, which a window about the peak sample cuts unevenly (an edge along the pixel grid, whose
# interpolated gradient is flat across each pixel, moved by 0.1-0.3 px with 0.5-1 px of blur), and
# narrow enough to leave out the next edge of the same sign (a cell away).
_CENTROID_HALF_PX = 2.5
_CENTROID_ITERATIONS = 4
# The black border's samples this far inside an edge (px), and the grey level at or below which a
# sample counts as clipped: the sensor's noise cut at black, which no longer averages to the black.
_DARK_SIDE_PX = 1.5
_BLACK_CLIP_LEVEL = 0.5
# Neighbouring edge samples' errors correlate at most this much in the noise estimate (at 0.9,
# n samples count as n / 19): beyond it the residuals are a bent edge's, not noise.
_MAX_SAMPLE_CORRELATION = 0.9
# An edge sample whose gradient peak is below this share of its edge's median is no edge of the
# marker's (something covers the white margin there) and is dropped.
_MIN_EDGE_CONTRAST = 0.6
# A marker is left out when one edge's step from white to black is below this share of its four
# edges' median: something lies over that edge's white margin (another plate, an arm link, a
# shadow), and the straight edge found there is the cover's, up to a pixel from the marker's (a
# target marker half under the tool's plate put the target 30 mm off, its covariance blind to it).
_MIN_SIDE_CONTRAST = 0.6
# Edge samples farther than this many robust sigmas from the line (an occluder, a glint) are dropped.
_OUTLIER_SIGMAS = 4.0
# A marker is left out (as if not seen) when its edges are not straight lines or its corners not a
# square in perspective: a marker partly hidden (by the arm, the other plate), smeared or glared.
# Whole markers on the rendered cell: edge RMS 0.03 px, reprojection under 0.05 px; one whose
# border the arm cut had 0.30 px and 1.9 px, and its plate put the target 19 mm off in depth.
MAX_EDGE_RMS_PX = 0.25
MAX_REPROJECTION_PX = 0.25
MAX_REPROJECTION_SIGMAS = 5.0


class MarkerError(ValueError):
    """A marker setup that cannot work (unknown dictionary, a duplicate id, a bad size)."""


def dictionary(name: str) -> cv2.aruco.Dictionary:
    if name.upper() not in DICTIONARIES:
        aruco = sorted(n for n in DICTIONARIES if not n.startswith("DICT_APRILTAG"))
        april = sorted(n for n in DICTIONARIES if n.startswith("DICT_APRILTAG"))
        raise MarkerError(
            f"unknown marker dictionary {name!r}; OpenCV has ArUco {', '.join(aruco)} and AprilTag "
            f"{', '.join(april)}"
        )
    return cv2.aruco.getPredefinedDictionary(DICTIONARIES[name.upper()])


@dataclass(frozen=True)
class MarkerObservation:
    """One marker seen in one image.

    ``corners_px`` (4, 2): top-left, top-right, bottom-right, bottom-left of the black square as
    the marker image has them, in the (distorted) image, pixels; ``corners_n`` the same in
    undistorted normalised coordinates. ``edge_rms_px``: how far the edge samples lie from their
    fitted lines, and ``corner_sigma_px`` the standard error of a corner that implies.
    ``pose_cov`` (6, 6): covariance of (rotation vector, rad; translation, m) from
    ``corner_sigma_px``, first order. ``candidates``: both poses of the planar ambiguity
    (``(R_cam_marker, t_cam_marker_m)``, the better first), for a fit of several markers to choose
    from (:mod:`services.vision.plate`). ``clipped_share``: the share of the black border's
    samples at black (0): an image too dark for its noise, whose clipped noise biases every edge
    towards the white (a sighting widens such a marker's floor)."""

    marker_id: int
    corners_px: np.ndarray
    corners_n: np.ndarray
    R_cam_marker: np.ndarray
    t_cam_marker_m: np.ndarray
    reprojection_rms_px: float
    edge_rms_px: float
    corner_sigma_px: float
    corner_sigma_n: float
    pose_cov: np.ndarray
    candidates: tuple[tuple[np.ndarray, np.ndarray], ...]
    clipped_share: float = 0.0

    def point_cam_m(self, offset_marker_m: np.ndarray) -> np.ndarray:
        """A point fixed in the marker frame (e.g. the needle tip), in the camera frame."""
        return self.R_cam_marker @ np.asarray(offset_marker_m, float) + self.t_cam_marker_m

    def point_cov_cam_m2(
        self, offset_marker_m: np.ndarray, corner_sigma_px: float | None = None
    ) -> np.ndarray:
        """Covariance (3, 3), m², of :meth:`point_cam_m` from the pose's: ``J pose_cov J^T`` with J
        the point's derivative by (rotation vector, translation), scaled to ``corner_sigma_px``
        when given (the pose covariance is proportional to the corners' variance)."""
        offset = np.asarray(offset_marker_m, float)
        rvec, _ = cv2.Rodrigues(self.R_cam_marker)
        J = np.zeros((3, 6))
        J[:, 3:] = np.eye(3)
        step = 1e-7
        for k in range(3):
            d = np.zeros(3)
            d[k] = step
            R_plus, _ = cv2.Rodrigues(rvec.ravel() + d)
            R_minus, _ = cv2.Rodrigues(rvec.ravel() - d)
            J[:, k] = (R_plus - R_minus) @ offset / (2 * step)
        cov = J @ self.pose_cov @ J.T
        if corner_sigma_px is not None:
            cov = (
                cov * (corner_sigma_px / self.corner_sigma_px) ** 2 if self.corner_sigma_px > 0 else cov * 0.0
            )
        return cov


def detect(
    image: np.ndarray,
    dictionary_name: str,
    intrinsics: Intrinsics,
    sides_m: Mapping[int, float],
) -> dict[int, MarkerObservation]:
    """The markers of ``sides_m`` (id -> side of the black square, m) seen in ``image`` (BGR or
    grey uint8), with refined corners and poses. Other ids are ignored; a marker whose edges or
    pose cannot be fitted, or whose fit says it is not whole (MAX_EDGE_RMS_PX,
    MAX_REPROJECTION_PX), is left out (as if not seen), never reported with a guessed pose."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if (gray.shape[1], gray.shape[0]) != intrinsics.size:
        raise ValueError(
            f"the image is {gray.shape[1]} x {gray.shape[0]} px but the intrinsics are for "
            f"{intrinsics.width} x {intrinsics.height}: calibrate at the resolution the camera streams"
        )
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # refined below, unbiased
    detector = cv2.aruco.ArucoDetector(dictionary(dictionary_name), params)
    corners, ids, _ = detector.detectMarkers(gray)
    found: dict[int, MarkerObservation] = {}
    if ids is None:
        return found
    profile_image = gray.astype(np.float32)
    for quad, marker_id in zip(corners, [int(i) for i in ids.ravel()], strict=True):
        if marker_id not in sides_m or marker_id in found:
            continue
        observation = _observe(
            profile_image, quad.reshape(4, 2).astype(float), marker_id, sides_m[marker_id], intrinsics
        )
        if observation is not None:
            found[marker_id] = observation
    return found


def _observe(
    gray: np.ndarray, corners_px: np.ndarray, marker_id: int, side_m: float, intrinsics: Intrinsics
) -> MarkerObservation | None:
    refined = refine_corners(gray, corners_px, intrinsics)
    if refined is None:
        return None
    corners_n, edge_rms_n, samples_per_edge, clipped_share = refined
    pose = _pose(corners_n, side_m)
    if pose is None:
        return None
    rvec, tvec, reprojection_rms_n, candidates = pose
    # A corner is the crossing of two lines fitted to n (independent) samples each: about
    # 2 sigma / sqrt(n) (the line's offset and its angle over the side's length), per line, in
    # quadrature.
    f = 0.5 * (intrinsics.fx + intrinsics.fy)
    corner_sigma_n = float(edge_rms_n * np.sqrt(8.0 / samples_per_edge))
    pose_cov = _pose_covariance(rvec, tvec, side_m, corner_sigma_n)
    if pose_cov is None:
        return None
    edge_rms_px, reprojection_rms_px, corner_sigma_px = (
        edge_rms_n * f,
        reprojection_rms_n * f,
        corner_sigma_n * f,
    )
    if edge_rms_px > MAX_EDGE_RMS_PX or reprojection_rms_px > max(
        MAX_REPROJECTION_PX, MAX_REPROJECTION_SIGMAS * corner_sigma_px
    ):
        return None
    R, _ = cv2.Rodrigues(rvec)
    corners_px_refined = intrinsics.project(np.column_stack([corners_n, np.ones(4)]))
    return MarkerObservation(
        marker_id=marker_id,
        corners_px=corners_px_refined,
        corners_n=corners_n,
        R_cam_marker=R,
        t_cam_marker_m=tvec.ravel(),
        reprojection_rms_px=float(reprojection_rms_px),
        edge_rms_px=float(edge_rms_px),
        corner_sigma_px=float(corner_sigma_px),
        corner_sigma_n=corner_sigma_n,
        pose_cov=pose_cov,
        candidates=candidates,
        clipped_share=clipped_share,
    )


def refine_corners(
    gray: np.ndarray, corners_px: np.ndarray, intrinsics: Intrinsics
) -> tuple[np.ndarray, float, float, float] | None:
    """Corners (4, 2) in undistorted normalised coordinates from the four edges' fitted lines
    (module docstring), with the edge samples' RMS distance from their lines (normalised units),
    the independent samples per edge they are worth and the share of the border clipped at black;
    None when an edge cannot be found (a marker cut by the image border or mostly occluded)."""
    side_px = float(np.mean(np.linalg.norm(corners_px - np.roll(corners_px, -1, axis=0), axis=1)))
    n = max(_MIN_EDGE_SAMPLES, int(side_px * (1 - 2 * _EDGE_TRIM)))
    quad_px = corners_px
    corners_n = np.zeros((4, 2))
    rms_n, independent, clipped = 0.0, 1.0, 0.0
    for _ in range(2):  # from OpenCV's corners, then from the first pass's lines
        found = _edge_lines(gray, quad_px, n, _PROFILE_HALF_PX, intrinsics)
        corners = None if found is None else _intersections(found[0])
        if found is None or corners is None:
            return None
        corners_n, rms_n, independent, clipped = corners, found[1], found[2], found[3]
        quad_px = intrinsics.project(np.column_stack([corners_n, np.ones(4)]))
    return corners_n, rms_n, max(n * independent, 2.0), clipped


def _edge_lines(
    gray: np.ndarray, quad_px: np.ndarray, n: int, half_px: float, intrinsics: Intrinsics
) -> tuple[list[tuple[np.ndarray, float]], float, float, float] | None:
    """One line (unit normal, offset) per edge in normalised coordinates, the samples' RMS from
    their lines, the share of the samples that count as independent (from their residuals'
    correlation with the next sample's: an AR(1) process's n (1 - rho) / (1 + rho)), and the
    share of the black border's samples clipped at black."""
    centre = quad_px.mean(axis=0)
    s = np.arange(-half_px, half_px + 1e-9, _PROFILE_STEP_PX)
    lines: list[tuple[np.ndarray, float]] = []
    square_sum, lag_sum, count = 0.0, 0.0, 0
    clipped, dark_count = 0, 0
    steps: list[float] = []  # each edge's step from the white margin to the black border
    for k in range(4):
        a, b = quad_px[k], quad_px[(k + 1) % 4]
        along = (b - a) / np.linalg.norm(b - a)
        normal = np.array([-along[1], along[0]])
        if np.dot(centre - a, normal) < 0:  # point the normal into the marker: light to dark
            normal = -normal
        t = np.linspace(_EDGE_TRIM, 1 - _EDGE_TRIM, n)
        base = a + (b - a) * t[:, None]
        x = (base[:, 0:1] + s[None] * normal[0]).astype(np.float32)
        y = (base[:, 1:2] + s[None] * normal[1]).astype(np.float32)
        inside = (x >= 0) & (y >= 0) & (x <= gray.shape[1] - 1) & (y <= gray.shape[0] - 1)
        profile = cv2.remap(gray, x, y, cv2.INTER_LINEAR)
        dark = profile[:, s >= _DARK_SIDE_PX]
        clipped += int(np.sum(dark <= _BLACK_CLIP_LEVEL))
        dark_count += dark.size
        steps.append(float(np.median(profile[:, s <= -_DARK_SIDE_PX].mean(axis=1) - dark.mean(axis=1))))
        gradient = -np.gradient(profile, _PROFILE_STEP_PX, axis=1)  # light outside, dark inside
        offsets = _gradient_centroids(gradient, s, inside.all(axis=1))
        ok = np.isfinite(offsets)
        if ok.sum() < _MIN_EDGE_SAMPLES:
            return None
        edge_px = base[ok] + offsets[ok, None] * normal
        line = _fit_line(intrinsics.normalised(edge_px))
        if line is None:
            return None
        (unit_normal, offset), residuals = line
        lines.append((unit_normal, offset))
        square_sum += float(np.sum(residuals**2))
        lag_sum += float(np.sum(residuals[1:] * residuals[:-1]))
        count += len(residuals)
    if min(steps) < _MIN_SIDE_CONTRAST * float(np.median(steps)):
        return None  # an edge whose white margin something covers: its line is the cover's edge
    # Neighbouring samples share pixels (each profile is interpolated from the image, and the
    # centroid window is pixels wide): their errors correlate, and n of them count as fewer.
    rho = min(max(lag_sum / square_sum, 0.0), _MAX_SAMPLE_CORRELATION) if square_sum > 0 else 0.0
    return lines, float(np.sqrt(square_sum / count)), (1.0 - rho) / (1.0 + rho), clipped / max(dark_count, 1)


def _gradient_centroids(gradient: np.ndarray, s: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """Per profile, the centroid of the positive gradient in a window of +-_CENTROID_HALF_PX about
    that centroid itself (the window's end samples weighted by how much of their step lies in it);
    NaN for a profile that leaves the image, shows no edge (a peak at the profile's end) or a weak
    one (below _MIN_EDGE_CONTRAST of the edge's median): where something dark covers the white
    margin, the black border has no edge of its own, and the gradient there is the occluder's."""
    peak = np.argmax(gradient, axis=1)
    height = gradient[np.arange(len(gradient)), peak]
    strong = height >= _MIN_EDGE_CONTRAST * np.median(height[usable]) if usable.any() else usable
    ok = usable & strong & (peak > 0) & (peak < len(s) - 1) & (height > 0)
    positive = np.clip(gradient[ok], 0.0, None)
    step = s[1] - s[0]
    centre = s[peak[ok]]
    for _ in range(_CENTROID_ITERATIONS):
        w = positive * np.clip((_CENTROID_HALF_PX - np.abs(s[None] - centre[:, None])) / step + 0.5, 0.0, 1.0)
        centre = (w @ s) / w.sum(axis=1)
    out = np.full(len(gradient), np.nan)
    out[ok] = centre
    return out


def _fit_line(points: np.ndarray) -> tuple[tuple[np.ndarray, float], np.ndarray] | None:
    """Total-least-squares line ``normal . p = offset`` through ``points``, refitted once without
    the samples beyond _OUTLIER_SIGMAS robust sigmas; with the kept samples' signed residuals."""
    keep = np.ones(len(points), bool)
    for _ in range(2):
        mean = points[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(points[keep] - mean)
        normal = np.array([-vt[0, 1], vt[0, 0]])
        residuals = (points - mean) @ normal
        scale = 1.4826 * np.median(np.abs(residuals[keep])) + 1e-12
        keep = np.abs(residuals) <= _OUTLIER_SIGMAS * scale
        if keep.sum() < _MIN_EDGE_SAMPLES:
            return None
    mean = points[keep].mean(axis=0)
    _, _, vt = np.linalg.svd(points[keep] - mean)
    normal = np.array([-vt[0, 1], vt[0, 0]])
    return (normal, float(normal @ mean)), (points[keep] - mean) @ normal


def _intersections(lines: list[tuple[np.ndarray, float]]) -> np.ndarray | None:
    """Corner k is where edge k-1 (into it) meets edge k (out of it)."""
    corners = []
    for k in range(4):
        (n1, c1), (n2, c2) = lines[k - 1], lines[k]
        A = np.array([n1, n2])
        if abs(np.linalg.det(A)) < 1e-9:
            return None
        corners.append(np.linalg.solve(A, [c1, c2]))
    return np.array(corners)


def object_corners_m(side_m: float) -> np.ndarray:
    """The black square's corners in the marker frame, in the order OpenCV's IPPE_SQUARE takes."""
    h = side_m / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def planar_poses(corners_n: np.ndarray, side_m: float) -> tuple[tuple[np.ndarray, np.ndarray], ...] | None:
    """Both poses ``(R_cam_marker, t_cam_marker_m)`` of the planar ambiguity of a square marker of
    ``side_m`` with corners ``corners_n`` (normalised), the better first; None if neither fits."""
    pose = _pose(corners_n, side_m)
    return None if pose is None else pose[3]


def _pose(
    corners_n: np.ndarray, side_m: float
) -> tuple[np.ndarray, np.ndarray, float, tuple[tuple[np.ndarray, np.ndarray], ...]] | None:
    """The marker's pose from its corners (normalised coordinates, so K = I and no distortion):
    IPPE for a square gives both solutions of the planar ambiguity, each refined by
    Levenberg-Marquardt. Returns the better one (rvec, tvec, reprojection RMS in normalised units)
    and both as (R, t) candidates, the better first."""
    obj = object_corners_m(side_m)
    img = corners_n.reshape(-1, 1, 2)
    K = np.eye(3)
    n_found, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    solutions = []
    for rvec0, tvec0 in zip(rvecs[:n_found], tvecs[:n_found], strict=True):
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec0.copy(), tvec0.copy())
        if tvec[2, 0] <= 0:
            continue
        projected, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
        rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - corners_n) ** 2, axis=1))))
        solutions.append((rms, rvec, tvec))
    if not solutions:
        return None
    solutions.sort(key=lambda sol: sol[0])
    candidates = tuple((cv2.Rodrigues(rvec)[0], tvec.ravel()) for _, rvec, tvec in solutions)
    rms, rvec, tvec = solutions[0]
    return rvec, tvec, rms, candidates


def _pose_covariance(
    rvec: np.ndarray, tvec: np.ndarray, side_m: float, corner_sigma_n: float
) -> np.ndarray | None:
    """``sigma^2 (J^T J)^-1`` with J the corners' projection derivative by (rvec, tvec)."""
    _, jacobian = cv2.projectPoints(object_corners_m(side_m), rvec, tvec, np.eye(3), None)
    J = jacobian[:, :6]
    try:
        return corner_sigma_n**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
