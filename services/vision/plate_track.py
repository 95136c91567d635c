"""Sightings of one plate that the cell knows share its rotation or its pose, fitted together.

A cell knows more than one image shows. The tool's orientation comes from the arm's forward
kinematics, and the policy never turns it: every sighting at one flange orientation sees the tool
plate turned the same way in the camera, so its tilt, which one sighting of a plate facing the
camera barely fixes, has all of their corners behind it, and each sighting's tip is left to its
own corners and that shared tilt (:func:`services.vision.plate.fit_views`). The views' noise is
their own and averages; their floor (the print's geometry, the light along an edge) is the same
in every view of a plate turned the same way, so the shared tilt is never surer than one view's
floor allows.

The target lies still while the arm moves to it: every sighting of it is more frames of one view.
Its corners are averaged over the sightings, marker by marker (a marker the tool hides in one
sighting is in the others), which averages their noise down; the floor stays, since the same
pixels see the same print through the same lens.

:class:`PlateTrack` keeps a plate's recent views. A view that does not fit with the rest (the
bracket slipped on the flange, the target was nudged: its corners, or the joint fit's
chi-square, move by more than their noise allows) starts the track again from that view alone;
``restarts`` counts them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import chdtri

from services.vision.plate import PlateFit, PlateView, Shared, fit_views

# Views a rotation track keeps: the fit's cost grows with them, its tilt's precision as their root.
MAX_VIEWS = 24
# A new view that moves the joint chi-square (or, for a still plate, its corners) beyond this
# quantile of its chi-square distribution, times the misfit, does not belong to the track.
_CONSISTENCY_QUANTILE = 0.9999


@dataclass
class _Corners:
    """One marker of a still plate: its corners averaged over the views, weighed by their noise,
    and the largest floor any view gave it."""

    obj_m: np.ndarray
    weighted_sum: np.ndarray
    weight: float  # sum of 1 / noise^2
    floor_n: float

    @property
    def mean(self) -> np.ndarray:
        return self.weighted_sum / self.weight

    @property
    def noise_n(self) -> float:
        return float(np.sqrt(1.0 / self.weight))


@dataclass
class PlateTrack:
    """Recent views of one plate whose rotation (``shared="rotation"``) or pose (``"pose"``) is one."""

    shared: Shared
    views: list[PlateView] = field(default_factory=list)
    restarts: int = 0
    _last: PlateFit | None = None
    _still: dict[int, _Corners] = field(default_factory=dict)

    def fit_with(self, view: PlateView) -> PlateFit | None:
        """The fit of ``view`` with the track's views (the track then keeps it); None when the view
        fits no pose at all (the track is left as it was)."""
        alone = fit_views([view], "pose")
        if alone is None:
            return None
        if self.shared == "pose":
            return self._still_fit(view, alone)
        if not self.views or self._last is None:
            return self._start(view, alone)
        views = [*self.views, view]
        previous = self._last
        # From the track's poses (the rotation its views agreed on, and the rivals it kept) and the
        # new view's own.
        starts = [(p.R_cam_plate, p.t_cam_plate_m[-1]) for p in (*previous.poses, *alone.poses)]
        joint = fit_views(views, "rotation", starts)
        rise = None if joint is None else joint.best.chi2 - previous.best.chi2 - alone.best.chi2
        if joint is None or rise is None or rise > _bound(3) * max(joint.misfit, alone.misfit):
            self.restarts += 1
            return self._start(view, alone)
        self.views = views[-MAX_VIEWS:]
        self._last = joint if len(views) <= MAX_VIEWS else fit_views(self.views, "rotation", starts)
        return joint

    def _start(self, view: PlateView, alone: PlateFit) -> PlateFit:
        self.views, self._last = [view], alone
        self._still = {}
        if self.shared == "pose":
            self._add_still(view)
        return alone

    def _still_fit(self, view: PlateView, alone: PlateFit) -> PlateFit:
        """A still plate: the new view's corners against the averaged ones (the markers both have),
        then one view of the averages."""
        if not self._still:
            return self._start(view, alone)
        chi2, dof = 0.0, 0
        for marker_id, (_, img_n, noise_n, _) in view.markers().items():
            kept = self._still.get(marker_id)
            if kept is not None:
                chi2 += float(np.sum((img_n - kept.mean) ** 2)) / (noise_n**2 + kept.noise_n**2)
                dof += 8
        if dof and chi2 > _bound(dof) * max(alone.misfit, 1.0):
            self.restarts += 1
            return self._start(view, alone)
        self._add_still(view)
        ids = tuple(self._still)
        merged = PlateView(
            obj_m=np.vstack([self._still[i].obj_m for i in ids]),
            img_n=np.vstack([self._still[i].mean for i in ids]),
            sigma_n=np.repeat([np.hypot(self._still[i].noise_n, self._still[i].floor_n) for i in ids], 4),
            starts=tuple((p.R_cam_plate, p.t_cam_plate_m[-1]) for p in alone.poses) + view.starts,
            marker_ids=ids,
            floor_n=np.repeat([self._still[i].floor_n for i in ids], 4),
        )
        fit = fit_views([merged], "pose")
        return alone if fit is None else fit

    def _add_still(self, view: PlateView) -> None:
        for marker_id, (obj_m, img_n, noise_n, floor_n) in view.markers().items():
            w = 1.0 / max(noise_n, 1e-12) ** 2
            kept = self._still.get(marker_id)
            if kept is None:
                self._still[marker_id] = _Corners(obj_m, img_n * w, w, floor_n)
            else:
                kept.weighted_sum = kept.weighted_sum + img_n * w
                kept.weight += w
                kept.floor_n = max(kept.floor_n, floor_n)


def _bound(dof: int) -> float:
    """The chi-square quantile; scipy.special's, not scipy.stats' (0.75 s more to import, on every
    ``handeye`` command's start-up through the cell)."""
    return float(chdtri(dof, 1.0 - _CONSISTENCY_QUANTILE))
