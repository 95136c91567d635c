"""The camera driver's own frames: ``base -> <the camera's root frame>`` instead of ``base -> <its
optical frame>``, so that a ROS tf tree stays whole.

A calibration is ``T_base_cam``, the pose of the camera's optical frame (OpenCV's axes) in the
robot base frame. A driver that publishes the camera's frames itself (realsense-ros: ``camera_link
-> camera_color_frame -> camera_color_optical_frame``) has already given the optical frame a
parent, and tf2 keeps one parent a frame: a second one, ``base -> camera_color_optical_frame``,
breaks the tree. Given the driver's own transform from its root frame to the optical frame,
``T_root_optical`` (``p_root = R p_optical + t``), the root's pose in the base frame is
``T_base_root = T_base_cam T_root_optical^-1``, and ``base -> root`` joins the two trees.

The transform is given as numbers (``x,y,z,qx,qy,qz,qw``, ROS's order, or the 16 numbers of the 4 x 4
matrix row by row) or as a YAML (or JSON) file of :data:`FILE_KEYS`; realsense-ros's is read from
the camera's factory extrinsics by :mod:`services.cell.realsense_frames`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from services.file_values import number, shown
from services.task.camera import R_from_quaternion, quaternion_from_R
from services.yaml_errors import yaml_problem

# How far from a rotation a given one may be and still be taken (made exactly one): what a
# transform printed to 3 decimals carries (tf2_echo prints its quaternion and matrix so). A matrix
# further off scales or shears, which no frame transform does.
RIGID_TOLERANCE = 2e-3
FILE_KEYS = ("frame_id", "child_frame_id", "translation", "rotation", "matrix")
NUMBER_FORMS = "x,y,z,qx,qy,qz,qw (metres, a unit quaternion) or the 16 numbers of a 4 x 4 matrix, row by row"


class DriverTransformError(ValueError):
    """A root-to-optical transform that is not one; the message is one line saying what is wrong
    and what is allowed."""


@dataclass(frozen=True)
class DriverTransform:
    """The camera driver's transform from its root frame to the optical frame the calibration is
    in: ``T_root_optical`` (4 x 4, metres, exactly rigid), the frames its source names (None where
    it names none) and that source, for the export's comment."""

    T_root_optical: np.ndarray
    root_frame: str | None = None
    optical_frame: str | None = None
    source: str = ""

    def xyz_quaternion(self) -> list[float]:
        """``[x, y, z, qx, qy, qz, qw]``, ROS's order: the numbers :func:`parse_numbers` reads."""
        w, x, y, z = quaternion_from_R(self.T_root_optical[:3, :3])
        return [*(float(v) for v in self.T_root_optical[:3, 3]), float(x), float(y), float(z), float(w)]

    def named(self, root_frame: str | None, optical_frame: str) -> DriverTransform:
        """This transform with its frames settled: ``root_frame`` (None: the source's own) and
        ``optical_frame``, the calibration's camera frame, each checked against what the source
        names; DriverTransformError when they disagree or no root frame is named at all."""
        where = f" ({self.source})" if self.source else ""
        if root_frame is not None and self.root_frame not in (None, root_frame):
            raise DriverTransformError(
                f"the driver's transform is from {self.root_frame!r}{where}, not the camera root frame "
                f"asked for, {root_frame!r}: give the transform from that frame, or ask for this one"
            )
        if self.optical_frame not in (None, optical_frame):
            raise DriverTransformError(
                f"the driver's transform is to {self.optical_frame!r}{where}, but the calibration is of "
                f"{optical_frame!r} (the tracking base frame): give the transform to the frame the "
                "camera's images are in"
            )
        root = root_frame or self.root_frame
        if root is None:
            raise DriverTransformError(
                "no camera root frame is named: give it (--camera-root-frame, e.g. camera_link) or a file "
                "whose frame_id names it"
            )
        if root == optical_frame:
            raise DriverTransformError(
                f"the camera root frame and the optical frame are both {root!r}: with no driver frame "
                "above the optical one, export base -> the optical frame (no root frame at all)"
            )
        return DriverTransform(self.T_root_optical, root, optical_frame, self.source)


def rigid(matrix: Any, what: str) -> np.ndarray:
    """``matrix`` as an exactly rigid 4 x 4 transform (its rotation made orthonormal when it is
    within :data:`RIGID_TOLERANCE` of one); DriverTransformError saying what it is instead."""
    T = np.asarray(matrix, dtype=float)
    if T.shape != (4, 4):
        raise DriverTransformError(f"{what} must be a 4 x 4 matrix, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise DriverTransformError(f"{what} has a number that is not finite")
    if np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-12:
        raise DriverTransformError(f"{what}'s last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if off > RIGID_TOLERANCE or np.linalg.det(R) <= 0:
        raise DriverTransformError(
            f"{what} is not rigid: its 3 x 3 part is {off:.3g} from orthonormal (at most "
            f"{RIGID_TOLERANCE:g} is taken) with determinant {np.linalg.det(R):.4g} (a rotation's is "
            "1): a frame transform only turns and shifts"
        )
    U, _, Vt = np.linalg.svd(R)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = U @ Vt, T[:3, 3]
    return out


def from_xyz_quaternion(xyz: Any, quaternion_xyzw: Any, what: str) -> np.ndarray:
    """The 4 x 4 transform of a translation (metres) and a quaternion in ROS's order (x, y, z, w),
    which must be within :data:`RIGID_TOLERANCE` of unit length (it is then normalised)."""
    t, q = np.asarray(xyz, dtype=float), np.asarray(quaternion_xyzw, dtype=float)
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise DriverTransformError(f"{what} has a number that is not finite")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > RIGID_TOLERANCE:
        raise DriverTransformError(
            f"{what}'s rotation must be a unit quaternion (x, y, z, w); its norm is {norm:.6g}"
        )
    T = np.eye(4)
    T[:3, :3] = R_from_quaternion(np.roll(q / norm, 1))  # (w, x, y, z) there
    T[:3, 3] = t
    return T


def parse_numbers(text: str, what: str) -> np.ndarray:
    """The transform in ``text``: :data:`NUMBER_FORMS`, comma- or space-separated."""
    parts = text.replace(",", " ").split()
    values = [number(p) for p in parts]
    if len(parts) not in (7, 16) or any(v is None for v in values):
        raise DriverTransformError(f"{what} must be {NUMBER_FORMS}; got {shown(text)}")
    numbers = [float(v) for v in values if v is not None]
    if len(numbers) == 16:
        return rigid(np.reshape(numbers, (4, 4)), what)
    return from_xyz_quaternion(numbers[:3], numbers[3:], what)


def load_driver_transform(path: Path) -> DriverTransform:
    """The transform in a YAML (or JSON) file of :data:`FILE_KEYS`: ``frame_id`` (the root frame)
    and ``child_frame_id`` (the optical frame), both optional, and either ``translation`` (x, y, z,
    a list or a mapping) with ``rotation`` (a quaternion x, y, z, w, the same) or ``matrix`` (4
    rows of 4). DriverTransformError names the file and what is wrong."""
    try:
        document = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise DriverTransformError(f"cannot read {path}: {exc.strerror or exc}") from exc
    except yaml.YAMLError as exc:
        raise DriverTransformError(f"{path} is not YAML: {yaml_problem(exc)}") from exc
    if not isinstance(document, dict):
        raise DriverTransformError(f"{path} must be a mapping of {', '.join(FILE_KEYS)}")
    unknown = sorted(str(k) for k in document if k not in FILE_KEYS)
    if unknown:
        raise DriverTransformError(
            f"{path}: unknown key {', '.join(map(repr, unknown))} (the keys are {', '.join(FILE_KEYS)})"
        )
    frames = [document.get(key) for key in ("frame_id", "child_frame_id")]
    for key, frame in zip(("frame_id", "child_frame_id"), frames, strict=True):
        if frame is not None and not isinstance(frame, str):
            raise DriverTransformError(f"{path}: {key} must be a frame name, got {shown(frame)}")
    if ("matrix" in document) == ("translation" in document or "rotation" in document):
        raise DriverTransformError(f"{path} must have either matrix, or translation and rotation")
    if "matrix" in document:
        T = rigid(_numbers(document["matrix"], (4, 4), f"{path}: matrix"), f"{path}: matrix")
    else:
        xyz = _vector(document.get("translation"), "xyz", f"{path}: translation")
        q = _vector(document.get("rotation"), "xyzw", f"{path}: rotation")
        T = from_xyz_quaternion(xyz, q, str(path))
    return DriverTransform(T, frames[0], frames[1], f"from {path}")


def base_to_root(
    position_m: Any, quaternion_wxyz: Any, T_root_optical: np.ndarray
) -> tuple[list[float], list[float]]:
    """``T_base_root = T_base_cam T_root_optical^-1`` for the calibration ``T_base_cam`` (its
    position and quaternion w, x, y, z): the root frame's position and quaternion (w, x, y, z)."""
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = R_from_quaternion(quaternion_wxyz)
    T_base_cam[:3, 3] = np.asarray(position_m, dtype=float)
    R, t = T_root_optical[:3, :3], T_root_optical[:3, 3]
    T_optical_root = np.eye(4)
    T_optical_root[:3, :3], T_optical_root[:3, 3] = R.T, -R.T @ t
    T_base_root = T_base_cam @ T_optical_root
    return T_base_root[:3, 3].tolist(), quaternion_from_R(T_base_root[:3, :3]).tolist()


def _numbers(value: Any, shape: tuple[int, int], what: str) -> np.ndarray:
    """``value`` as ``shape`` numbers: a list of ``shape[0]`` lists of ``shape[1]`` (one list for
    a single row), else DriverTransformError."""
    rows = value if shape[0] > 1 else [value]
    fits = isinstance(value, list) and len(rows) == shape[0]
    fits = fits and all(isinstance(row, list) and len(row) == shape[1] for row in rows)
    values = [number(v) for row in rows for v in row] if fits else [None]
    if any(v is None for v in values):
        size = " x ".join(map(str, shape)) if shape[0] > 1 else str(shape[1])
        raise DriverTransformError(f"{what} must be {size} numbers, got {shown(value)}")
    return np.reshape([float(v) for v in values if v is not None], shape)


def _vector(value: Any, keys: str, what: str) -> np.ndarray:
    """A list of len(keys) numbers, or a mapping with exactly ``keys`` (geometry_msgs' fields)."""
    if isinstance(value, Mapping):
        if sorted(map(str, value)) != sorted(keys):
            raise DriverTransformError(
                f"{what} must have the keys {', '.join(keys)}, got {', '.join(map(str, value))}"
            )
        value = [value[k] for k in keys]
    return _numbers(value, (1, len(keys)), f"{what} ({', '.join(keys)})")[0]
