"""What one sighting shows Foxglove: the markers as frames and plates, the seen points as spheres,
and the image's annotations (:mod:`services.cell.drive_recording` writes them).

A marker's frame is OpenCV's (origin at the black square's centre, x right, y up on the print,
z out of its face), placed in ``camera`` where the last frame saw it; its plate is drawn in it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from services.outputs.foxglove_messages import (
    LINE_LOOP,
    camera_calibration,
    circle_annotation,
    cube,
    deletion,
    frame_transform_of,
    points_annotation,
    scene_entity,
    sphere,
    stamp,
    text_annotation,
)
from services.outputs.recording import CAMERA_FRAME, TARGET_RADIUS_M, TIP_RADIUS_M
from services.vision.annotate import POINT_COLOURS, captions, marker_colour, roles
from services.vision.intrinsics import Intrinsics
from services.vision.setup import MarkerSetup
from services.vision.sighting import Sighting

CAMERA_TRUTH_FRAME = "camera_truth"
PLATE_THICKNESS_M = 0.002
# Image annotations, px: outlines, the points' circles, the ids' and the captions' text.
_LINE_PX, _CIRCLE_PX, _FONT_PX, _CAPTION_FONT_PX = 2.0, 18.0, 14.0, 12.0


def marker_frame(marker_id: int) -> str:
    return f"marker_{marker_id}"


def rgba(bgr: tuple[int, int, int], alpha: float = 1.0) -> tuple[float, float, float, float]:
    """OpenCV's BGR colour (0-255) as Foxglove's RGBA (0-1)."""
    b, g, r = bgr
    return (r / 255, g / 255, b / 255, alpha)


def intrinsics_calibration(t_ns: int, frame_id: str, intrinsics: Intrinsics) -> dict[str, Any]:
    """The intrinsics as a ``foxglove.CameraCalibration``, the lens as Foxglove names it: OpenCV's
    fisheye is ``kannala_brandt``; a pinhole vector of 5 or 8 is ``plumb_bob`` or
    ``rational_polynomial`` as it is, a shorter one padded with zeros (what OpenCV reads it as), a
    longer one (12 or 14: thin prism, tilt) cut to its first 8, the terms Foxglove models."""
    D = np.asarray(intrinsics.distortion, float)
    if intrinsics.lens == "fisheye":
        model, coefficients = "kannala_brandt", D
    else:
        count = 5 if D.size <= 5 else 8
        model = "plumb_bob" if count == 5 else "rational_polynomial"
        coefficients = np.zeros(count)
        coefficients[: min(count, D.size)] = D[:count]
    return camera_calibration(
        t_ns, frame_id, intrinsics.camera_matrix, model, coefficients, intrinsics.width, intrinsics.height
    )


def marker_transforms(t_ns: int, sighting: Sighting) -> list[dict[str, Any]]:
    """``camera -> marker_<id>`` for every marker found in the sighting's last frame."""
    transforms = []
    for marker_id, o in sorted(sighting.observations.items()):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = o.R_cam_marker, np.ravel(o.t_cam_marker_m)
        transforms.append(frame_transform_of(t_ns, CAMERA_FRAME, marker_frame(marker_id), T))
    return transforms


def marker_scene(
    t_ns: int,
    target_cam_m: ArrayLike,
    tip_cam_m: ArrayLike,
    sighting: Sighting | None,
    setup: MarkerSetup | None,
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate``: the seen target and tip as spheres in ``camera``; with a marker
    sighting, each marker found as its plate (a square of its side) in its frame, and each marker
    of the setup not found deleted, so no plate stays where it was last seen."""
    entities = [
        scene_entity(t_ns, CAMERA_FRAME, "seen_target",
                     spheres=[sphere(target_cam_m, TARGET_RADIUS_M, rgba(POINT_COLOURS["target"], 0.8))]),
        scene_entity(t_ns, CAMERA_FRAME, "seen_tip",
                     spheres=[sphere(tip_cam_m, TIP_RADIUS_M, rgba(POINT_COLOURS["tip"]))]),
    ]  # fmt: skip
    deletions = []
    if sighting is not None and setup is not None:
        role_of = roles(setup)
        for marker_id in sorted(setup.sides_m):
            name = marker_frame(marker_id)
            if marker_id not in sighting.observations:
                deletions.append(deletion(t_ns, name))
                continue
            side_m, role = setup.sides_m[marker_id], role_of[marker_id]
            plate = cube((side_m, side_m, PLATE_THICKNESS_M), rgba(marker_colour(role), 0.8))
            entities.append(scene_entity(t_ns, name, name, {"plate": role}, cubes=[plate]))
    return {"deletions": deletions, "entities": entities}


def image_annotations(
    t_ns: int, sighting: Sighting, setup: MarkerSetup, intrinsics: Intrinsics
) -> dict[str, Any]:
    """A ``foxglove.ImageAnnotations`` of the sighting's last frame: every marker found (outline
    and id), the target and the tip where they project, and the lines
    :func:`services.vision.annotate.captions` writes (seen error, noise, reprojection errors)."""
    role_of = roles(setup)
    points, circles, texts = [], [], []
    for marker_id, o in sorted(sighting.observations.items()):
        colour = rgba(marker_colour(role_of.get(marker_id)))
        corners_px = np.asarray(o.corners_px, float)
        points.append(points_annotation(t_ns, LINE_LOOP, corners_px, colour, _LINE_PX))
        u, v = corners_px.min(axis=0)
        texts.append(text_annotation(t_ns, (u, v - _FONT_PX - 4), str(marker_id), colour, _FONT_PX))
    for name, point in (("target", sighting.target), ("tip", sighting.tip)):
        uv_px = intrinsics.project(point.p_cam_m)[0]
        colour = rgba(POINT_COLOURS[name])
        circles.append(circle_annotation(t_ns, uv_px, _CIRCLE_PX, colour, _LINE_PX))
        texts.append(text_annotation(t_ns, uv_px + _CIRCLE_PX / 2, name, colour, _FONT_PX))
    for i, (text, bgr) in enumerate(captions(sighting, setup)):
        texts.append(
            text_annotation(
                t_ns, (10.0, 10.0 + 1.6 * _CAPTION_FONT_PX * i), text, rgba(bgr), _CAPTION_FONT_PX
            )
        )
    return {"timestamp": stamp(t_ns), "circles": circles, "points": points, "texts": texts}
