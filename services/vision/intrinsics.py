"""A camera's intrinsics: the pinhole matrix, the lens distortion and the image size.

Two file formats, told apart by their keys:

- OpenCV's FileStorage, YAML (``%YAML:1.0`` or ``%YAML 1.2``) or XML: ``camera_matrix`` and
  ``distortion_coefficients`` as ``!!opencv-matrix`` (rows, cols, data) or 1-D
  ``!!opencv-nd-matrix`` (sizes, data), ``image_width``, ``image_height`` and, as OpenCV's
  calibration sample writes it, ``fisheye_model`` (0 or 1); read by ``cv2.FileStorage`` itself;
- ROS ``camera_info`` (``camera_calibration_parsers``: ``camera_matrix``, ``distortion_model``,
  ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix`` with
  rows/cols/data), plain YAML, as ``camera_calibration`` saves it and ``camera_info_manager`` reads it.

Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), u right, v down.
Two lens models, as ``image_geometry`` maps ROS's names onto OpenCV:

- ``pinhole``: OpenCV's vector (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]]), ROS's
  ``plumb_bob`` (its first five) and ``rational_polynomial`` (its first eight);
- ``fisheye``: OpenCV's ``cv2.fisheye`` model (k1, k2, k3, k4 of the equidistant projection),
  ROS's ``equidistant``.

Any other ``distortion_model`` is refused by name rather than read as plumb_bob.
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
LensModel = Literal["pinhole", "fisheye"]
_DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)
_FISHEYE_LENGTH = 4  # cv2.fisheye takes exactly k1..k4
# ROS's distortion_model names and the lens each is, as image_geometry reads them.
_ROS_LENS: dict[str, LensModel] = {
    "plumb_bob": "pinhole",
    "rational_polynomial": "pinhole",
    "equidistant": "fisheye",
}
# Undistortion is iterative for a real lens; this many steps reach 1e-12 on any lens a fit gives.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


class IntrinsicsError(ValueError):
    """An intrinsics file or matrix that cannot describe a camera; the message says what is wrong."""


# OpenCV's FileStorage writes a NaN as .Nan. cv2.FileStorage reads it as NaN; in a plain YAML file
# (OpenCV's numbers pasted into a ROS file) YAML 1.1 reads it as a string (its own NaN is .nan, .NaN
# or .NAN): it is read as the NaN it stands for. Either way it is then refused as not finite,
# naming the matrix.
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


def _check_fisheye(K: np.ndarray, D: np.ndarray) -> None:
    """cv2.fisheye's limits: exactly k1..k4, and no skew (its K's s is not read, so a file's s
    would be silently lost)."""
    if D.size != _FISHEYE_LENGTH:
        raise IntrinsicsError(
            f"a fisheye (equidistant) lens has 4 distortion coefficients k1, k2, k3, k4, got {D.size}"
        )
    if K[0, 1]:
        raise IntrinsicsError(f"a fisheye (equidistant) lens takes no skew: camera_matrix s is {K[0, 1]}")


@dataclass(frozen=True)
class Intrinsics:
    """``camera_matrix`` (3x3, pixels), ``distortion`` (the ``lens`` model's coefficients), ``width``
    x ``height`` px. ``lens``: ``pinhole`` (OpenCV's vector) or ``fisheye`` (``cv2.fisheye``'s)."""

    camera_matrix: np.ndarray
    distortion: np.ndarray
    width: int
    height: int
    lens: LensModel = "pinhole"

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
        if self.lens == "fisheye":
            _check_fisheye(K, D)
        elif self.lens != "pinhole":
            raise IntrinsicsError(f"lens must be 'pinhole' or 'fisheye', got {shown(self.lens)}")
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
        p = np.asarray(p_cam_m, float).reshape(-1, 1, 3)
        project = cv2.fisheye.projectPoints if self.lens == "fisheye" else cv2.projectPoints
        uv, _ = project(p, np.zeros(3), np.zeros(3), self.camera_matrix, self.distortion)
        return uv.reshape(-1, 2)

    def normalised(self, uv_px: ArrayLike) -> np.ndarray:
        """Pixels (N, 2) to undistorted normalised coordinates (N, 2): the ray (x, y, 1)."""
        uv = np.asarray(uv_px, float).reshape(-1, 1, 2)
        if self.lens == "fisheye":
            # Not the shortcut below even with k1..k4 all zero: the fisheye's r = theta is no pinhole.
            xy = cv2.fisheye.undistortPoints(
                uv, self.camera_matrix, self.distortion, criteria=_UNDISTORT_CRITERIA
            )
            return xy.reshape(-1, 2)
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
        """Write ``path`` as OpenCV FileStorage (XML if its name ends in ``.xml``, else YAML) or as
        ROS ``camera_info`` YAML."""
        path = Path(path)
        if format == "opencv":
            self._save_filestorage(path)
        elif format == "ros":
            path.write_text(yaml.safe_dump(self._ros_document(camera_name), sort_keys=False))
        else:
            raise IntrinsicsError(f"format must be 'opencv' or 'ros', got {format!r}")

    def _save_filestorage(self, path: Path) -> None:
        xml = path.suffix.lower() == ".xml"
        form = cv2.FILE_STORAGE_FORMAT_XML if xml else cv2.FILE_STORAGE_FORMAT_YAML
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | form)
        storage.write("image_width", self.width)
        storage.write("image_height", self.height)
        # OpenCV's calibration sample's own flag: it tells a fisheye's k1..k4 from a pinhole's k1, k2, p1, p2.
        storage.write("fisheye_model", int(self.lens == "fisheye"))
        storage.write("camera_matrix", self.camera_matrix)
        storage.write("distortion_coefficients", self.distortion.reshape(1, -1))
        storage.release()

    def _ros_distortion(self) -> tuple[str, np.ndarray]:
        """ROS's ``distortion_model`` and its coefficients. A pinhole vector of 5 or 8 is written as
        it is; 0 or 4 are padded with zeros to plumb_bob's 5 (OpenCV reads a short vector as these
        zeros, never as k1 again), 12 or 14 cut to 5 or 8 when the rest are zeros."""
        D = self.distortion
        if self.lens == "fisheye":
            return "equidistant", D
        count = D.size if D.size in (5, 8) else 5 if not D[5:].any() else 8
        if D[count:].any():
            raise IntrinsicsError(
                f"ROS camera_info has plumb_bob (5) and rational_polynomial (8) distortion; these "
                f"{D.size} coefficients have no ROS form: save as opencv"
            )
        padded = np.zeros(count)
        padded[: min(count, D.size)] = D[:count]
        return ("plumb_bob" if count == 5 else "rational_polynomial"), padded

    def _ros_document(self, camera_name: str) -> dict[str, Any]:
        model, D = self._ros_distortion()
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
            "distortion_model": model,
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
        except UnicodeDecodeError as exc:
            raise IntrinsicsError(f"{path} is not a text file: {exc.reason} at byte {exc.start}") from exc
        document = _filestorage_document(text, path) if _is_filestorage(text) else _yaml_document(text, path)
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
        distortion = (
            _matrix("distortion_coefficients", document["distortion_coefficients"]).ravel()
            if "distortion_coefficients" in document
            else np.zeros(0)
        )
        width, height = (_whole(name, document[name]) for name in ("image_width", "image_height"))
        return cls(
            _matrix("camera_matrix", document["camera_matrix"]), distortion, width, height, _lens(document)
        )


def _matrix(name: str, value: Any) -> np.ndarray:
    """A matrix as both formats write it: rows, cols and data (OpenCV's ``!!opencv-matrix``, ROS's
    matrices) or sizes and data (OpenCV's ``!!opencv-nd-matrix``, what it writes for a 1-D array)."""
    if (
        not isinstance(value, dict)
        or "data" not in value
        or not ({"rows", "cols"} <= set(value) or "sizes" in value)
    ):
        raise IntrinsicsError(f"{name} must have rows, cols and data (or an nd-matrix's sizes and data)")
    shape = _shape(name, value)
    data = _numbers(f"{name}.data", _entries(value["data"]))
    if data.size != math.prod(shape):
        raise IntrinsicsError(f"{name}: {data.size} numbers for {' x '.join(map(str, shape))}")
    return data.reshape(shape)


def _entries(value: Any) -> Any:
    """A sequence's entries as a list: FileStorage's XML gives an empty one as None and a one-entry
    one as the entry itself (a distortion of 0 coefficients, an nd-matrix's sizes)."""
    if value is None:
        return []
    return value if isinstance(value, list | dict) else [value]


def _shape(name: str, value: dict[str, Any]) -> tuple[int, ...]:
    if "rows" in value:
        return _whole(f"{name}.rows", value["rows"]), _whole(f"{name}.cols", value["cols"])
    sizes = _entries(value["sizes"])
    if not isinstance(sizes, list):
        raise IntrinsicsError(f"{name}.sizes must be a list of whole numbers, got {shown(sizes)}")
    return tuple(_whole(f"{name}.sizes[{i}]", size) for i, size in enumerate(sizes))


def _lens(document: dict[str, Any]) -> LensModel:
    """The lens a file describes: ROS's ``distortion_model``, else OpenCV's calibration sample's
    ``fisheye_model`` flag, else pinhole (what a file with neither has always meant). A model this
    reader does not know is refused: read as plumb_bob, its coefficients would mean another lens."""
    model, flag = document.get("distortion_model"), document.get("fisheye_model")
    if flag is not None and flag not in (0, 1):
        raise IntrinsicsError(f"fisheye_model must be 0 or 1, got {shown(flag)}")
    if model is None:
        return "fisheye" if flag else "pinhole"
    if not isinstance(model, str) or model not in _ROS_LENS:
        raise IntrinsicsError(
            f"distortion_model must be plumb_bob, rational_polynomial or equidistant (OpenCV's "
            f"fisheye), got {shown(model)}"
        )
    lens = _ROS_LENS[model]
    if flag is not None and (lens == "fisheye") != bool(flag):
        raise IntrinsicsError(f"distortion_model {model} and fisheye_model {flag} disagree")
    return lens


def _is_filestorage(text: str) -> bool:
    """OpenCV's FileStorage (its YAML header, XML, or its matrix tags, which plain YAML cannot read)."""
    return text.lstrip().startswith(("%YAML", "<")) or "!!opencv-" in text


def _filestorage_document(text: str, path: Path) -> Any:
    """``text`` read by ``cv2.FileStorage``, as the plain mapping PyYAML gives a ROS file."""
    storage = cv2.FileStorage()
    try:
        opened = storage.open(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except cv2.error as exc:
        raise IntrinsicsError(f"{path} is not OpenCV FileStorage: {_opencv_problem(exc)}") from exc
    if not opened:
        raise IntrinsicsError(f"{path} is not OpenCV FileStorage YAML or XML")
    try:
        return _node_value(storage.root())
    finally:
        storage.release()


def _node_value(node: cv2.FileNode) -> Any:
    """A FileStorage node as a plain value (mapping, list, int, float, str), so that one reader
    checks both formats' fields and names a bad one alike."""
    if node.isMap():
        return {key: _node_value(node.getNode(key)) for key in node.keys()}
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return None


def _opencv_problem(exc: cv2.error) -> str:
    """OpenCV's parse error in one line: "... in function '(3): Missing , between the elements'"
    becomes "line 3: Missing , between the elements"."""
    found = re.search(r"in function '\((\d+)\): (.*)'", str(exc))
    return f"line {found[1]}: {found[2]}" if found else str(exc).strip().splitlines()[-1]


def _yaml_document(text: str, path: Path) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise IntrinsicsError(f"{path} is not YAML: {yaml_problem(exc)}") from exc
