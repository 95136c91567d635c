"""A ``handeye drive --record`` file read back with mcap's own reader and held to what Foxglove
needs: the tests of drive recordings share these checks."""

from __future__ import annotations

import base64
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.reader import make_reader

from services.task.camera import R_from_quaternion
from tests.foxglove import assert_embedded_schemas_are_published, invalid_messages, strict_json

# Every topic a marker camera's recording has, with its schema; the point camera's has no image.
IMAGE_TOPICS = {
    "/camera/image": "foxglove.CompressedImage",
    "/camera/annotations": "foxglove.ImageAnnotations",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/camera/annotated": "foxglove.CompressedImage",
}
POINT_TOPICS = {
    "/tf": "foxglove.FrameTransform",
    "/markers": "foxglove.SceneUpdate",
    "/handeye/sighting": "handeye.Sighting",
    "/handeye/calibration": "handeye.CalibrationEstimate",
}
# The fields of a message that hold Foxglove times, besides its own timestamp: lists of stamped items.
_STAMPED_LISTS = ("entities", "deletions", "circles", "points", "texts")


@dataclass
class DriveRecording:
    """A recording as written: each topic's schema name, its messages ``(log_time, message)`` in
    log-time order, the schema errors of every message and the file's metadata."""

    schemas: dict[str, str]
    messages: dict[str, list[tuple[int, dict[str, Any]]]]
    invalid: Counter[str]
    metadata: dict[str, dict[str, str]]

    def at(self, topic: str, t_ns: int) -> list[dict[str, Any]]:
        return [m for t, m in self.messages[topic] if t == t_ns]

    def frames_at(self, t_ns: int) -> dict[str, tuple[str, np.ndarray]]:
        """The tf tree at ``t_ns`` as Foxglove builds it: each child's latest transform at or before
        then, as (parent, 4x4 T_parent_child)."""
        tree: dict[str, tuple[str, np.ndarray]] = {}
        for t, tf in self.messages["/tf"]:
            if t > t_ns:
                break
            r, p = tf["rotation"], tf["translation"]
            T = np.eye(4)
            T[:3, :3] = R_from_quaternion((r["w"], r["x"], r["y"], r["z"]))
            T[:3, 3] = [p[k] for k in "xyz"]
            tree[tf["child_frame_id"]] = (tf["parent_frame_id"], T)
        return tree


def read_drive_recording(path: Path) -> DriveRecording:
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and reader.get_header().library == "handeye-rl"
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert_embedded_schemas_are_published(summary.schemas.values())
        invalid = invalid_messages(reader.iter_messages())
        messages: dict[str, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
        for _, channel, message in reader.iter_messages(log_time_order=True):
            msg = strict_json(message.data)
            assert message.publish_time == message.log_time
            stamps = [msg["timestamp"]] if "timestamp" in msg else []
            stamps += [item["timestamp"] for key in _STAMPED_LISTS for item in msg.get(key, [])]
            # Foxglove's times: the message's own stamps are the instant it was logged at
            assert all(s["sec"] * 1_000_000_000 + s["nsec"] == message.log_time for s in stamps), (
                channel.topic
            )
            messages[channel.topic].append((message.log_time, msg))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return DriveRecording(schemas, dict(messages), invalid, metadata)


def T_in_base(tree: dict[str, tuple[str, np.ndarray]], frame: str) -> np.ndarray:
    """``T_base_frame`` through the tree's chain from ``frame`` up to ``base``; fails where the
    chain breaks off (a frame with no parent that is not ``base``) or loops."""
    T, seen = np.eye(4), [frame]
    while frame != "base":
        assert frame in tree, f"{' -> '.join(seen)}: no transform to {frame}'s parent, so no chain to base"
        frame, T_parent = tree[frame]
        assert frame not in seen, f"the tf tree loops: {' -> '.join([*seen, frame])}"
        seen.append(frame)
        T = T_parent @ T
    return T


def assert_opens_in_foxglove(recording: DriveRecording, images: bool, truth: bool) -> None:
    """0 schema errors; the topics and schemas a drive recording has; at every sighting the camera
    (and its truth, a simulation's), the tip and every marker seen chained to ``base``, and with
    ``images`` the image, its calibration and its annotations on the same frame and instant."""
    assert not recording.invalid, "\n".join(f"{n}x {e}" for e, n in sorted(recording.invalid.items()))
    assert recording.schemas == (IMAGE_TOPICS if images else {}) | POINT_TOPICS
    sightings = recording.messages["/handeye/sighting"]
    assert sightings, "no sighting was recorded"
    for t_ns, _ in sightings:
        tree = recording.frames_at(t_ns)
        frames = ["camera", "tip", *(["camera_truth"] if truth else [])]
        (scene,) = recording.at("/markers", t_ns)
        markers = [e["frame_id"] for e in scene["entities"] if e["frame_id"].startswith("marker_")]
        assert images or not markers  # the point camera sees no markers
        for frame in frames + markers:
            T_in_base(tree, frame)
        if images:
            image, calibration = (
                recording.at("/camera/image", t_ns),
                recording.at("/camera/calibration", t_ns),
            )
            assert len(image) == len(calibration) == len(recording.at("/camera/annotations", t_ns)) == 1
            assert image[0]["frame_id"] == calibration[0]["frame_id"] == "camera"


def decoded(image_message: dict[str, Any]) -> np.ndarray:
    """A ``foxglove.CompressedImage``'s pixels (BGR)."""
    assert image_message["format"] == "jpeg"
    data = np.frombuffer(base64.b64decode(image_message["data"]), np.uint8)
    frame = cv2.imdecode(data, cv2.IMREAD_COLOR)
    assert frame is not None, "the image does not decode"
    return frame


def flange_and_sighting(recording: DriveRecording) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """Each sighting with the ``base -> flange`` recorded at its instant."""
    pairs = []
    for t_ns, sighting in recording.messages["/handeye/sighting"]:
        (flange,) = [tf for tf in recording.at("/tf", t_ns) if tf["child_frame_id"] == "flange"]
        pairs.append((flange, sighting))
    return pairs
