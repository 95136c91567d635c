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

``corner_floor_px`` defaults to 0.02 px, chosen on the tuning seeds (0-69) of an independent
scene generator (``benchmarks/scenes.py``: plates tilted 0-35 degrees, facing included, 1.2-2.2 m,
dim and side light, low print contrast, blur + noise, JPEG, a bar across a marker; 700 sightings
of 4 frames): the seen error target - tip inside its 99 % ellipsoid in 99.7 % of sightings (a
cell's tracked sightings 99.0 %), where 0.015 px left the tracked ones at 98.2 %. It is wide on
average (median chi-square per degree of freedom 0.31-0.35 where an honest Gaussian gives 0.79):
what ``done`` needs is the tail, not the mean. Raise it for a real lens whose intrinsics
calibration leaves a larger reprojection RMS. Held-out figures: BENCHMARKS.md, "Sightings on
scenes the vision was not tuned on".

A single camera sees depth far worse than across the image (a marker's distance comes from its
apparent size): the covariances are long along the line of sight, which is why they are sent
whole, not as one number.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from services.vision.intrinsics import Intrinsics
from services.vision.markers import MarkerObservation, detect, planar_poses
from services.vision.plate import PlateFit, PlateView, fit_views
from services.vision.plate_track import PlateTrack
from services.vision.setup import MarkerSetup, MarkerSpec

CORNER_FLOOR_PX = 0.02
# A marker whose black border is clipped at black in more than this share of its samples (an image
# too dark for its noise) has every edge pulled towards the white, the same at every corner and in
# every frame: its floor is this many times wider (8 corners of one bias average to no less).
CLIPPED_SHARE = 0.05
CLIPPED_FLOOR_FACTOR = 3.0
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


def sight(
    frames: Sequence[np.ndarray],
    setup: MarkerSetup,
    intrinsics: Intrinsics,
    settings: SightingSettings = DEFAULT_SIGHTING,
    tracks: Mapping[str, PlateTrack] | None = None,
) -> Sighting:
    """The target and the tip from ``frames`` (module docstring); ``tracks`` (by role, "target" or
    "tip") the plates whose earlier sightings share this one's rotation or pose, which this
    sighting then joins. Raises NotSeen."""
    if not frames:
        raise ValueError("a sighting needs at least one frame")
    per_frame = [detect(image, setup.dictionary, intrinsics, setup.sides_m) for image in frames]
    focal_px = 0.5 * (intrinsics.fx + intrinsics.fy)
    floor_n = settings.corner_floor_px / focal_px
    need = settings.required(len(frames))
    points = {}
    for role, specs in (("target", setup.target), ("tip", setup.tool)):
        frames_seen = [f for f, found in enumerate(per_frame) if any(m.id in found for m in specs)]
        if len(frames_seen) < need:
            ids = [m.id for m in specs]
            raise NotSeen(
                f"the {role}'s marker{'s' if len(ids) > 1 else ''} {ids} ({setup.dictionary}) "
                f"{'were' if len(ids) > 1 else 'was'} seen in {len(frames_seen)} of {len(frames)} frames; "
                f"at least {need} needed (occluded, out of view or blurred: look at `handeye vision "
                "check`'s image)"
            )
        track = tracks.get(role) if tracks else None
        points[role] = _point(per_frame, frames_seen, specs, floor_n, need, track)
    return Sighting(
        target=points["target"],
        tip=points["tip"],
        frames_taken=len(frames),
        image=frames[-1],
        observations=per_frame[-1],
    )


def _point(
    per_frame: list[dict[int, MarkerObservation]],
    frames_seen: list[int],
    specs: tuple[MarkerSpec, ...],
    floor_n: float,
    need: int,
    track: PlateTrack | None,
) -> PointSighting:
    """One point from the frames its markers were seen in: each marker's corners averaged over the
    frames kept, one plate fit (with the track's views when there is one), its mixture's mean and
    covariance."""
    kept = _agreeing_frames(per_frame, frames_seen, specs)
    counts = {m.id: sum(m.id in per_frame[f] for f in kept) for m in specs}
    # Markers seen in enough of the kept frames; a marker that flickers is likely cut or smeared.
    used = [m for m in specs if counts[m.id] >= min(need, len(kept))] or [
        max(specs, key=lambda m: counts[m.id])
    ]
    observations, corners, noises, floors = [], [], [], []
    for spec in used:
        seen = [per_frame[f][spec.id] for f in kept if spec.id in per_frame[f]]
        mean = np.mean([o.corners_n for o in seen], axis=0)
        sigma2 = float(np.mean([o.corner_sigma_n**2 for o in seen])) / len(seen)
        if len(seen) >= 2:
            # The frames' scatter against their predicted noise: chi-square per degree of freedom.
            scatter = sum(float(np.sum((o.corners_n - mean) ** 2)) / o.corner_sigma_n**2 for o in seen)
            sigma2 *= max(1.0, scatter / (8 * (len(seen) - 1)))
        planar = planar_poses(mean, spec.side_m)
        if planar is None:
            continue
        observations.append(replace(seen[-1], corners_n=mean, candidates=planar))
        corners.append(mean)
        noises.append(math.sqrt(sigma2))
        clipped = float(np.mean([o.clipped_share for o in seen])) > CLIPPED_SHARE
        floors.append(floor_n * (CLIPPED_FLOOR_FACTOR if clipped else 1.0))
    marker_specs = [spec for spec in used if spec.id in {o.marker_id for o in observations}]
    view = PlateView.of(observations, marker_specs, corners, noises, floors) if observations else None
    fit = None if view is None else track.fit_with(view) if track is not None else fit_views([view], "pose")
    if view is None or fit is None:
        raise NotSeen(f"no pose of the plate of markers {[m.id for m in specs]} fits their corners")
    offset_cov = np.mean([spec.offset_cov_m2 for spec in marker_specs], axis=0)
    p_cam_m, cov_cam_m2 = fit.point(-1, offset_cov)
    return PointSighting(
        p_cam_m=p_cam_m,
        cov_cam_m2=cov_cam_m2,
        spread_cam_m=_frame_spread(per_frame, kept, marker_specs, fit),
        marker_ids=tuple(sorted(o.marker_id for o in observations)),
        frames=len(kept),
        frames_rejected=len(frames_seen) - len(kept),
    )


def _agreeing_frames(
    per_frame: list[dict[int, MarkerObservation]], frames_seen: list[int], specs: tuple[MarkerSpec, ...]
) -> list[int]:
    """The frames whose corners of every marker of the point agree with the other frames' (a
    marker misread in one frame, a glint, a torn frame are dropped): each marker's RMS corner
    distance from its median over the frames, within _OUTLIER_SIGMAS of whichever is larger, the
    frames' own robust scatter or one frame's predicted noise. With fewer than 3 frames all stay."""
    if len(frames_seen) < 3:
        return frames_seen
    bad: set[int] = set()
    for spec in specs:
        seen = [(f, per_frame[f][spec.id]) for f in frames_seen if spec.id in per_frame[f]]
        if len(seen) < 3:
            continue
        median = np.median([o.corners_n for _, o in seen], axis=0)
        distance = np.array([np.sqrt(np.mean(np.sum((o.corners_n - median) ** 2, axis=1))) for _, o in seen])
        noise = float(np.mean([o.corner_sigma_n for _, o in seen]))
        scale = max(1.4826 * float(np.median(distance)), noise)
        bad |= {f for (f, _), d in zip(seen, distance, strict=True) if d > _OUTLIER_SIGMAS * scale}
    return [f for f in frames_seen if f not in bad]


def _frame_spread(
    per_frame: list[dict[int, MarkerObservation]], kept: list[int], specs: list[MarkerSpec], fit: PlateFit
) -> np.ndarray:
    """The kept frames' standard deviation per axis of the point, each frame's plate fitted from the
    sighting's pose (what one frame scatters; 0 with one frame)."""
    if len(kept) < 2:
        return np.zeros(3)
    start = (fit.best.R_cam_plate, fit.best.t_cam_plate_m[-1])
    points = []
    for f in kept:
        seen = [(per_frame[f][m.id], m) for m in specs if m.id in per_frame[f]]
        if not seen:
            continue
        one = fit_views([PlateView.of([o for o, _ in seen], [m for _, m in seen])], "pose", [start])
        if one is not None:
            points.append(one.best.t_cam_plate_m[-1])
    return np.std(points, axis=0, ddof=1) if len(points) >= 2 else np.zeros(3)
