"""A fitted ``T_base_cam`` in the forms ROS cells read: easy_handeye2's calibration file and the
arguments of ``ros2 run tf2_ros static_transform_publisher``.

Both publish the same transform: parent ``robot_base_frame``, child ``tracking_base_frame``, i.e.
the camera's pose in the robot base frame (``T_base_cam``: p_base = R p_cam + t). Frames:

* the base is the UR controller's DH base frame, which ur_description calls ``base`` (its
  ``base_link`` is turned 180 degrees about z from it), hence the default ``base``;
* the camera frame has OpenCV's axes (x right, y down, z forward), which is ROS's optical-frame
  convention (REP 103), hence a ``..._optical_frame`` as the default tracking base.

Where the camera's driver publishes the optical frame below a root frame of its own (realsense-ros's
``camera_link``), :func:`calibration_export` given the driver's transform exports ``base -> root``
instead (services/calibration/camera_root.py says why).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import yaml

if TYPE_CHECKING:  # imported where used: `handeye export --help` reads DEFAULT_FRAMES, not scipy's
    from services.calibration.camera_root import DriverTransform

# A tf2 frame id: names of letters, digits and underscores, not starting with a digit, optionally
# joined by "/" (a namespace); no leading "/" (tf2 in ROS 2 refuses one). Both patterns are public
# for the API's OpenAPI, which states them for its query parameters.
FRAME_PATTERN = r"[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*"
NAME_PATTERN = r"[A-Za-z0-9_][A-Za-z0-9_.-]*"
_FRAME_RE = re.compile(FRAME_PATTERN)
_NAME_RE = re.compile(NAME_PATTERN)
MAX_NAME_LENGTH = 255


# The frames an export names unless told others: ur_description's base and flange, realsense-ros's
# colour optical frame (its default camera_name), and what handeye drive's camera tracks.
DEFAULT_FRAMES = {
    "robot_base_frame": "base",
    "robot_effector_frame": "tool0",
    "tracking_base_frame": "camera_color_optical_frame",
    "tracking_marker_frame": "needle_tip",
}


def frame_name_problem(name: str) -> str | None:
    """Why ``name`` is not a usable ROS frame id, or None."""
    if len(name) > MAX_NAME_LENGTH:
        return f"a frame name has at most {MAX_NAME_LENGTH} characters, got {len(name)}"
    if _FRAME_RE.fullmatch(name):
        return None
    return (
        f"{name!r} is not a ROS frame name: letters, digits and underscores, not starting with a "
        "digit, optionally namespaced with '/' (e.g. ur/base), with no leading '/' (tf2 in ROS 2 "
        "refuses it) and no spaces"
    )


def calibration_name_problem(name: str) -> str | None:
    """Why ``name`` cannot name an easy_handeye2 calibration (it becomes ``<name>.calib``), or None."""
    if len(name) > MAX_NAME_LENGTH:
        return f"a calibration name has at most {MAX_NAME_LENGTH} characters, got {len(name)}"
    if _NAME_RE.fullmatch(name):
        return None
    return (
        f"{name!r} cannot name a calibration file: up to {MAX_NAME_LENGTH} letters, digits, '_', "
        "'-' and '.', not starting with '-' or '.'"
    )


def _xyzw(quaternion_wxyz) -> list[float]:
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    return [x, y, z, w]


def easy_handeye_yaml(
    position_m,
    quaternion_wxyz,
    *,
    name: str,
    robot_base_frame: str,
    robot_effector_frame: str,
    tracking_base_frame: str,
    tracking_marker_frame: str,
    comment: str = "",
    optical_frame: str | None = None,
) -> str:
    """The YAML easy_handeye2 saves for an eye-on-base calibration (``~/.ros2/easy_handeye2/
    calibrations/<name>.calib``), which its ``publish.launch.py name:=<name>`` publishes.

    Its keys are those of easy_handeye2_msgs/HandeyeCalibration: ``parameters`` (the
    HandeyeCalibrationParameters message) and ``transform`` (a geometry_msgs/Transform). The
    effector and marker frames are not part of an eye-on-base transform; they are recorded because
    the message has them. ``optical_frame``: the transform is to the camera driver's root frame
    (``tracking_base_frame``), and this is the optical frame the driver puts below it.
    """
    x, y, z, w = _xyzw(quaternion_wxyz)
    tx, ty, tz = (float(v) for v in position_m)
    document = {
        "parameters": {
            "name": name,
            "calibration_type": "eye_on_base",
            "robot_base_frame": robot_base_frame,
            "robot_effector_frame": robot_effector_frame,
            "tracking_base_frame": tracking_base_frame,
            "tracking_marker_frame": tracking_marker_frame,
            "freehand_robot_movement": False,
            "move_group_namespace": "/",
            "move_group": "manipulator",
        },
        "transform": {
            "translation": {"x": tx, "y": ty, "z": tz},
            "rotation": {"x": x, "y": y, "z": z, "w": w},
        },
    }
    header = [
        f"# transform: {robot_base_frame} -> {tracking_base_frame}, the camera's pose in the robot "
        "base frame (T_base_cam: p_base = R p_cam + t), metres; rotation a unit quaternion",
        f"# {tracking_base_frame} has OpenCV's camera axes (x right, y down, z forward), "
        "as a ROS optical frame",
    ]
    if optical_frame is not None:
        header = [
            f"# transform: {robot_base_frame} -> {tracking_base_frame}, the pose of the camera driver's "
            "root frame in the robot base frame, metres; rotation a unit quaternion",
            f"# {tracking_base_frame} -> {optical_frame} is the driver's own: through it, "
            f"{robot_base_frame} -> {optical_frame} is the calibration (T_base_cam: p_base = R p_cam + t, "
            "OpenCV's camera axes)",
        ]
    header += [f"# {line}" for line in comment.splitlines()]
    return "\n".join(header) + "\n" + yaml.safe_dump(document, sort_keys=False, default_flow_style=False)


def static_transform_publisher_args(
    position_m, quaternion_wxyz, *, frame_id: str, child_frame_id: str
) -> str:
    """The arguments of ``ros2 run tf2_ros static_transform_publisher`` (named form) publishing
    ``child_frame_id``'s pose in ``frame_id``; floats written to round-trip exactly."""
    x, y, z, w = _xyzw(quaternion_wxyz)
    tx, ty, tz = (float(v) for v in np.asarray(position_m, float))
    values = (("x", tx), ("y", ty), ("z", tz), ("qx", x), ("qy", y), ("qz", z), ("qw", w))
    named = " ".join(f"--{key} {value!r}" for key, value in values)
    return f"{named} --frame-id {frame_id} --child-frame-id {child_frame_id}\n"


# What calibration_export reads of a stored calibration: fields of GET /calibrations/{id}'s record.
RECORD_KEYS = (
    "id",
    "position_m",
    "quaternion_wxyz",
    "n_inliers",
    "n_samples",
    "residual_rms_mm",
    "rotation_sigma_deg",
    "translation_sigma_mm",
)


def calibration_export(
    format: Literal["easy_handeye", "ros2"],
    record: Mapping[str, Any],
    *,
    name: str,
    robot_base_frame: str,
    robot_effector_frame: str,
    tracking_base_frame: str,
    tracking_marker_frame: str,
    driver: DriverTransform | None = None,
) -> str:
    """A stored calibration (``record``: :data:`RECORD_KEYS`) as easy_handeye2's file or
    static_transform_publisher's arguments, publishing ``robot_base_frame -> tracking_base_frame``;
    with ``driver`` (its frames named: :meth:`DriverTransform.named`), ``robot_base_frame ->
    driver.root_frame`` instead, the calibration composed with the driver's transform."""
    position_m, quaternion_wxyz, child = record["position_m"], record["quaternion_wxyz"], tracking_base_frame
    if driver is not None:
        from services.calibration.camera_root import base_to_root

        assert driver.root_frame is not None, "the driver's frames are named first"
        position_m, quaternion_wxyz = base_to_root(position_m, quaternion_wxyz, driver.T_root_optical)
        child = driver.root_frame
    if format == "ros2":
        return static_transform_publisher_args(
            position_m, quaternion_wxyz, frame_id=robot_base_frame, child_frame_id=child
        )
    sigma = (
        f"sigmas (bootstrap): rotation {record['rotation_sigma_deg']:.4g} deg, camera position "
        f"{record['translation_sigma_mm']:.4g} mm"
        if record["rotation_sigma_deg"] is not None
        else "sigmas: none (too few inliers for a bootstrap)"
    )
    comment = (
        f"handeye-rl calibration {record['id']}: {record['n_inliers']} of {record['n_samples']} samples "
        f"kept, residual RMS {record['residual_rms_mm']:.3g} mm, {sigma}"
    )
    if driver is not None:
        numbers = " ".join(repr(v) for v in driver.xyz_quaternion())
        comment += f"\n{child} -> {tracking_base_frame} (x y z qx qy qz qw), {driver.source}: {numbers}"
    return easy_handeye_yaml(
        position_m,
        quaternion_wxyz,
        name=name,
        robot_base_frame=robot_base_frame,
        robot_effector_frame=robot_effector_frame,
        tracking_base_frame=child,
        tracking_marker_frame=tracking_marker_frame,
        comment=comment,
        optical_frame=tracking_base_frame if driver is not None else None,
    )
