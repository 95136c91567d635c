"""A RealSense's frames as realsense-ros publishes them, from the camera's factory extrinsics: the
transform from ``camera_link`` to ``camera_color_optical_frame``, for an export of ``base ->
camera_link`` that keeps the tf tree whole (services/calibration/camera_root.py).

realsense-ros (realsense2_camera's base_realsense_node.cpp) roots a camera's frames at its depth
stream: ``camera_link`` is the depth sensor's frame in ROS body axes (x forward, y left, z up).
It publishes ``camera_link -> camera_color_frame`` from the colour stream's extrinsics to the depth
stream (``get_extrinsics_to``: ``p_depth = R p_colour + t`` in optical axes, R column-major) turned
into body axes, and ``camera_color_frame -> camera_color_optical_frame`` as the fixed turn from body
to optical axes. Their product is ``T_link_optical = [R_BODY_OPTICAL, 0] T_depth_colour``.

It has not run on a real camera here: tests/services/cell/test_realsense_frames.py drives it
through a fake of pyrealsense2's config, pipeline profile, stream profiles and extrinsics.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from services.calibration.camera_root import DriverTransform, rigid
from services.cell.sources import import_pyrealsense2
from services.vision.frames import FrameError

log = logging.getLogger(__name__)

# realsense-ros's frames with its default camera_name ("camera"); another camera_name prefixes them.
ROOT_FRAME = "camera_link"
OPTICAL_FRAME = "camera_color_optical_frame"
# The optical axes (x right, y down, z forward) in ROS body axes: its columns are -y, -z and x
# (realsense-ros's quaternion_optical, setRPY(-pi/2, 0, -pi/2)).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def colour_optical_in_camera_link(
    serial: str | None = None, pipeline_factory: Callable[[], Any] | None = None
) -> DriverTransform:
    """``camera_link -> camera_color_optical_frame`` of the RealSense ``serial`` (None: the first
    found), from its factory extrinsics, without streaming (``config.resolve`` picks the device and
    its default colour and depth profiles, whose extrinsics are the sensors'). Its frames are left
    unnamed: they are realsense-ros's configuration (:data:`ROOT_FRAME` by default), not the
    camera's. FrameError when no such camera answers; ImportError without a loadable pyrealsense2."""
    rs = import_pyrealsense2("reading a RealSense's factory extrinsics")
    which = f"RealSense {serial}" if serial else "RealSense (first found)"
    config = rs.config()
    if serial:
        config.enable_device(serial)
    config.enable_stream(rs.stream.color)
    config.enable_stream(rs.stream.depth)
    try:
        profile = config.resolve(rs.pipeline_wrapper((pipeline_factory or rs.pipeline)()))
        colour, depth = profile.get_stream(rs.stream.color), profile.get_stream(rs.stream.depth)
        extrinsics = colour.get_extrinsics_to(depth)
        device = profile.get_device()
        model = device.get_info(rs.camera_info.name)
        number = device.get_info(rs.camera_info.serial_number)
    except RuntimeError as exc:  # librealsense: "No device connected", a serial not found
        raise FrameError(
            f"{which}: cannot read its factory extrinsics: {exc} (is it plugged in, and not streaming "
            "to another program?)"
        ) from exc
    T_depth_colour = np.eye(4)
    T_depth_colour[:3, :3] = np.reshape(np.asarray(extrinsics.rotation, float), (3, 3), order="F")
    T_depth_colour[:3, 3] = np.asarray(extrinsics.translation, float)
    T_depth_colour = rigid(T_depth_colour, f"{model} {number}'s colour-to-depth extrinsics")
    T_body_optical = np.eye(4)
    T_body_optical[:3, :3] = R_BODY_OPTICAL
    driver = DriverTransform(
        T_body_optical @ T_depth_colour,
        source=f"the factory extrinsics of {model} {number}, as realsense-ros publishes them",
    )
    log.info(
        "%s %s: colour-to-depth translation %s m; camera_link -> colour optical frame (x y z qx qy qz qw) %s",
        model,
        number,
        T_depth_colour[:3, 3].tolist(),
        driver.xyz_quaternion(),
    )
    return driver
