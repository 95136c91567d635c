"""A camera's intrinsics: the pinhole matrix, the lens distortion and the image size.

Two file formats, both YAML, read by one loader:

- OpenCV's FileStorage (``%YAML:1.0``, ``camera_matrix`` and ``distortion_coefficients`` as
  ``!!opencv-matrix``, ``image_width``, ``image_height``), as ``cv2.FileStorage`` and OpenCV's
  calibration samples write it;
- ROS ``camera_info`` (``camera_calibration_parsers``: ``camera_matrix``, ``distortion_model``,
  ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix`` with
  rows/cols/data), as ``camera_calibration`` saves it and ``camera_info_manager`` reads it.

Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), u right, v down.
Distortion is OpenCV's vector (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]]): ROS's
``plumb_bob`` is its first five, ``rational_polynomial`` its first eight.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml
from numpy.typing import ArrayLike

from services.file_values import number, shown
from services.yaml_errors import yaml_problem

IntrinsicsFormat = Literal["opencv", "ros"]
_DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)
_ROS_MODEL = {5: "plumb_bob", 8: "rational_polynomial"}
# Undistortion is iterative for a real lens; this many steps reach 1e-12 on any lens a fit gives.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


class IntrinsicsError(ValueError):
    """An intrinsics file or matrix that cannot describe a camera; the message says what is wrong."""


# OpenCV's FileStorage writes a NaN as .Nan, which YAML 1.1 reads as a string (its own NaN is .nan,
# .NaN or .NAN; OpenCV's .Inf and -.Inf PyYAML reads as the floats they are): it is read as the NaN
# it stands for, and then refused as not finite, naming the matrix.
_OPENCV_NAN = ".Nan"


def _numbers(name: str, data: Any) -> np.ndarray:
    """A matrix's ``data``: a list of numbers; IntrinsicsError names the first entry that is not one."""
    if not isinstance(data, list):
        raise IntrinsicsError(f"{name} must be a list of numbers, got {shown(data)}")
    values = [math.nan if x == _OPENCV_NAN else number(x) for x in data]
    for i, x in enumerate(values):
        if x is None:
            raise IntrinsicsError(f"{name}[{i}] must be a number, got {shown(data[i])}")
    return np.array(values, float)


def _whole(name: str, value: Any) -> int:
    """A count (a matrix's rows or cols, the image's width or height): a whole number."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise IntrinsicsError(f"{name} must be a whole number, got {shown(value)}")
    return value


@dataclass(frozen=True)
class Intrinsics:
    """``camera_matrix`` (3x3, pixels), ``distortion`` (OpenCV's vector), ``width`` x ``height`` px."""

    camera_matrix: np.ndarray
    distortion: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.asarray(self.camera_matrix, float)
        D = np.asarray(self.distortion, float).ravel()
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise IntrinsicsError(f"camera_matrix must be 3x3 finite numbers, got {K.tolist()}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] or K[2, 0]:
            raise IntrinsicsError(
                "camera_matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                f"got {K.tolist()}"
            )
        if D.size not in _DISTORTION_LENGTHS or not np.all(np.isfinite(D)):
            raise IntrinsicsError(
                f"distortion must have {', '.join(map(str, _DISTORTION_LENGTHS))} finite coefficients "
                f"(OpenCV's order k1, k2, p1, p2, k3, ...), got {D.tolist()}"
            )
        if int(self.width) < 1 or int(self.height) < 1:
            raise IntrinsicsError(f"the image size must be positive, got {self.width} x {self.height}")
        object.__setattr__(self, "camera_matrix", K)
        object.__setattr__(self, "distortion", D)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def pinhole(
        cls, fx: float, fy: float, cx: float, cy: float, width: int, height: int, distortion: ArrayLike = ()
    ) -> Intrinsics:
        return cls(
            np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
            np.asarray(distortion, float),
            width,
            height,
        )

    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)``, as OpenCV takes an image size."""
        return self.width, self.height

    def project(self, p_cam_m: ArrayLike) -> np.ndarray:
        """Points (N, 3) in the camera frame (OpenCV axes, metres) to pixels (N, 2), lens included."""
        p = np.asarray(p_cam_m, float).reshape(-1, 3)
        uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.camera_matrix, self.distortion)
        return uv.reshape(-1, 2)

    def normalised(self, uv_px: ArrayLike) -> np.ndarray:
        """Pixels (N, 2) to undistorted normalised coordinates (N, 2): the ray (x, y, 1)."""
        uv = np.asarray(uv_px, float).reshape(-1, 1, 2)
        if not self.distortion.any():
            K = self.camera_matrix
            y = (uv[:, 0, 1] - K[1, 2]) / K[1, 1]
            x = (uv[:, 0, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
            return np.column_stack([x, y])
        xy = cv2.undistortPoints(uv, self.camera_matrix, self.distortion, criteria=_UNDISTORT_CRITERIA)
        return xy.reshape(-1, 2)

    # -- files ------------------------------------------------------------------------------------

    def save(
        self, path: str | Path, format: IntrinsicsFormat = "opencv", camera_name: str = "camera"
    ) -> None:
        """Write ``path`` as OpenCV FileStorage YAML or as ROS ``camera_info`` YAML."""
        path = Path(path)
        if format == "opencv":
            storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
            storage.write("image_width", self.width)
            storage.write("image_height", self.height)
            storage.write("camera_matrix", self.camera_matrix)
            storage.write("distortion_coefficients", self.distortion.reshape(1, -1))
            storage.release()
        elif format == "ros":
            path.write_text(yaml.safe_dump(self._ros_document(camera_name), sort_keys=False))
        else:
            raise IntrinsicsError(f"format must be 'opencv' or 'ros', got {format!r}")

    def _ros_document(self, camera_name: str) -> dict[str, Any]:
        D = self.distortion if self.distortion.size in _ROS_MODEL else np.resize(self.distortion, 5)
        if self.distortion.size not in _ROS_MODEL and self.distortion[5:].any():
            raise IntrinsicsError(
                f"ROS camera_info has plumb_bob (5) and rational_polynomial (8) distortion; these "
                f"{self.distortion.size} coefficients have no ROS form: save as opencv"
            )
        K = self.camera_matrix
        P = np.hstack([K, np.zeros((3, 1))])

        def matrix(m: np.ndarray) -> dict[str, Any]:
            m = np.atleast_2d(m)
            return {"rows": m.shape[0], "cols": m.shape[1], "data": [float(x) for x in m.ravel()]}

        return {
            "image_width": self.width,
            "image_height": self.height,
            "camera_name": camera_name,
            "camera_matrix": matrix(K),
            "distortion_model": _ROS_MODEL[D.size],
            "distortion_coefficients": matrix(D.reshape(1, -1)),
            "rectification_matrix": matrix(np.eye(3)),
            "projection_matrix": matrix(P),
        }

    @classmethod
    def load(cls, path: str | Path) -> Intrinsics:
        """Read either format (told apart by their keys). Raises IntrinsicsError naming the file."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise IntrinsicsError(f"cannot read intrinsics file {path}: {exc.strerror or exc}") from exc
        # OpenCV's header and matrix tags are not plain YAML; without them both formats are.
        plain = re.sub(r"^%YAML[: ]1\.\d+\s*\n(---\s*\n)?", "", text)
        plain = plain.replace("!!opencv-matrix", "")
        try:
            document = yaml.safe_load(plain)
        except yaml.YAMLError as exc:
            raise IntrinsicsError(f"{path} is not YAML: {yaml_problem(exc)}") from exc
        try:
            return cls._from_document(document)
        except IntrinsicsError as exc:
            raise IntrinsicsError(f"{path}: {exc}") from exc

    @classmethod
    def _from_document(cls, document: Any) -> Intrinsics:
        if not isinstance(document, dict):
            raise IntrinsicsError(
                "expected a mapping with camera_matrix, distortion_coefficients, image_width, image_height"
            )
        missing = [k for k in ("camera_matrix", "image_width", "image_height") if k not in document]
        if missing:
            raise IntrinsicsError(
                f"missing {', '.join(missing)} (OpenCV FileStorage or ROS camera_info YAML has "
                "camera_matrix, distortion_coefficients, image_width and image_height)"
            )

        def matrix(name: str) -> np.ndarray:
            value = document[name]
            if not isinstance(value, dict) or not {"rows", "cols", "data"} <= set(value):
                raise IntrinsicsError(f"{name} must have rows, cols and data")
            rows, cols = _whole(f"{name}.rows", value["rows"]), _whole(f"{name}.cols", value["cols"])
            data = _numbers(f"{name}.data", value["data"])
            if data.size != rows * cols:
                raise IntrinsicsError(f"{name}: {data.size} numbers for {rows} x {cols}")
            return data.reshape(rows, cols)

        distortion = (
            matrix("distortion_coefficients").ravel()
            if "distortion_coefficients" in document
            else np.zeros(0)
        )
        width, height = (_whole(name, document[name]) for name in ("image_width", "image_height"))
        return cls(matrix("camera_matrix"), distortion, width, height)
