"""The eye-to-hand camera: its pose in the robot base frame and what it measures.

The camera frame uses OpenCV's optical axes (x right, y down, z forward). A pose is the camera's
position in the base frame and the quaternion (w, x, y, z) of ``R_base_cam``, whose columns are the
camera axes expressed in the base frame. MuJoCo's cameras look along -z with y up; the one
conversion between the two conventions is :func:`R_mujoco_from_opencv`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

# MuJoCo camera axes expressed in OpenCV camera axes: x stays, y and z flip.
_R_CV_MJ = np.diag([1.0, -1.0, -1.0])


def R_from_quaternion(quaternion_wxyz) -> np.ndarray:
    return Rotation.from_quat(np.asarray(quaternion_wxyz, dtype=float), scalar_first=True).as_matrix()


def quaternion_from_R(R: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    return q if q[0] >= 0 else -q


def look_at(eye_base_m, target_base_m, up_base=(0.0, 0.0, 1.0), roll_deg: float = 0.0) -> np.ndarray:
    """``R_base_cam`` of an OpenCV camera at ``eye`` whose optical axis points at ``target``.

    ``roll_deg`` turns the camera about its optical axis, as a bracket mounted off-level would.
    """
    z = np.asarray(target_base_m, float) - np.asarray(eye_base_m, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, -np.asarray(up_base, float))  # image x to the right when y points down
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    return R @ Rotation.from_euler("z", roll_deg, degrees=True).as_matrix()


def R_mujoco_from_opencv(R_base_cam: np.ndarray) -> np.ndarray:
    """Orientation of the equivalent MuJoCo camera (looks along -z, y up)."""
    return R_base_cam @ _R_CV_MJ


@dataclass(frozen=True)
class CameraPose:
    position_m: np.ndarray
    R_base_cam: np.ndarray

    @classmethod
    def from_quaternion(cls, position_m, quaternion_wxyz) -> CameraPose:
        return cls(np.asarray(position_m, dtype=float), R_from_quaternion(quaternion_wxyz))

    @property
    def T_base_cam(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R_base_cam
        T[:3, 3] = self.position_m
        return T

    def to_camera(self, p_base_m: ArrayLike) -> np.ndarray:
        """A base-frame point as the camera sees it (camera frame, metres)."""
        return self.R_base_cam.T @ (np.asarray(p_base_m, float) - self.position_m)

    def to_base(self, p_cam_m: ArrayLike) -> np.ndarray:
        return self.R_base_cam @ np.asarray(p_cam_m, float) + self.position_m

    def moved(self, rotation_deg, offset_m) -> CameraPose:
        """This camera turned by ``rotation_deg``, extrinsic x-y-z Euler angles about its own
        (unmoved) axes, i.e. ``R_base_cam @ Rz @ Ry @ Rx``, and shifted by ``offset_m`` along the
        base axes."""
        turn = Rotation.from_euler("xyz", np.asarray(rotation_deg, float), degrees=True).as_matrix()
        return CameraPose(self.position_m + np.asarray(offset_m, float), self.R_base_cam @ turn)

    def offset_from(self, nominal: CameraPose) -> tuple[np.ndarray, np.ndarray]:
        """``(rotation_deg, offset_m)`` with ``nominal.moved(rotation_deg, offset_m) == self``."""
        turn = nominal.R_base_cam.T @ self.R_base_cam
        rotation_deg = Rotation.from_matrix(turn).as_euler("xyz", degrees=True)
        return rotation_deg, self.position_m - nominal.position_m


def seen_point_noise(
    standard_normal: np.ndarray, p_cam_m: np.ndarray, across_m: float, along_m: float
) -> np.ndarray:
    """A seen point's error (..., 3), camera frame, from standard normal draws of the same shape:
    ``across_m`` per axis across the line of sight to ``p_cam_m`` and ``along_m`` along it (one
    camera and markers see depth about ten times worse than across). With both equal it is
    ``across_m * standard_normal`` exactly, the isotropic camera of a plain ``noise_mm``."""
    g = np.asarray(standard_normal, float)
    if along_m == across_m:
        return across_m * g
    u = np.asarray(p_cam_m, float)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    return across_m * g + (along_m - across_m) * np.sum(u * g, axis=-1, keepdims=True) * u
