"""Intrinsics from the corners a board shows in a set of images: the images read, each view's corners
found by the board's own finder, ``cv2.calibrateCamera``, and each view's reprojection RMS with the
rule that leaves the views that do not fit out.

The rule: the views are fitted together, and a view whose reprojection RMS in that fit is above
``max(OUTLIER_FACTOR x the median view's, OUTLIER_FLOOR_PX)`` is left out and the rest fitted again,
once. A view blurred by a moving camera or board, or read wrongly, does not fit the pinhole model
of the others; left in, it moves the whole fit (two blurred views of a real set, RMS 6.4 and
4.6 px, cost 0.7 % of fx and 21 px of cx). The floor keeps a sharp set's views, whose RMS all lie
well under a pixel, from being thinned by a multiple of its tiny median.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import cv2
import numpy as np

from services.vision.intrinsics import Intrinsics

DistortionModel = Literal["plumb_bob", "rational_polynomial"]
ImageInput = np.ndarray | str | os.PathLike[str]

MIN_VIEWS = 4
OUTLIER_FACTOR = 3.0
OUTLIER_FLOOR_PX = 1.0
OUTLIER_RULE = (
    f"a view whose reprojection RMS in the fit of every view is above max({OUTLIER_FACTOR:g} x the "
    f"median view's, {OUTLIER_FLOOR_PX:g} px) is left out and the rest fitted again"
)
# calibrateCamera's flags and how many of the coefficients it returns (up to 14) the model has
_DISTORTION = {"plumb_bob": (0, 5), "rational_polynomial": (cv2.CALIB_RATIONAL_MODEL, 8)}


class BoardCorners(NamedTuple):
    """The corners one view shows: ``board_m`` (N, 3) float32 in the board frame, ``image_px`` (N, 2)
    float32 where the image has them; ``legacy`` when a ChArUco board was read in its pre-4.6 layout."""

    board_m: np.ndarray
    image_px: np.ndarray
    legacy: bool = False


# A board's finder: a grey image to its corners, or why the view is of no use.
CornerFinder = Callable[[np.ndarray], BoardCorners | str]


@dataclass(frozen=True)
class RejectedView:
    """An image the fit left out: its index in the input, its name (the path, or ``image <index>``)
    and why."""

    index: int
    name: str
    reason: str


@dataclass(frozen=True)
class IntrinsicsFit:
    """The result of a calibration.

    ``rms_px`` is OpenCV's reprojection RMS over every corner used; ``per_view_rms_px[i]`` and
    ``corners_used[i]`` are the RMS and the number of corners of the input image ``views_used[i]``.
    ``views_rejected`` are the images left out, with why: no board in them, or (``views_dropped``)
    left out by the outlier rule. ``views_seen`` are the images whose corners were found and
    ``views_seen_rms_px`` their RMS in the fit of them all, the figures the rule judges against
    ``rms_limit_px`` (None when every view was kept). ``legacy_views`` are the views read in the
    legacy ChArUco layout.
    """

    intrinsics: Intrinsics
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    views_used: tuple[int, ...]
    views_rejected: tuple[RejectedView, ...]
    corners_used: tuple[int, ...]
    views_seen: tuple[int, ...] = ()
    views_seen_rms_px: tuple[float, ...] = ()
    views_dropped: tuple[int, ...] = ()
    rms_limit_px: float | None = None
    legacy_views: tuple[int, ...] = ()

    def worst_views(self, count: int = 3) -> list[tuple[int, float]]:
        """The ``count`` seen views of the highest RMS (in the fit of them all), worst first, as
        (index, RMS px)."""
        ranked = sorted(zip(self.views_seen, self.views_seen_rms_px, strict=True), key=lambda v: -v[1])
        return ranked[:count]


@dataclass(frozen=True)
class _View:
    index: int
    name: str
    corners: BoardCorners


def fit_views(
    images: Iterable[ImageInput],
    find: CornerFinder,
    distortion_model: DistortionModel = "plumb_bob",
    keep_all_views: bool = False,
) -> IntrinsicsFit:
    """Intrinsics of the camera that took ``images`` (uint8 BGR or grey arrays, or image file paths,
    all one size), from the corners ``find`` gives in each, by ``cv2.calibrateCamera``; views that do
    not fit are left out by the rule above unless ``keep_all_views``. ``distortion_model`` is ROS's
    name: ``plumb_bob`` fits OpenCV's five coefficients (k1, k2, p1, p2, k3), ``rational_polynomial``
    eight. Raises ValueError when fewer than four views remain, when the images differ in size, or
    when one cannot be read."""
    if isinstance(images, str | os.PathLike | np.ndarray):
        raise ValueError("images must be a sequence of images or paths, got a single one")
    if distortion_model not in _DISTORTION:
        raise ValueError(
            f"distortion_model must be one of {', '.join(_DISTORTION)}, got {distortion_model!r}"
        )
    size: tuple[int, int] | None = None
    seen: list[_View] = []
    rejected: list[RejectedView] = []
    for index, source in enumerate(images):
        name = _name(index, source)
        grey = _grey(source, name)
        image_size = (grey.shape[1], grey.shape[0])
        if size is None:
            size = image_size
        elif image_size != size:
            raise ValueError(
                f"images differ in size: the first is {size[0]}x{size[1]}, {name} is "
                f"{image_size[0]}x{image_size[1]}; calibrate one camera mode at a time"
            )
        corners = find(grey)
        if isinstance(corners, str):
            rejected.append(RejectedView(index, name, corners))
        else:
            seen.append(_View(index, name, corners))
    if size is None or len(seen) < MIN_VIEWS:
        reasons = "".join(f"; {view.name}: {view.reason}" for view in rejected)
        raise ValueError(
            f"calibration needs at least {MIN_VIEWS} views of the board, {len(seen)} of "
            f"{len(seen) + len(rejected)} usable{reasons}"
        )
    return _fit_with_rule(seen, rejected, size, distortion_model, keep_all_views)


def _fit_with_rule(
    seen: list[_View],
    rejected: list[RejectedView],
    size: tuple[int, int],
    distortion_model: DistortionModel,
    keep_all_views: bool,
) -> IntrinsicsFit:
    every = _calibrate(seen, size, distortion_model)
    seen_rms_px = every[2]
    limit_px = (
        None if keep_all_views else max(OUTLIER_FACTOR * float(np.median(seen_rms_px)), OUTLIER_FLOOR_PX)
    )
    over = [limit_px is not None and rms > limit_px for rms in seen_rms_px]
    dropped = [view for view, out in zip(seen, over, strict=True) if out]
    kept = [view for view, out in zip(seen, over, strict=True) if not out]
    if len(kept) < MIN_VIEWS:
        raise ValueError(
            f"{', '.join(view.name for view in dropped)} do not fit the others (reprojection RMS above "
            f"{limit_px:.2f} px: {OUTLIER_RULE}); fewer than {MIN_VIEWS} views would remain: take more "
            "views, or keep them all (--keep-all-views)"
        )
    intrinsics, rms_px, per_view_rms_px = _calibrate(kept, size, distortion_model) if dropped else every
    for view, rms, out in zip(seen, seen_rms_px, over, strict=True):
        if out:
            rejected.append(
                RejectedView(
                    view.index,
                    view.name,
                    f"reprojection RMS {rms:.2f} px, above the limit {limit_px:.2f} px (blurred, the "
                    "camera or the board moving, or corners misread?)",
                )
            )
    return IntrinsicsFit(
        intrinsics=intrinsics,
        rms_px=rms_px,
        per_view_rms_px=per_view_rms_px,
        views_used=tuple(view.index for view in kept),
        views_rejected=tuple(sorted(rejected, key=lambda view: view.index)),
        corners_used=tuple(len(view.corners.image_px) for view in kept),
        views_seen=tuple(view.index for view in seen),
        views_seen_rms_px=seen_rms_px,
        views_dropped=tuple(view.index for view in dropped),
        rms_limit_px=limit_px,
        legacy_views=tuple(view.index for view in kept if view.corners.legacy),
    )


def _calibrate(
    views: list[_View], size: tuple[int, int], distortion_model: DistortionModel
) -> tuple[Intrinsics, float, tuple[float, ...]]:
    """calibrateCamera's intrinsics, RMS and per-view RMS (px) for ``views``."""
    flags, coefficients = _DISTORTION[distortion_model]
    rms, K, D, _, _, _, _, per_view = cv2.calibrateCameraExtended(
        [view.corners.board_m for view in views],
        [view.corners.image_px for view in views],
        size,
        np.eye(3),
        np.zeros(coefficients),
        flags=flags,
    )
    intrinsics = Intrinsics(np.asarray(K), np.asarray(D).ravel()[:coefficients], size[0], size[1])
    return intrinsics, float(rms), tuple(float(e) for e in np.asarray(per_view).ravel())


def _name(index: int, source: ImageInput) -> str:
    return f"image {index}" if isinstance(source, np.ndarray) else os.fspath(source)


def _grey(source: ImageInput, name: str) -> np.ndarray:
    if not isinstance(source, np.ndarray):
        if not Path(source).is_file():
            raise ValueError(f"no image file {name}")
        image = cv2.imread(os.fspath(source), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ValueError(f"cannot read {name}: not an image file OpenCV decodes")
        return np.asarray(image)
    if source.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {source.dtype}")
    if source.ndim == 2:
        return source
    if source.ndim == 3 and source.shape[2] == 3:
        return cv2.cvtColor(source, cv2.COLOR_BGR2GRAY)
    raise ValueError(f"{name} must be grey (H, W) or BGR (H, W, 3), got shape {source.shape}")
