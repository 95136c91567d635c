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

import base64
import io
import json
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, BinaryIO

from mcap.writer import Writer

from services.outputs.jsonable import json_default
from services.robot.arms import UR10, Arm
from services.robot.kinematics import TOOL_OFFSET_M, flange_pose
from services.task.camera import CameraPose, quaternion_from_R

STEP_S = 0.1
BASE_FRAME, FLANGE_FRAME, TIP_FRAME, CAMERA_FRAME = "base", "flange", "tip", "camera"
TARGET_RADIUS_M, TIP_RADIUS_M = 0.01, 0.006

# The two Foxglove schemas below have the structure of Foxglove's published JSON schemas
# (foxglove-sdk, schemas/jsonschema/FrameTransform.json and SceneUpdate.json) without their
# descriptions: the same properties, types and bounds, and every field required but a time's sec
# and nsec. Foxglove reads messages on these schema names by that layout, so each message carries
# every field, an empty list for a primitive kind it does not draw.
# tests/services/outputs/test_recording.py holds these schemas and every recorded message to the
# published files.
_NUMBER, _BOOLEAN, _STRING = {"type": "number"}, {"type": "boolean"}, {"type": "string"}
_NSEC = {"type": "integer", "minimum": 0, "maximum": 999_999_999}


def _object(title: str, properties: dict[str, Any], description: str | None = None) -> dict[str, Any]:
    """An object schema of which every property is required."""
    schema: dict[str, Any] = {"title": title, "type": "object", "properties": properties}
    if description is not None:
        schema["description"] = description
    schema["required"] = list(properties)
    return schema


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def _enum(title: str, *names: str) -> dict[str, Any]:
    return {"title": title, "oneOf": [{"title": name, "const": i} for i, name in enumerate(names)]}


_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": _NSEC},
}
_DURATION = {"type": "object", "title": "duration", "properties": {"sec": {"type": "integer"}, "nsec": _NSEC}}
_VECTOR3 = _object("foxglove.Vector3", {k: _NUMBER for k in "xyz"})
_POINT3 = _object("foxglove.Point3", {k: _NUMBER for k in "xyz"})
_QUATERNION = _object("foxglove.Quaternion", {k: _NUMBER for k in "xyzw"})
_COLOR = _object("foxglove.Color", {k: _NUMBER for k in "rgba"})
_POSE = _object("foxglove.Pose", {"position": _VECTOR3, "orientation": _QUATERNION})
_INDICES = _array({"type": "integer", "minimum": 0})
# A scene entity's primitives, by the entity's field that lists them.
_PRIMITIVES = {
    "arrows": _object(
        "foxglove.ArrowPrimitive",
        {
            "pose": _POSE,
            "shaft_length": _NUMBER,
            "shaft_diameter": _NUMBER,
            "head_length": _NUMBER,
            "head_diameter": _NUMBER,
            "color": _COLOR,
        },
    ),
    "cubes": _object("foxglove.CubePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}),
    "spheres": _object("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}),
    "cylinders": _object(
        "foxglove.CylinderPrimitive",
        {"pose": _POSE, "size": _VECTOR3, "bottom_scale": _NUMBER, "top_scale": _NUMBER, "color": _COLOR},
    ),
    "lines": _object(
        "foxglove.LinePrimitive",
        {
            "type": _enum("foxglove.LineType", "LINE_STRIP", "LINE_LOOP", "LINE_LIST"),
            "pose": _POSE,
            "thickness": _NUMBER,
            "scale_invariant": _BOOLEAN,
            "points": _array(_POINT3),
            "color": _COLOR,
            "colors": _array(_COLOR),
            "indices": _INDICES,
        },
    ),
    "triangles": _object(
        "foxglove.TriangleListPrimitive",
        {
            "pose": _POSE,
            "points": _array(_POINT3),
            "color": _COLOR,
            "colors": _array(_COLOR),
            "indices": _INDICES,
        },
    ),
    "texts": _object(
        "foxglove.TextPrimitive",
        {
            "pose": _POSE,
            "billboard": _BOOLEAN,
            "font_size": _NUMBER,
            "scale_invariant": _BOOLEAN,
            "color": _COLOR,
            "text": _STRING,
        },
    ),
    "models": _object(
        "foxglove.ModelPrimitive",
        {
            "pose": _POSE,
            "scale": _VECTOR3,
            "color": _COLOR,
            "override_color": _BOOLEAN,
            "url": _STRING,
            "media_type": _STRING,
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    ),
}
_NUMBERS = {"type": "array", "items": {"type": "number"}}

# Foxglove recognises these schema names and reads the fields described here.
FRAME_TRANSFORM_SCHEMA = _object(
    "foxglove.FrameTransform",
    {
        "timestamp": _TIME,
        "parent_frame_id": _STRING,
        "child_frame_id": _STRING,
        "translation": _VECTOR3,
        "rotation": _QUATERNION,
    },
    "A transform between two reference frames in 3D space",
)
SCENE_UPDATE_SCHEMA = _object(
    "foxglove.SceneUpdate",
    {
        "deletions": _array(
            _object(
                "foxglove.SceneEntityDeletion",
                {
                    "timestamp": _TIME,
                    "type": _enum("foxglove.SceneEntityDeletionType", "MATCHING_ID", "ALL"),
                    "id": _STRING,
                },
            )
        ),
        "entities": _array(
            _object(
                "foxglove.SceneEntity",
                {
                    "timestamp": _TIME,
                    "frame_id": _STRING,
                    "id": _STRING,
                    "lifetime": _DURATION,
                    "frame_locked": _BOOLEAN,
                    "metadata": _array(_object("foxglove.KeyValuePair", {"key": _STRING, "value": _STRING})),
                    **{kind: _array(primitive) for kind, primitive in _PRIMITIVES.items()},
                },
            )
        ),
    },
    "An update to the entities displayed in a 3D scene",
)
COMPRESSED_IMAGE_SCHEMA = _object(
    "foxglove.CompressedImage",
    {
        "timestamp": _TIME,
        "frame_id": _STRING,
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": _STRING,
    },
    "A compressed image",
)
STEP_SCHEMA = _object(
    "handeye.Step",
    {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "joints_rad": _NUMBERS,
        "action": _NUMBERS,
        "reward": _NUMBER,
        "ttd_m": _NUMBER,
        "success": _BOOLEAN,
        "tip_base_m": _NUMBERS,
        "target_base_m": _NUMBERS,
    },
    "One environment step of an evaluation episode (base frame, metres, radians)",
)
EPISODE_SCHEMA = _object(
    "handeye.Episode",
    {
        "episode": {"type": "integer"},
        "success": _BOOLEAN,
        "final_error_m": _NUMBER,
        "steps": {"type": "integer"},
        "return": _NUMBER,
        "target_base_m": _NUMBERS,
    },
    "Outcome of one evaluation episode",
)
TOPICS: dict[str, dict[str, Any]] = {
    "/tf": FRAME_TRANSFORM_SCHEMA,
    "/markers": SCENE_UPDATE_SCHEMA,
    "/handeye/step": STEP_SCHEMA,
    "/handeye/episode": EPISODE_SCHEMA,
}


def _time(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _xyz(p) -> dict[str, float]:
    return dict(zip("xyz", map(float, p), strict=True))


def _xyzw(quaternion_wxyz) -> dict[str, float]:
    w, x, y, z = map(float, quaternion_wxyz)
    return {"x": x, "y": y, "z": z, "w": w}


def frame_transform(t_ns: int, parent: str, child: str, p, quaternion_wxyz) -> dict[str, Any]:
    """A ``foxglove.FrameTransform`` message: ``child`` in ``parent`` at time ``t_ns``."""
    return {
        "timestamp": _time(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _xyz(p),
        "rotation": _xyzw(quaternion_wxyz),
    }


def _sphere(t_ns: int, name: str, p, radius_m: float, rgba) -> dict[str, Any]:
    return {
        "timestamp": _time(t_ns),
        "frame_id": BASE_FRAME,
        "id": name,
        "lifetime": _time(0),
        "frame_locked": False,
        "metadata": [],
        **{kind: [] for kind in _PRIMITIVES},  # every kind is a required field, empty but spheres
        "spheres": [
            {
                "pose": {"position": _xyz(p), "orientation": _xyzw((1.0, 0.0, 0.0, 0.0))},
                "size": _xyz([2 * radius_m] * 3),
                "color": dict(zip("rgba", rgba, strict=True)),
            }
        ],
    }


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


def compressed_image(t_ns: int, frame_id: str, data: bytes, format: str) -> dict[str, Any]:
    """A ``foxglove.CompressedImage`` message (the JSON encoding carries the bytes in base64)."""
    return {
        "timestamp": _time(t_ns),
        "frame_id": frame_id,
        "data": base64.b64encode(data).decode(),
        "format": format,
    }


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
