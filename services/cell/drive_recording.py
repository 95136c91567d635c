"""``handeye drive --record``: every sighting of a session as an MCAP file that opens in Foxglove.

Topics (JSON encoding, JSON-schema schemas):

- ``/camera/annotated`` (``foxglove.CompressedImage``, JPEG, frame ``camera``): the sighting's
  last frame with the markers, their axes, the target and the tip drawn on it
  (:mod:`services.vision.annotate`);
- ``/tf`` (``foxglove.FrameTransform``): ``base -> flange`` from the joints the sighting was taken at;
- ``/handeye/sighting`` (``handeye.Sighting``): the points and covariances sent to ``/act``, the
  joints, and what ``/act`` answered (``done``, the seen distance, the next goals).

Times are the wall clock's: a real cell's session is recorded as it happened.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.outputs.recording import (
    BASE_FRAME,
    CAMERA_FRAME,
    COMPRESSED_IMAGE_SCHEMA,
    FLANGE_FRAME,
    FRAME_TRANSFORM_SCHEMA,
    McapLog,
    compressed_image,
    frame_transform,
)
from services.robot.arms import UR10, Arm
from services.robot.kinematics import flange_pose
from services.task.camera import quaternion_from_R
from services.vision.annotate import annotate
from services.vision.intrinsics import Intrinsics
from services.vision.setup import MarkerSetup
from services.vision.sighting import Sighting

_NUMBERS = {"type": "array", "items": {"type": "number"}}
SIGHTING_SCHEMA: dict[str, Any] = {
    "title": "handeye.Sighting",
    "description": "One sighting of a handeye drive session (camera frame, OpenCV axes; metres, radians)",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "joints_rad": _NUMBERS,
        "target_cam_m": _NUMBERS,
        "tip_cam_m": _NUMBERS,
        "target_cov_cam_mm2": _NUMBERS,
        "tip_cov_cam_mm2": _NUMBERS,
        "target_markers": {"type": "array", "items": {"type": "integer"}},
        "tip_markers": {"type": "array", "items": {"type": "integer"}},
        "done": {"type": ["boolean", "null"]},
        "seen_distance_m": {"type": ["number", "null"]},
        "joint_goals_rad": {"type": ["array", "null"], "items": {"type": "number"}},
    },
}
SIGHTING_SCHEMA["required"] = list(SIGHTING_SCHEMA["properties"])
TOPICS = {
    "/camera/annotated": COMPRESSED_IMAGE_SCHEMA,
    "/tf": FRAME_TRANSFORM_SCHEMA,
    "/handeye/sighting": SIGHTING_SCHEMA,
}
_JPEG_QUALITY = 90


class DriveRecorder:
    """Writes ``path`` as the session goes; :meth:`close` finishes the file."""

    def __init__(
        self,
        path: str | Path,
        setup: MarkerSetup,
        intrinsics: Intrinsics,
        metadata: dict[str, Any],
        arm: Arm = UR10,
    ):
        self.path = Path(path)
        self._arm = arm  # the flange pose from the joints: the model's arm, as the service computes it
        self._file = self.path.open("wb")
        self._log = McapLog(self._file, TOPICS, metadata)
        self._setup = setup
        self._intrinsics = intrinsics
        self.sightings = 0

    def sighting(
        self,
        episode: int,
        step: int,
        joints_rad: np.ndarray,
        sighting: Sighting,
        answer: dict[str, Any] | None,
    ) -> None:
        t_ns = time.time_ns()
        ok, jpeg = cv2.imencode(
            ".jpg",
            annotate(sighting, self._setup, self._intrinsics),
            [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY],
        )
        if not ok:
            raise RuntimeError("OpenCV could not encode the annotated frame as JPEG")
        self._log.add("/camera/annotated", t_ns, compressed_image(t_ns, CAMERA_FRAME, jpeg.tobytes(), "jpeg"))
        T = flange_pose(joints_rad, self._arm)
        self._log.add(
            "/tf",
            t_ns,
            frame_transform(t_ns, BASE_FRAME, FLANGE_FRAME, T[:3, 3], quaternion_from_R(T[:3, :3])),
        )
        self._log.add(
            "/handeye/sighting",
            t_ns,
            {
                "episode": episode,
                "step": step,
                "joints_rad": [float(v) for v in joints_rad],
                "target_cam_m": sighting.target.p_cam_m.tolist(),
                "tip_cam_m": sighting.tip.p_cam_m.tolist(),
                "target_cov_cam_mm2": (sighting.target.cov_cam_m2 * 1e6).ravel().tolist(),
                "tip_cov_cam_mm2": (sighting.tip.cov_cam_m2 * 1e6).ravel().tolist(),
                "target_markers": list(sighting.target.marker_ids),
                "tip_markers": list(sighting.tip.marker_ids),
                "done": None if answer is None else bool(answer["done"]),
                "seen_distance_m": None if answer is None else float(answer["seen_distance_m"]),
                "joint_goals_rad": None if answer is None else list(answer["joint_goals_rad"]),
            },
        )
        self.sightings += 1

    def close(self) -> None:
        if not self._file.closed:
            self._log.finish()
            self._file.close()
