"""The frame a person looks at to debug the camera side: what was found, where, and how well.

Drawn on the last frame of a sighting: every detected marker's outline and id, each point's
markers' axes (x red, y green, z blue, a third of the marker's side), the target and the tip as
crosses with their coordinates, the seen error, and per marker the corners' reprojection error
and standard error. Markers of the setup that were not found are listed as missing.
"""

from __future__ import annotations

import cv2
import numpy as np

from services.vision.intrinsics import Intrinsics
from services.vision.setup import MarkerSetup
from services.vision.sighting import Sighting

_GREEN, _RED, _YELLOW, _CYAN, _WHITE = (
    (60, 200, 60),
    (40, 40, 230),
    (0, 220, 255),
    (230, 200, 0),
    (255, 255, 255),
)


# Each point's colour (BGR), and each marker's by the point it locates (see marker_colour).
POINT_COLOURS = {"target": _GREEN, "tip": _YELLOW}


def roles(setup: MarkerSetup) -> dict[int, str]:
    """Each marker's role by id: "target" or "tool"."""
    return {m.id: "target" for m in setup.target} | {m.id: "tool" for m in setup.tool}


def marker_colour(role: str | None) -> tuple[int, int, int]:
    """A marker's colour (BGR): a target marker's green, a tool's (or an unknown one's) cyan."""
    return _GREEN if role == "target" else _CYAN


# Each axis's colour (BGR) as cv2.drawFrameAxes draws it: x red, y green, z blue.
_AXIS_COLOURS = ((0, 0, 255), (0, 255, 0), (255, 0, 0))


def _axes(
    image: np.ndarray, intrinsics: Intrinsics, R: np.ndarray, t: np.ndarray, length_m: float, scale: int
) -> None:
    """A marker's axes, drawn as cv2.drawFrameAxes does but projected by ``intrinsics`` (which
    knows its lens: drawFrameAxes would read a fisheye's k1..k4 as a pinhole's k1, k2, p1, p2)."""
    ends_m = np.vstack([np.zeros(3), np.eye(3) * length_m]) @ np.asarray(R).T + np.ravel(t)
    origin, *ends = np.round(intrinsics.project(ends_m)).astype(int)
    for end, colour in zip(ends, _AXIS_COLOURS, strict=True):
        cv2.line(image, tuple(origin.tolist()), tuple(end.tolist()), colour, scale)


def annotate(sighting: Sighting, setup: MarkerSetup, intrinsics: Intrinsics) -> np.ndarray:
    """A BGR copy of the sighting's last frame with everything found drawn on it."""
    image = (
        sighting.image.copy()
        if sighting.image.ndim == 3
        else cv2.cvtColor(sighting.image, cv2.COLOR_GRAY2BGR)
    )
    scale = max(1, round(image.shape[1] / 1280))
    role_of = roles(setup)
    for marker_id, o in sighting.observations.items():
        outline = np.round(o.corners_px).astype(np.int32)
        colour = marker_colour(role_of.get(marker_id))
        cv2.polylines(image, [outline], True, colour, scale, cv2.LINE_AA)
        _axes(image, intrinsics, o.R_cam_marker, o.t_cam_marker_m, setup.sides_m[marker_id] / 3, scale)
        x, y = outline.min(axis=0)
        _text(image, f"{marker_id}", (int(x), int(y) - 4 * scale), colour, scale)
    for point, colour in ((sighting.target, POINT_COLOURS["target"]), (sighting.tip, POINT_COLOURS["tip"])):
        u, v = intrinsics.project(point.p_cam_m)[0]
        cv2.drawMarker(image, (int(round(u)), int(round(v))), colour, cv2.MARKER_CROSS, 18 * scale, 2 * scale)
    for i, (text, colour) in enumerate(captions(sighting, setup)):
        _text(image, text, (10 * scale, (24 + 20 * i) * scale), colour, scale)
    return image


def captions(sighting: Sighting, setup: MarkerSetup) -> list[tuple[str, tuple[int, int, int]]]:
    """The lines written on the frame, each with its colour (BGR): the seen error, each point's
    position, markers and noise, each marker's reprojection error, and the markers not found."""
    role_of = roles(setup)
    lines: list[tuple[str, tuple[int, int, int]]] = []
    for name, point in (("target", sighting.target), ("tip", sighting.tip)):
        p_mm = ", ".join(f"{c:.1f}" for c in point.p_cam_m * 1e3)
        lines.append(
            (
                f"{name} ({p_mm}) mm from markers {list(point.marker_ids)} in {point.frames} frames; "
                f"sigma along the line of sight {point.sigma_along_axis_mm:.2f} mm, "
                f"across {point.sigma_across_axis_mm:.3f} mm",
                POINT_COLOURS[name],
            )
        )
    for marker_id, o in sorted(sighting.observations.items()):
        lines.append(
            (
                f"{role_of.get(marker_id, '?')} marker {marker_id}: "
                f"reprojection {o.reprojection_rms_px:.3f} px, corner sigma {o.corner_sigma_px:.3f} px",
                marker_colour(role_of.get(marker_id)),
            )
        )
    missing = sorted(set(setup.sides_m) - set(sighting.observations))
    if missing:
        lines.append((f"not found in the last frame: markers {missing}", _RED))
    e_mm = np.linalg.norm(sighting.seen_error_cam_m) * 1e3
    lines.insert(
        0, (f"seen error |target - tip| = {e_mm:.2f} mm from {sighting.frames_taken} frames", _WHITE)
    )
    return lines


def _text(
    image: np.ndarray, text: str, origin: tuple[int, int], colour: tuple[int, int, int], scale: int
) -> None:
    for thickness, ink in ((3 * scale, (0, 0, 0)), (scale, colour)):  # a dark rim keeps it legible anywhere
        cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, ink, thickness, cv2.LINE_AA)
