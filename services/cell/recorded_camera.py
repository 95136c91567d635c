"""A session's camera that records every sighting it makes, whoever asks for it: the episodes, a
planned calibration's moves and a check's, the moves through a calibration, the touches. So
``handeye drive --record`` records every mode with every camera without the loops knowing.

    with recording(path, cell, robot, arm, nominal_camera, noise_mm, metadata) as recorder:
        ...  # cell.camera is the recorded one here; recorder.phase says what the session does
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from services.cell.cameras import MarkerCamera
from services.cell.cells import DriveCell
from services.cell.drive_recording import DriveRecorder
from services.cell.protocol import Camera, Robot, SightingCamera
from services.robot.arms import Arm
from services.task.camera import CameraPose
from services.vision.sighting import Sighting


class SightingSink(Protocol):
    """Gets every sighting with the joints the robot reported when it was made (``sighting`` None:
    a camera that sees only the two points)."""

    def seen(
        self,
        joints_rad: np.ndarray,
        target_cam_m: np.ndarray,
        tip_cam_m: np.ndarray,
        sighting: Sighting | None,
    ) -> None: ...


class RecordedCamera:
    """A :class:`~services.cell.protocol.Camera` whose every ``see`` goes to ``sink``."""

    def __init__(self, camera: Camera, robot: Robot, sink: SightingSink):
        self.camera = camera
        self._robot = robot
        self._sink = sink

    def see(self) -> tuple[np.ndarray, np.ndarray]:
        target_cam_m, tip_cam_m = self.camera.see()
        self._sink.seen(np.asarray(self._robot.joints_rad(), float), target_cam_m, tip_cam_m, None)
        return target_cam_m, tip_cam_m


class RecordedSightingCamera(RecordedCamera):
    """A :class:`~services.cell.protocol.SightingCamera` whose every sighting goes to ``sink``."""

    camera: SightingCamera

    def __init__(self, camera: SightingCamera, robot: Robot, sink: SightingSink):
        super().__init__(camera, robot, sink)

    def sight(self, tool_rotation_base: np.ndarray | None = None, target_still: bool = False) -> Sighting:
        sighting = self.camera.sight(tool_rotation_base=tool_rotation_base, target_still=target_still)
        joints_rad = np.asarray(self._robot.joints_rad(), float)
        self._sink.seen(joints_rad, sighting.target.p_cam_m, sighting.tip.p_cam_m, sighting)
        return sighting

    def see(self) -> tuple[np.ndarray, np.ndarray]:
        sighting = self.sight()  # what a marker camera's own see() does, through the sink
        return sighting.target.p_cam_m, sighting.tip.p_cam_m


def recorded(camera: Camera, robot: Robot, sink: SightingSink) -> RecordedCamera:
    """``camera`` recording into ``sink``; a camera that sights stays one (the loops send its
    covariances by that)."""
    if isinstance(camera, SightingCamera):
        return RecordedSightingCamera(camera, robot, sink)
    return RecordedCamera(camera, robot, sink)


@contextmanager
def recording(
    path: Path | None,
    cell: DriveCell,
    robot: Robot,
    arm: Arm,
    prior_camera: CameraPose,
    noise_mm: float,
    metadata: dict[str, Any],
) -> Iterator[DriveRecorder | None]:
    """A :class:`DriveRecorder` on ``path`` (None: no recording, and the cell as it is) with the
    cell's camera recorded into it until the block ends; the file is finished then, whatever
    happened. ``prior_camera``: ``base -> camera`` until the session's samples fit one."""
    if path is None:
        yield None
        return
    camera = cell.camera
    marker = camera if isinstance(camera, MarkerCamera) else None
    recorder = DriveRecorder(
        path,
        None if marker is None else marker.setup,
        None if marker is None else marker.intrinsics,
        metadata,
        arm,
        prior_camera=prior_camera,
        true_camera=cell.true_camera(),
        noise_mm=noise_mm,
    )
    cell.camera = recorded(camera, robot, recorder)
    try:
        yield recorder
    finally:
        cell.camera = camera
        recorder.close()
