"""A RealSense's camera_link -> camera_color_optical_frame from its factory extrinsics
(services/cell/realsense_frames.py), against a fake of pyrealsense2's own interface (no camera here:
this has not run on a real RealSense), checked against realsense-ros's chain of two transforms
built the way its node builds them."""

from __future__ import annotations

import importlib.abc
import math
import sys
import types
from enum import Enum
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.calibration.camera_root import DriverTransformError
from services.cell.realsense_frames import colour_optical_in_camera_link
from services.vision.frames import FrameError

# A D435's colour sensor as its factory calibration might have it: 15 mm along the depth sensor's x,
# turned a fraction of a degree (p_depth = R p_colour + t, optical axes).
R_DEPTH_COLOUR = Rotation.from_euler("xyz", [0.4, -0.7, 0.25], degrees=True).as_matrix()
T_DEPTH_COLOUR_M = (0.01485, 0.00012, -0.00031)


class Stream(Enum):
    """pyrealsense2's ``stream`` (rs2_stream), the members used here."""

    depth = 1
    color = 2


# pyrealsense2's ``camera_info`` (rs2_camera_info), the members used here: an Enum member could not
# be called ``name``.
CAMERA_INFO = types.SimpleNamespace(
    name="RS2_CAMERA_INFO_NAME", serial_number="RS2_CAMERA_INFO_SERIAL_NUMBER"
)


def fake_pyrealsense2(
    rotation: np.ndarray = R_DEPTH_COLOUR,
    translation: tuple[float, float, float] = T_DEPTH_COLOUR_M,
    connected: bool = True,
) -> types.ModuleType:
    """A stand-in for ``pyrealsense2`` with the names its wrapper binds (librealsense
    ``wrappers/python``: ``config.enable_device``/``enable_stream(stream)``/``resolve(pipeline_wrapper)``,
    ``pipeline_profile.get_stream``/``get_device``, ``stream_profile.get_extrinsics_to``, the
    ``extrinsics`` struct's ``rotation`` (9 floats, column-major) and ``translation`` (metres),
    ``device.get_info(camera_info)``). ``resolve`` raises as librealsense does with no camera
    (``RuntimeError: No device connected``). Every call is in the module's ``log``."""
    rs = types.ModuleType("pyrealsense2")
    log: list[tuple[str, tuple[Any, ...]]] = []

    class extrinsics:
        def __init__(self, R: np.ndarray, t: Any) -> None:
            self.rotation = [float(v) for v in np.asarray(R, np.float32).ravel(order="F")]
            self.translation = [float(v) for v in np.asarray(t, np.float32)]

    class stream_profile:
        def __init__(self, kind: Stream) -> None:
            self.kind = kind

        def get_extrinsics_to(self, to: stream_profile) -> extrinsics:
            log.append(("get_extrinsics_to", (self.kind, to.kind)))
            if (self.kind, to.kind) == (Stream.color, Stream.depth):
                return extrinsics(rotation, translation)
            R_inv = np.asarray(rotation).T
            return extrinsics(R_inv, -R_inv @ np.asarray(translation))

    class device:
        def get_info(self, info: str) -> str:
            return {CAMERA_INFO.name: "Intel RealSense D435", CAMERA_INFO.serial_number: "123456789012"}[info]

    class pipeline_profile:
        def get_stream(self, stream_type: Stream, stream_index: int = -1) -> stream_profile:
            return stream_profile(stream_type)

        def get_device(self) -> device:
            return device()

    class pipeline:
        pass

    class pipeline_wrapper:
        def __init__(self, p: pipeline) -> None:
            assert isinstance(p, pipeline)

    class config:
        def enable_device(self, serial: str) -> None:
            log.append(("enable_device", (serial,)))

        def enable_stream(self, stream_type: Stream) -> None:
            log.append(("enable_stream", (stream_type,)))

        def resolve(self, wrapper: pipeline_wrapper) -> pipeline_profile:
            assert isinstance(wrapper, pipeline_wrapper)
            if not connected:
                raise RuntimeError("No device connected")
            return pipeline_profile()

    for name, value in {
        "stream": Stream,
        "camera_info": CAMERA_INFO,
        "config": config,
        "pipeline": pipeline,
        "pipeline_wrapper": pipeline_wrapper,
        "extrinsics": extrinsics,
        "log": log,
    }.items():
        setattr(rs, name, value)
    return rs


def realsense_ros_chain(rotation: np.ndarray, translation: Any) -> np.ndarray:
    """camera_link -> camera_color_frame -> camera_color_optical_frame as realsense-ros's
    calcAndPublishStaticTransform builds it from the colour-to-depth extrinsics: the rotation's
    quaternion conjugated by quaternion_optical (setRPY(-pi/2, 0, -pi/2)), the translation sent as
    (z, -x, -y), then quaternion_optical alone."""
    q_optical = Rotation.from_euler("xyz", [-math.pi / 2, 0, -math.pi / 2])  # tf2's setRPY order
    link_frame = np.eye(4)
    link_frame[:3, :3] = (q_optical * Rotation.from_matrix(rotation) * q_optical.inv()).as_matrix()
    x, y, z = translation
    link_frame[:3, 3] = (z, -x, -y)
    frame_optical = np.eye(4)
    frame_optical[:3, :3] = q_optical.as_matrix()
    return link_frame @ frame_optical


def test_the_transform_is_realsense_ros_chain_of_the_factory_extrinsics(monkeypatch):
    rs = fake_pyrealsense2()
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    driver = colour_optical_in_camera_link("123456789012")
    expected = realsense_ros_chain(R_DEPTH_COLOUR, T_DEPTH_COLOUR_M)
    assert np.abs(driver.T_root_optical - expected).max() < 1e-6  # the extrinsics are float32
    R = driver.T_root_optical[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12  # made exactly rigid
    assert driver.root_frame is None and driver.optical_frame is None  # realsense-ros's to name
    assert "Intel RealSense D435 123456789012" in driver.source
    assert ("enable_device", ("123456789012",)) in rs.log
    assert ("get_extrinsics_to", (Stream.color, Stream.depth)) in rs.log
    # Read the wrong way round (row-major), the rotation would be its inverse: far from this one.
    wrong = realsense_ros_chain(R_DEPTH_COLOUR.T, T_DEPTH_COLOUR_M)
    assert np.abs(wrong - expected).max() > 1e-2


def test_the_optical_axes_are_the_colour_sensors_in_body_axes(monkeypatch):
    """With the sensors aligned, camera_link's x (forward) is the optical z, its y (left) -x."""
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_pyrealsense2(np.eye(3), (0.015, 0, 0)))
    T = colour_optical_in_camera_link().T_root_optical
    assert np.allclose(T[:3, :3] @ [0, 0, 1], [1, 0, 0]) and np.allclose(T[:3, :3] @ [1, 0, 0], [0, -1, 0])
    assert np.allclose(T[:3, 3], [0, -0.015, 0], atol=1e-9)  # 15 mm to the right of the depth sensor


def test_no_camera_and_bad_extrinsics_are_one_line_errors(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_pyrealsense2(connected=False))
    with pytest.raises(
        FrameError, match=r"^RealSense 42: cannot read its factory extrinsics: No device connected"
    ):
        colour_optical_in_camera_link("42")
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_pyrealsense2(rotation=np.diag([1.0, 1.0, 1.1])))
    with pytest.raises(DriverTransformError, match="colour-to-depth extrinsics is not rigid"):
        colour_optical_in_camera_link()


class BrokenLibrary(importlib.abc.MetaPathFinder):
    """pyrealsense2 installed, librealsense's libusb not: the import fails as it does then."""

    def find_spec(self, name: str, path: Any, target: Any = None) -> None:
        if name == "pyrealsense2":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return None


def break_pyrealsense2(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make ``import pyrealsense2`` fail as it does without libusb."""
    monkeypatch.delitem(sys.modules, "pyrealsense2", raising=False)
    monkeypatch.setattr(sys, "meta_path", [BrokenLibrary(), *sys.meta_path])


def test_a_missing_libusb_is_shown_with_what_to_do(monkeypatch):
    break_pyrealsense2(monkeypatch)
    with pytest.raises(ImportError) as failed:
        colour_optical_in_camera_link()
    message = str(failed.value)
    assert (
        "pyrealsense2 is installed but does not load: libusb-1.0.so.0: cannot open shared object file"
        in message
    )
    assert "apt install libusb-1.0-0" in message and "udev rules" in message and "pip install" not in message
