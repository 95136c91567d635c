"""Foxglove messages as the JSON encoding carries them (:mod:`services.outputs.foxglove_schemas`).

Frames: 3-D poses in metres, quaternions given (w, x, y, z) as this project writes them and sent
(x, y, z, w) as Foxglove reads them. Pixels: Foxglove's image coordinates put the origin at the
top-left corner of the top-left pixel, OpenCV's at that pixel's centre, so every image point here is
given in OpenCV's pixels and sent half a pixel further right and down.
"""

from __future__ import annotations

import base64
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from services.outputs.foxglove_schemas import PRIMITIVES
from services.task.camera import quaternion_from_R

IDENTITY_WXYZ = (1.0, 0.0, 0.0, 0.0)
# Foxglove's origin (a pixel's corner) from OpenCV's (its centre), px.
_OPENCV_TO_FOXGLOVE_PX = 0.5
# PointsAnnotationType and SceneEntityDeletionType, by name.
POINTS, LINE_LOOP, LINE_LIST = 1, 2, 4
MATCHING_ID = 0


def stamp(t_ns: int) -> dict[str, int]:
    """A Foxglove time ``{sec, nsec}`` for ``t_ns`` nanoseconds."""
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def xyz(p: ArrayLike) -> dict[str, float]:
    return dict(zip("xyz", map(float, np.ravel(p)), strict=True))


def xyzw(quaternion_wxyz: ArrayLike) -> dict[str, float]:
    w, x, y, z = map(float, np.ravel(quaternion_wxyz))
    return {"x": x, "y": y, "z": z, "w": w}


def color(rgba: Sequence[float]) -> dict[str, float]:
    return dict(zip("rgba", map(float, rgba), strict=True))


def frame_transform(
    t_ns: int, parent: str, child: str, p: ArrayLike, quaternion_wxyz: ArrayLike
) -> dict[str, Any]:
    """A ``foxglove.FrameTransform`` message: ``child`` in ``parent`` at time ``t_ns``."""
    return {
        "timestamp": stamp(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": xyz(p),
        "rotation": xyzw(quaternion_wxyz),
    }


def frame_transform_of(t_ns: int, parent: str, child: str, T_parent_child: np.ndarray) -> dict[str, Any]:
    """:func:`frame_transform` from a 4x4 transform that maps ``child``'s points into ``parent``."""
    T = np.asarray(T_parent_child, float)
    return frame_transform(t_ns, parent, child, T[:3, 3], quaternion_from_R(T[:3, :3]))


def compressed_image(t_ns: int, frame_id: str, data: bytes, format: str) -> dict[str, Any]:
    """A ``foxglove.CompressedImage`` message (the JSON encoding carries the bytes in base64)."""
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame_id,
        "data": base64.b64encode(data).decode(),
        "format": format,
    }


def pose(p: ArrayLike = (0.0, 0.0, 0.0), quaternion_wxyz: ArrayLike = IDENTITY_WXYZ) -> dict[str, Any]:
    return {"position": xyz(p), "orientation": xyzw(quaternion_wxyz)}


def sphere(p: ArrayLike, radius_m: float, rgba: Sequence[float]) -> dict[str, Any]:
    """A ``foxglove.SpherePrimitive`` centred at ``p`` in its entity's frame."""
    return {"pose": pose(p), "size": xyz([2 * radius_m] * 3), "color": color(rgba)}


def cube(size_m: ArrayLike, rgba: Sequence[float]) -> dict[str, Any]:
    """A ``foxglove.CubePrimitive`` centred on its entity's frame, ``size_m`` along its axes."""
    return {"pose": pose(), "size": xyz(size_m), "color": color(rgba)}


def scene_entity(
    t_ns: int,
    frame_id: str,
    entity_id: str,
    metadata: dict[str, str] | None = None,
    **primitives: list[dict[str, Any]],
) -> dict[str, Any]:
    """A ``foxglove.SceneEntity`` in ``frame_id`` that lives until replaced (same id) or deleted,
    drawn by ``primitives`` (kind: list, e.g. ``cubes=[cube(...)]``); every other kind empty.
    Frame-locked: it moves with its frame when a later transform moves that."""
    unknown = set(primitives) - set(PRIMITIVES)
    if unknown:
        raise ValueError(f"no primitive kind {sorted(unknown)}; Foxglove's are {sorted(PRIMITIVES)}")
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": stamp(0),
        "frame_locked": True,
        "metadata": [{"key": k, "value": v} for k, v in (metadata or {}).items()],
        **{kind: primitives.get(kind, []) for kind in PRIMITIVES},
    }


def deletion(t_ns: int, entity_id: str) -> dict[str, Any]:
    """A ``foxglove.SceneEntityDeletion`` of the entity ``entity_id`` (stamped at or before ``t_ns``)."""
    return {"timestamp": stamp(t_ns), "type": MATCHING_ID, "id": entity_id}


def camera_calibration(
    t_ns: int, frame_id: str, K: ArrayLike, distortion_model: str, D: ArrayLike, width: int, height: int
) -> dict[str, Any]:
    """A ``foxglove.CameraCalibration`` of a monocular camera: ``K`` (3x3) of the raw image, its
    lens (``distortion_model`` as Foxglove names it, ``D`` its coefficients), R the identity and
    P = [K | 0]."""
    K = np.asarray(K, float).reshape(3, 3)
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame_id,
        "width": int(width),
        "height": int(height),
        "distortion_model": distortion_model,
        "D": [float(v) for v in np.ravel(D)],
        "K": K.ravel().tolist(),
        "R": np.eye(3).ravel().tolist(),
        "P": np.hstack([K, np.zeros((3, 1))]).ravel().tolist(),
    }


def image_point(uv_px: ArrayLike) -> dict[str, float]:
    """A ``foxglove.Point2`` for a point in OpenCV's pixel coordinates (module docstring)."""
    u, v = (float(c) + _OPENCV_TO_FOXGLOVE_PX for c in np.ravel(uv_px))
    return {"x": u, "y": v}


def points_annotation(
    t_ns: int, kind: int, uv_px: ArrayLike, rgba: Sequence[float], thickness_px: float
) -> dict[str, Any]:
    """A ``foxglove.PointsAnnotation`` of ``kind`` (POINTS, LINE_LOOP, LINE_LIST) through ``uv_px``
    (N, 2), OpenCV's pixels."""
    return {
        "timestamp": stamp(t_ns),
        "type": kind,
        "points": [image_point(uv) for uv in np.asarray(uv_px, float).reshape(-1, 2)],
        "outline_color": color(rgba),
        "outline_colors": [],
        "fill_color": color((0.0, 0.0, 0.0, 0.0)),
        "thickness": float(thickness_px),
    }


def circle_annotation(
    t_ns: int, centre_px: ArrayLike, diameter_px: float, rgba: Sequence[float], thickness_px: float
) -> dict[str, Any]:
    """A ``foxglove.CircleAnnotation`` (an outline) centred at ``centre_px``, OpenCV's pixels."""
    return {
        "timestamp": stamp(t_ns),
        "position": image_point(centre_px),
        "diameter": float(diameter_px),
        "thickness": float(thickness_px),
        "fill_color": color((0.0, 0.0, 0.0, 0.0)),
        "outline_color": color(rgba),
    }


def text_annotation(
    t_ns: int, position_px: ArrayLike, text: str, rgba: Sequence[float], font_size_px: float
) -> dict[str, Any]:
    """A ``foxglove.TextAnnotation`` at ``position_px`` (OpenCV's pixels), on a dark background."""
    return {
        "timestamp": stamp(t_ns),
        "position": image_point(position_px),
        "text": text,
        "font_size": float(font_size_px),
        "text_color": color(rgba),
        "background_color": color((0.0, 0.0, 0.0, 0.6)),
    }
