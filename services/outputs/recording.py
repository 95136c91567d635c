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
from typing import Any

from mcap.writer import Writer

from services.outputs.jsonable import json_default
from services.robot.kinematics import TOOL_OFFSET_M, flange_pose
from services.task.camera import CameraPose, quaternion_from_R

STEP_S = 0.1
BASE_FRAME, FLANGE_FRAME, TIP_FRAME, CAMERA_FRAME = "base", "flange", "tip", "camera"
TARGET_RADIUS_M, TIP_RADIUS_M = 0.01, 0.006

_VEC3 = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in "xyz"},
}
_QUAT = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in "xyzw"},
}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_NUMBERS = {"type": "array", "items": {"type": "number"}}

# Foxglove recognises these schema names and reads the fields described here.
FRAME_TRANSFORM_SCHEMA = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
}
SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "metadata": {"type": "array", "items": {"type": "object"}},
                    "spheres": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {
                                "pose": {
                                    "type": "object",
                                    "properties": {"position": _VEC3, "orientation": _QUAT},
                                },
                                "size": _VEC3,
                                "color": _COLOR,
                            },
                        },
                    },
                },
            },
        },
    },
}
STEP_SCHEMA = {
    "title": "handeye.Step",
    "description": "One environment step of an evaluation episode (base frame, metres, radians)",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "joints_rad": _NUMBERS,
        "action": _NUMBERS,
        "reward": {"type": "number"},
        "ttd_m": {"type": "number"},
        "success": {"type": "boolean"},
        "tip_base_m": _NUMBERS,
        "target_base_m": _NUMBERS,
    },
}
EPISODE_SCHEMA = {
    "title": "handeye.Episode",
    "description": "Outcome of one evaluation episode",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "success": {"type": "boolean"},
        "final_error_m": {"type": "number"},
        "steps": {"type": "integer"},
        "return": {"type": "number"},
        "target_base_m": _NUMBERS,
    },
}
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


def _transform(t_ns: int, parent: str, child: str, p, quaternion_wxyz) -> dict[str, Any]:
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
        "spheres": [
            {
                "pose": {"position": _xyz(p), "orientation": _xyzw((1.0, 0.0, 0.0, 0.0))},
                "size": _xyz([2 * radius_m] * 3),
                "color": dict(zip("rgba", rgba, strict=True)),
            }
        ],
    }


def _state_messages(t_ns: int, joints_rad, tip_base_m, target_base_m) -> Iterable[tuple[str, dict]]:
    T_base_flange = flange_pose(joints_rad)
    yield (
        "/tf",
        _transform(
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


def _episode_messages(index: int, episode: Mapping[str, Any], camera: CameraPose, t0_ns: int, step_ns: int):
    identity = (1.0, 0.0, 0.0, 0.0)
    yield t0_ns, "/tf", _transform(t0_ns, FLANGE_FRAME, TIP_FRAME, TOOL_OFFSET_M, identity)
    yield (
        t0_ns,
        "/tf",
        _transform(t0_ns, BASE_FRAME, CAMERA_FRAME, camera.position_m, quaternion_from_R(camera.R_base_cam)),
    )
    start = episode["start"]
    for topic, msg in _state_messages(
        t0_ns, start["joints_rad"], start["tip_base_m"], start["target_base_m"]
    ):
        yield t0_ns, topic, msg
    t_ns = t0_ns
    for k, step in enumerate(episode["trace"]):
        t_ns = t0_ns + (k + 1) * step_ns
        for topic, msg in _state_messages(
            t_ns, step["joints_rad"], step["tip_base_m"], step["target_base_m"]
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


def write_recording(
    episodes: Sequence[Mapping[str, Any]], camera: CameraPose, metadata: dict[str, str]
) -> bytes:
    """MCAP bytes for episodes from :func:`services.learning.evaluation.run_episodes` with a ``trace``."""
    buffer = io.BytesIO()
    writer = Writer(buffer)
    writer.start(profile="", library="handeye-rl")
    channels = {}
    for topic, schema in TOPICS.items():
        schema_id = writer.register_schema(
            name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
        )
        channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
    writer.add_metadata("handeye", {k: str(v) for k, v in metadata.items()})
    step_ns = int(STEP_S * 1e9)
    t0_ns = 0
    sequence = 0
    for index, episode in enumerate(episodes):
        if episode.get("trace") is None:
            raise ValueError(f"episode {index} has no trace: run_episodes(..., keep_steps=N) keeps it")
        for t_ns, topic, msg in _episode_messages(index, episode, camera, t0_ns, step_ns):
            writer.add_message(
                channel_id=channels[topic],
                log_time=t_ns,
                publish_time=t_ns,
                data=json.dumps(msg, default=json_default).encode(),
                sequence=sequence,
            )
            sequence += 1
        t0_ns += (len(episode["trace"]) + 2) * step_ns
    writer.finish()
    return buffer.getvalue()
