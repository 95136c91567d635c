"""What a robot cell must offer ``handeye drive``: a robot that reports its joints and moves to
joint goals, and a camera that sees the target and the needle tip.

An integrator wires a real UR10 and camera to these two protocols (docs/robot.md shows the RTDE
calls); :mod:`services.cell.simulated` is the implementation in this project. The service never
learns where the camera stands: everything a cell reports is what its controller and its camera
measure, in their own frames.

Frames and units, the same as the API's: joints in radians in the UR controller's convention
(published DH, as ``getActualQ`` reports them), points seen by the camera in the camera frame with
OpenCV's axes (x right, y down, z forward), metres.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from services.vision.sighting import NotSeen, Sighting

__all__ = ["Camera", "NotSeen", "Robot", "SightingCamera"]


@runtime_checkable
class Robot(Protocol):
    """A UR10 whose needle tip the policy drives.

    A real implementation must guarantee:

    - ``joints_rad`` answers the controller's *actual* joint angles (6,), radians, UR convention
      (not the commanded ones): the service computes the tip from them by forward kinematics, and
      a calibration pairs them with the camera's sighting of the tip.
    - ``movej`` returns only once the arm has settled at the goal (the controller reports the
      motion finished and the joints at rest), so the next sighting and joint reading describe one
      pose at rest. It must refuse (raise) rather than move somewhere other than asked, and it
      must enforce the cell's own speed limits: the service's goals are positions, not speeds.
      ``long_move`` marks a move the client planned beyond one policy step (back home, a touch
      through a calibration): a robot that refuses large single steps
      (:class:`services.cell.ur_rtde.URRTDERobot`'s 0.5 rad rule) lets those through.
    """

    def joints_rad(self) -> np.ndarray:
        """The actual joint angles (6,), radians, UR controller convention."""
        ...

    def movej(self, q_rad: np.ndarray, *, long_move: bool = False) -> None:
        """Move to joint goals ``q_rad`` (6,), radians, and block until the arm is at rest there."""
        ...


@runtime_checkable
class Camera(Protocol):
    """The eye-to-hand camera, fixed beside the robot, whose pose in the base frame is unknown.

    A real implementation must guarantee that ``see`` reports both points from one image (or one
    synchronised measurement) taken after the arm has settled, in metres, in the camera frame with
    OpenCV's axes. It must raise :class:`NotSeen` when it cannot see one of them (occluded, out of
    view) instead of reporting a stale point: the policy treats what it is given as the truth of
    this instant.
    """

    def see(self) -> tuple[np.ndarray, np.ndarray]:
        """``(target_cam_m (3,), tip_cam_m (3,))``: the target and the needle tip as seen now."""
        ...


@runtime_checkable
class SightingCamera(Camera, Protocol):
    """A camera that also says how well it saw: each point with its covariance, from frames it
    took for this sighting (:class:`services.cell.cameras.MarkerCamera` is one). ``handeye drive``
    sends those covariances with every step and calibration sample."""

    def sight(self, tool_rotation_base: np.ndarray | None = None, target_still: bool = False) -> Sighting:
        """Both points, their covariances and the frames they came from; raises NotSeen.
        ``tool_rotation_base`` (the tool's orientation in the base frame, from the joints) and
        ``target_still`` (the target has not moved since the previous sighting) are what the cell
        knows besides the image: a camera may use them, or not."""
        ...
