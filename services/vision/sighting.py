"""One sighting: K frames of a camera at rest turned into the target point and the needle tip in
the camera frame, each with the covariance ``/act`` and ``/calibrations`` weigh it by.

Per frame, the visible markers of a point give that point as the origin of their plate, fitted to
all their corners (:mod:`services.vision.plate`), with a covariance from the corners' error. Over the
frames the points are averaged after dropping frames that disagree with the rest (a marker misread
in one frame, a glint), and a point seen in fewer than ``min_frames`` frames raises
:class:`NotSeen`: the cell never gets a point guessed from a frame or two, nor a stale one.

The covariance of a point is two parts that add:

- the noise that averaging removes: each frame's pose covariance from its edge fits' scatter
  (hundreds of edge samples, so it is known in one frame), divided by the frames kept, and widened
  when the frames scatter more than it predicts (their chi-square against it);
- a floor that averaging cannot remove, from ``corner_floor_px`` per corner: what stays the same
  from frame to frame at one pose (the lens model's error, the print's, the texture filtering of a
  render) and so shows in no spread; and the located point's offset's own error
  (``MarkerSpec.offset_sigma_m``, a pivot calibration's for the tip), the same in every sighting.

A frame's covariance is widened, too, when its plate fit's residual is larger than its corners'
noise and floor predict (the fit's chi-square per degree of freedom, at least 1): a marker cut in
part by the arm keeps straight edges of its own while its corners disagree with the plate's other
marker, the same in every frame (one wrong ``done`` of 103 on the rendered cell without it, at a
true 6.2 mm for the 5 mm tolerance; none with it on that placement's 20 episodes).

``corner_floor_px`` defaults to 0.05 px, the smallest that covers the tails on the rendered cell
seen from hidden placements (+-15 degrees / +-8 cm, 4 frames, 60 tips within 10 mm of the target,
markers of ~30 px): no seen error outside its 99 % ellipsoid (largest chi-square 8.8 of 11.3),
where 0.03 px left 7 % outside and 0.01 px 20 % (chi-square up to 97, errors of 2 mm along the
line of sight where the covariance said 0.3). It is wide on average (chi-square per degree of
freedom 0.33): what ``done`` needs is the tail, not the mean. Raise it for a real lens whose
intrinsics calibration leaves a larger reprojection RMS.

A single camera sees depth far worse than across the image (a marker's distance comes from its
apparent size): the covariances are long along the line of sight, which is why they are sent
whole, not as one number.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.vision.intrinsics import Intrinsics
from services.vision.markers import MarkerObservation, detect
from services.vision.plate import fit_plate
from services.vision.setup import MarkerSetup, MarkerSpec

CORNER_FLOOR_PX = 0.05
# A frame whose point lies this many standard deviations from the frames' median is dropped.
_OUTLIER_SIGMAS = 5.0


class NotSeen(RuntimeError):
    """A point's markers were not seen in enough frames (occluded, out of view, blurred). The
    message names the point, its markers and the frames they were seen in."""


@dataclass(frozen=True)
class SightingSettings:
    """``frames`` taken per sighting; a point must be seen in ``min_frames`` of them (default:
    more than half); ``corner_floor_px`` the error per corner no averaging removes."""

    frames: int = 4
    min_frames: int | None = None
    corner_floor_px: float = CORNER_FLOOR_PX

    def __post_init__(self) -> None:
        if not 1 <= self.frames <= 1000:
            raise ValueError(f"frames must be 1-1000 per sighting, got {self.frames}")
        if self.min_frames is not None and not 1 <= self.min_frames <= self.frames:
            raise ValueError(f"min_frames must be 1-{self.frames} (the frames taken), got {self.min_frames}")
        if not (math.isfinite(self.corner_floor_px) and 0 <= self.corner_floor_px <= 5):
            raise ValueError(f"corner_floor_px must be 0-5 px, got {self.corner_floor_px}")

    def required(self, frames: int) -> int:
        """How many of ``frames`` taken must show a point."""
        return min(self.min_frames if self.min_frames is not None else frames // 2 + 1, frames)


DEFAULT_SIGHTING = SightingSettings()


@dataclass(frozen=True)
class PointSighting:
    """One point as the camera saw it: ``p_cam_m`` (3,) and ``cov_cam_m2`` (3, 3) in the camera
    frame; ``spread_cam_m`` (3,) the kept frames' standard deviation per axis (what one frame
    scatters; 0 with one frame); ``marker_ids`` the markers that located it; ``frames`` the frames
    it was seen in and kept, ``frames_rejected`` those dropped as outliers."""

    p_cam_m: np.ndarray
    cov_cam_m2: np.ndarray
    spread_cam_m: np.ndarray
    marker_ids: tuple[int, ...]
    frames: int
    frames_rejected: int

    @property
    def noise_mm(self) -> float:
        """The covariance as one number: the RMS standard deviation per axis, mm."""
        return float(math.sqrt(np.trace(self.cov_cam_m2) / 3) * 1e3)

    @property
    def sigma_along_axis_mm(self) -> float:
        """The standard deviation along the line of sight to the point (depth), mm."""
        u = self.p_cam_m / np.linalg.norm(self.p_cam_m)
        return float(math.sqrt(u @ self.cov_cam_m2 @ u) * 1e3)

    @property
    def sigma_across_axis_mm(self) -> float:
        """The RMS standard deviation of the two directions across the line of sight, mm."""
        along = (self.sigma_along_axis_mm / 1e3) ** 2
        return float(math.sqrt(max(np.trace(self.cov_cam_m2) - along, 0.0) / 2) * 1e3)


@dataclass(frozen=True)
class Sighting:
    """The target and the tip from one set of frames, and the last frame with what was found in
    it (for a person to look at: :mod:`services.vision.annotate`)."""

    target: PointSighting
    tip: PointSighting
    frames_taken: int
    image: np.ndarray = field(repr=False)
    observations: dict[int, MarkerObservation] = field(repr=False)
    # An RGB-D camera's depth at each marker's centre in the last frame, m (NaN: no reading there),
    # beside the depth its pose gives (``observations[id].t_cam_marker_m[2]``): a check on both.
    depth_at_markers_m: dict[int, float] = field(default_factory=dict)

    @property
    def seen_error_cam_m(self) -> np.ndarray:
        """target - tip: what ``/act`` steers by."""
        return self.target.p_cam_m - self.tip.p_cam_m


@dataclass(frozen=True)
class _FramePoint:
    p_cam_m: np.ndarray
    cov_stat_m2: np.ndarray
    cov_floor_m2: np.ndarray
    marker_ids: tuple[int, ...]


def sight(
    frames: Sequence[np.ndarray],
    setup: MarkerSetup,
    intrinsics: Intrinsics,
    settings: SightingSettings = DEFAULT_SIGHTING,
) -> Sighting:
    """The target and the tip from ``frames`` (module docstring). Raises NotSeen."""
    if not frames:
        raise ValueError("a sighting needs at least one frame")
    per_frame = [detect(image, setup.dictionary, intrinsics, setup.sides_m) for image in frames]
    focal_px = 0.5 * (intrinsics.fx + intrinsics.fy)
    points = {
        role: [_frame_point(found, specs, settings.corner_floor_px, focal_px) for found in per_frame]
        for role, specs in (("target", setup.target), ("tip", setup.tool))
    }
    need = settings.required(len(frames))
    for role, specs in (("target", setup.target), ("tip", setup.tool)):
        seen = sum(p is not None for p in points[role])
        if seen < need:
            ids = [m.id for m in specs]
            raise NotSeen(
                f"the {role}'s marker{'s' if len(ids) > 1 else ''} {ids} ({setup.dictionary}) "
                f"{'were' if len(ids) > 1 else 'was'} seen in {seen} of {len(frames)} frames; at least "
                f"{need} needed (occluded, out of view or blurred: look at `handeye vision check`'s image)"
            )
    return Sighting(
        target=_average([p for p in points["target"] if p is not None]),
        tip=_average([p for p in points["tip"] if p is not None]),
        frames_taken=len(frames),
        image=frames[-1],
        observations=per_frame[-1],
    )


def _frame_point(
    found: dict[int, MarkerObservation],
    specs: tuple[MarkerSpec, ...],
    corner_floor_px: float,
    focal_px: float,
) -> _FramePoint | None:
    """The point from every marker of it seen in one frame, one plate fit; None if none was seen."""
    seen = [(found[spec.id], spec) for spec in specs if spec.id in found]
    plate = fit_plate([o for o, _ in seen], [spec for _, spec in seen]) if seen else None
    if plate is None:
        return None
    # The offsets' own error (a pivot's, for the tip): the plate's axes are the markers', so it
    # turns into the camera frame with the plate.
    offset_cov = np.mean([spec.offset_cov_m2 for _, spec in seen], axis=0)
    widen = _misfit(plate.reprojection_rms_n, plate.corner_sigma_n, corner_floor_px / focal_px, len(seen))
    return _FramePoint(
        plate.t_cam_plate_m,
        widen * plate.point_cov_cam_m2(),
        widen * plate.point_cov_cam_m2(corner_floor_px / focal_px)
        + plate.R_cam_plate @ offset_cov @ plate.R_cam_plate.T,
        plate.marker_ids,
    )


def _misfit(rms_n: float, sigma_n: float, floor_n: float, markers: int) -> float:
    """How much wider than its corners' noise the plate fit's residual says the pose is: its
    reprojection chi-square per degree of freedom (8 coordinates a marker, 6 fitted) against the
    corners' noise and floor, at least 1. A marker the arm cuts in part, or one plate bent against
    another, keeps its corners' own noise small while its corners disagree with the plate's other
    marker: its frames agree with each other, so only this shows it."""
    coordinates = 8 * markers
    return max(1.0, rms_n**2 * coordinates / (coordinates - 6) / (sigma_n**2 + floor_n**2))


def _average(points: list[_FramePoint]) -> PointSighting:
    """The frames' mean after dropping outliers, with its covariance (module docstring)."""
    p = np.array([f.p_cam_m for f in points])
    stat = np.mean([f.cov_stat_m2 for f in points], axis=0)
    floor = np.mean([f.cov_floor_m2 for f in points], axis=0)
    keep = np.ones(len(points), bool)
    if len(points) >= 3:
        median = np.median(p, axis=0)
        # Whichever is larger: the frames' own robust scatter, or what one frame's noise predicts.
        scale = max(1.4826 * float(np.median(np.linalg.norm(p - median, axis=1))), math.sqrt(np.trace(stat)))
        keep = np.linalg.norm(p - median, axis=1) <= _OUTLIER_SIGMAS * scale
    kept = p[keep]
    mean = kept.mean(axis=0)
    n = len(kept)
    inflation = 1.0
    if n >= 2:
        # The frames' scatter against one frame's predicted noise: chi-square per degree of freedom.
        info = np.linalg.pinv(stat)
        chi2 = sum(float((x - mean) @ info @ (x - mean)) for x in kept) / (3 * (n - 1))
        inflation = max(1.0, chi2)
    spread = kept.std(axis=0, ddof=1) if n >= 2 else np.zeros(3)
    ids = tuple(sorted({i for f, k in zip(points, keep, strict=True) if k for i in f.marker_ids}))
    return PointSighting(
        p_cam_m=mean,
        cov_cam_m2=inflation * stat / n + floor,
        spread_cam_m=spread,
        marker_ids=ids,
        frames=n,
        frames_rejected=int((~keep).sum()),
    )
