"""A job's evaluation episodes as one MCAP file that opens in Foxglove.

Topics (JSON encoding, JSON-schema schemas):

- ``/tf`` (``foxglove.FrameTransform``): ``base → flange`` at every step (forward kinematics of the
  joints), ``flange → tip`` (the needle) and ``base → camera`` (the true camera pose) per episode.
- ``/markers`` (``foxglove.SceneUpdate``): the target and the needle tip as spheres in ``base``.
- ``/handeye/step`` (``handeye.Step``): joints, action, reward, TTD, tip and target at every step.
- ``/handeye/episode`` (``handeye.Episode``): each episode's outcome.

The simulator has no wall clock worth keeping, so time is notional: STEP_S per step, episodes one
after another with a gap of one step.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, BinaryIO

from mcap.writer import Writer

from services.outputs.foxglove_messages import frame_transform, scene_entity, sphere
from services.outputs.foxglove_schemas import (
    BOOLEAN,
    FRAME_TRANSFORM_SCHEMA,
    NUMBER,
    NUMBERS,
    SCENE_UPDATE_SCHEMA,
    object_schema,
)
from services.outputs.jsonable import json_default
from services.robot.arms import UR10, Arm
from services.robot.kinematics import TOOL_OFFSET_M, flange_pose
from services.task.camera import CameraPose, quaternion_from_R

STEP_S = 0.1
BASE_FRAME, FLANGE_FRAME, TIP_FRAME, CAMERA_FRAME = "base", "flange", "tip", "camera"
TARGET_RADIUS_M, TIP_RADIUS_M = 0.01, 0.006

STEP_SCHEMA = object_schema(
    "handeye.Step",
    {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "joints_rad": NUMBERS,
        "action": NUMBERS,
        "reward": NUMBER,
        "ttd_m": NUMBER,
        "success": BOOLEAN,
        "tip_base_m": NUMBERS,
        "target_base_m": NUMBERS,
    },
    "One environment step of an evaluation episode (base frame, metres, radians)",
)
EPISODE_SCHEMA = object_schema(
    "handeye.Episode",
    {
        "episode": {"type": "integer"},
        "success": BOOLEAN,
        "final_error_m": NUMBER,
        "steps": {"type": "integer"},
        "return": NUMBER,
        "target_base_m": NUMBERS,
    },
    "Outcome of one evaluation episode",
)
TOPICS: dict[str, dict[str, Any]] = {
    "/tf": FRAME_TRANSFORM_SCHEMA,
    "/markers": SCENE_UPDATE_SCHEMA,
    "/handeye/step": STEP_SCHEMA,
    "/handeye/episode": EPISODE_SCHEMA,
}


def _sphere(t_ns: int, name: str, p, radius_m: float, rgba) -> dict[str, Any]:
    entity = scene_entity(t_ns, BASE_FRAME, name, spheres=[sphere(p, radius_m, rgba)])
    return entity | {"frame_locked": False}  # in the fixed frame: nothing to follow


def _state_messages(t_ns: int, joints_rad, tip_base_m, target_base_m, arm: Arm) -> Iterable[tuple[str, dict]]:
    T_base_flange = flange_pose(joints_rad, arm)
    yield (
        "/tf",
        frame_transform(
            t_ns, BASE_FRAME, FLANGE_FRAME, T_base_flange[:3, 3], quaternion_from_R(T_base_flange[:3, :3])
        ),
    )
    yield (
        "/markers",
        {
            "deletions": [],
            "entities": [
                _sphere(t_ns, "target", target_base_m, TARGET_RADIUS_M, (0.9, 0.2, 0.2, 0.8)),
                _sphere(t_ns, "tip", tip_base_m, TIP_RADIUS_M, (0.2, 0.8, 0.3, 1.0)),
            ],
        },
    )


def _episode_messages(
    index: int, episode: Mapping[str, Any], camera: CameraPose, t0_ns: int, step_ns: int, arm: Arm
):
    identity = (1.0, 0.0, 0.0, 0.0)
    yield t0_ns, "/tf", frame_transform(t0_ns, FLANGE_FRAME, TIP_FRAME, TOOL_OFFSET_M, identity)
    yield (
        t0_ns,
        "/tf",
        frame_transform(
            t0_ns, BASE_FRAME, CAMERA_FRAME, camera.position_m, quaternion_from_R(camera.R_base_cam)
        ),
    )
    start = episode["start"]
    for topic, msg in _state_messages(
        t0_ns, start["joints_rad"], start["tip_base_m"], start["target_base_m"], arm
    ):
        yield t0_ns, topic, msg
    t_ns = t0_ns
    for k, step in enumerate(episode["trace"]):
        t_ns = t0_ns + (k + 1) * step_ns
        for topic, msg in _state_messages(
            t_ns, step["joints_rad"], step["tip_base_m"], step["target_base_m"], arm
        ):
            yield t_ns, topic, msg
        yield (
            t_ns,
            "/handeye/step",
            {
                "episode": index,
                "step": int(step["steps"]),
                "joints_rad": list(step["joints_rad"]),
                "action": list(step["action"]),
                "reward": float(step["reward"]),
                "ttd_m": float(step["ttd_m"]),
                "success": bool(step["success"]),
                "tip_base_m": list(step["tip_base_m"]),
                "target_base_m": list(step["target_base_m"]),
            },
        )
    yield (
        t_ns,
        "/handeye/episode",
        {
            "episode": index,
            "success": bool(episode["success"]),
            "final_error_m": float(episode["final_error_m"]),
            "steps": int(episode["steps"]),
            "return": float(episode["return"]),
            "target_base_m": list(episode["target_base_m"]),
        },
    )


class McapLog:
    """An MCAP file written as it goes: one JSON channel per topic, each with its JSON schema."""

    def __init__(self, stream: BinaryIO, topics: Mapping[str, dict[str, Any]], metadata: Mapping[str, Any]):
        self._writer = Writer(stream)
        self._writer.start(profile="", library="handeye-rl")
        self._channels = {}
        for topic, schema in topics.items():
            schema_id = self._writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_id
            )
        self._writer.add_metadata("handeye", {k: str(v) for k, v in metadata.items()})
        self._sequence = 0

    def add(self, topic: str, t_ns: int, message: Mapping[str, Any]) -> None:
        self._writer.add_message(
            channel_id=self._channels[topic],
            log_time=t_ns,
            publish_time=t_ns,
            data=json.dumps(message, default=json_default).encode(),
            sequence=self._sequence,
        )
        self._sequence += 1

    def finish(self) -> None:
        self._writer.finish()


def write_recording(
    episodes: Sequence[Mapping[str, Any]], camera: CameraPose, metadata: dict[str, str], arm: Arm = UR10
) -> bytes:
    """MCAP bytes for episodes from :func:`services.learning.episodes.run_episodes` with a ``trace``
    on ``arm`` (its flange pose from the joints)."""
    buffer = io.BytesIO()
    log = McapLog(buffer, TOPICS, metadata)
    step_ns = int(STEP_S * 1e9)
    t0_ns = 0
    for index, episode in enumerate(episodes):
        if episode.get("trace") is None:
            raise ValueError(f"episode {index} has no trace: run_episodes(..., keep_steps=N) keeps it")
        for t_ns, topic, msg in _episode_messages(index, episode, camera, t0_ns, step_ns, arm):
            log.add(topic, t_ns, msg)
        t0_ns += (len(episode["trace"]) + 2) * step_ns
    log.finish()
    return buffer.getvalue()
