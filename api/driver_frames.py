"""The query parameters of a calibration's ROS export that name the camera driver's own frames
(``GET /calibrations/{id}?camera_root_frame=&root_to_optical=``): what they say, and their check
(services/calibration/camera_root.py says why a driver's frames matter)."""

from __future__ import annotations

from fastapi import Query

from api.errors import invalid
from services.calibration import camera_root

CAMERA_ROOT_FRAME = (
    "export robot_base_frame -> this frame, the root of the camera driver's own frames (realsense-ros: "
    "camera_link), not -> tracking_base_frame, which the driver has given a parent; needs root_to_optical"
)
ROOT_TO_OPTICAL = Query(
    description="tracking_base_frame's pose in camera_root_frame as the driver publishes it (ros2 run "
    f"tf2_ros tf2_echo camera_link camera_color_optical_frame): {camera_root.NUMBER_FORMS}",
    max_length=1000,
)


def driver_transform(
    root: str | None, numbers: str | None, optical: str
) -> camera_root.DriverTransform | None:
    """The driver's transform from ``root`` to ``optical`` that ``numbers`` give (None when neither
    is given: the export is to tracking_base_frame), else a 422 on the parameter at fault."""
    if root is None and numbers is None:
        return None
    if numbers is None:
        raise invalid(
            ("query", "root_to_optical"), "camera_root_frame needs root_to_optical, the driver's transform"
        )
    if root is None:
        raise invalid(
            ("query", "camera_root_frame"), "root_to_optical needs camera_root_frame, the frame it is from"
        )
    field = "root_to_optical"
    try:
        T = camera_root.parse_numbers(numbers, field)
        field = "camera_root_frame"  # the numbers are a transform: what is left to refuse is the frame
        return camera_root.DriverTransform(T, source="given as root_to_optical").named(root, optical)
    except camera_root.DriverTransformError as exc:
        raise invalid(("query", field), str(exc)) from exc
