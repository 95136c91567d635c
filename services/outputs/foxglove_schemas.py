"""The Foxglove message schemas this project's MCAP files carry, as JSON schemas.

Each has the structure of Foxglove's published JSON schema of that name (foxglove-sdk,
``schemas/jsonschema/<Name>.json``) without its descriptions: the same properties, types, bounds
and ``required`` lists (every field required since upstream's 2025-10 schemas, but a time's sec and
nsec, an image annotation's metadata and an ImageAnnotations' own timestamp and metadata). Foxglove
reads messages on these schema names by that layout, so every message carries every required
field, an empty list for a primitive kind it does not draw. tests/services/outputs/test_recording.py
and tests/services/cell/test_drive_recording.py hold these schemas and every recorded message to
the published files (tests/data/foxglove_schemas/).
"""

from __future__ import annotations

from typing import Any

NUMBER, BOOLEAN, STRING = {"type": "number"}, {"type": "boolean"}, {"type": "string"}
_NSEC = {"type": "integer", "minimum": 0, "maximum": 999_999_999}


def object_schema(
    title: str, properties: dict[str, Any], description: str | None = None, optional: tuple[str, ...] = ()
) -> dict[str, Any]:
    """An object schema of which every property but ``optional`` is required."""
    schema: dict[str, Any] = {"title": title, "type": "object", "properties": properties}
    if description is not None:
        schema["description"] = description
    schema["required"] = [name for name in properties if name not in optional]
    return schema


def _array(items: dict[str, Any], length: int | None = None) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "array", "items": items}
    if length is not None:
        schema |= {"minItems": length, "maxItems": length}
    return schema


def _enum(title: str, *names: str) -> dict[str, Any]:
    return {"title": title, "oneOf": [{"title": name, "const": i} for i, name in enumerate(names)]}


TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": _NSEC},
}
_DURATION = {"type": "object", "title": "duration", "properties": {"sec": {"type": "integer"}, "nsec": _NSEC}}
_VECTOR3 = object_schema("foxglove.Vector3", {k: NUMBER for k in "xyz"})
_POINT2 = object_schema("foxglove.Point2", {k: NUMBER for k in "xy"})
_POINT3 = object_schema("foxglove.Point3", {k: NUMBER for k in "xyz"})
_QUATERNION = object_schema("foxglove.Quaternion", {k: NUMBER for k in "xyzw"})
_COLOR = object_schema("foxglove.Color", {k: NUMBER for k in "rgba"})
_POSE = object_schema("foxglove.Pose", {"position": _VECTOR3, "orientation": _QUATERNION})
_INDICES = _array({"type": "integer", "minimum": 0})
_METADATA = _array(object_schema("foxglove.KeyValuePair", {"key": STRING, "value": STRING}))
_NATURAL = {"type": "integer", "minimum": 0}
NUMBERS = {"type": "array", "items": NUMBER}
# A scene entity's primitives, by the entity's field that lists them.
PRIMITIVES = {
    "arrows": object_schema(
        "foxglove.ArrowPrimitive",
        {
            "pose": _POSE,
            "shaft_length": NUMBER,
            "shaft_diameter": NUMBER,
            "head_length": NUMBER,
            "head_diameter": NUMBER,
            "color": _COLOR,
        },
    ),
    "cubes": object_schema("foxglove.CubePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}),
    "spheres": object_schema("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}),
    "cylinders": object_schema(
        "foxglove.CylinderPrimitive",
        {"pose": _POSE, "size": _VECTOR3, "bottom_scale": NUMBER, "top_scale": NUMBER, "color": _COLOR},
    ),
    "lines": object_schema(
        "foxglove.LinePrimitive",
        {
            "type": _enum("foxglove.LineType", "LINE_STRIP", "LINE_LOOP", "LINE_LIST"),
            "pose": _POSE,
            "thickness": NUMBER,
            "scale_invariant": BOOLEAN,
            "points": _array(_POINT3),
            "color": _COLOR,
            "colors": _array(_COLOR),
            "indices": _INDICES,
        },
    ),
    "triangles": object_schema(
        "foxglove.TriangleListPrimitive",
        {
            "pose": _POSE,
            "points": _array(_POINT3),
            "color": _COLOR,
            "colors": _array(_COLOR),
            "indices": _INDICES,
        },
    ),
    "texts": object_schema(
        "foxglove.TextPrimitive",
        {
            "pose": _POSE,
            "billboard": BOOLEAN,
            "font_size": NUMBER,
            "scale_invariant": BOOLEAN,
            "color": _COLOR,
            "text": STRING,
        },
    ),
    "models": object_schema(
        "foxglove.ModelPrimitive",
        {
            "pose": _POSE,
            "scale": _VECTOR3,
            "color": _COLOR,
            "override_color": BOOLEAN,
            "url": STRING,
            "media_type": STRING,
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    ),
}

FRAME_TRANSFORM_SCHEMA = object_schema(
    "foxglove.FrameTransform",
    {
        "timestamp": TIME,
        "parent_frame_id": STRING,
        "child_frame_id": STRING,
        "translation": _VECTOR3,
        "rotation": _QUATERNION,
    },
    "A transform between two reference frames in 3D space",
)
SCENE_UPDATE_SCHEMA = object_schema(
    "foxglove.SceneUpdate",
    {
        "deletions": _array(
            object_schema(
                "foxglove.SceneEntityDeletion",
                {
                    "timestamp": TIME,
                    "type": _enum("foxglove.SceneEntityDeletionType", "MATCHING_ID", "ALL"),
                    "id": STRING,
                },
            )
        ),
        "entities": _array(
            object_schema(
                "foxglove.SceneEntity",
                {
                    "timestamp": TIME,
                    "frame_id": STRING,
                    "id": STRING,
                    "lifetime": _DURATION,
                    "frame_locked": BOOLEAN,
                    "metadata": _METADATA,
                    **{kind: _array(primitive) for kind, primitive in PRIMITIVES.items()},
                },
            )
        ),
    },
    "An update to the entities displayed in a 3D scene",
)
COMPRESSED_IMAGE_SCHEMA = object_schema(
    "foxglove.CompressedImage",
    {
        "timestamp": TIME,
        "frame_id": STRING,
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": STRING,
    },
    "A compressed image",
)
CAMERA_CALIBRATION_SCHEMA = object_schema(
    "foxglove.CameraCalibration",
    {
        "timestamp": TIME,
        "frame_id": STRING,
        "width": _NATURAL,
        "height": _NATURAL,
        "distortion_model": STRING,
        "D": NUMBERS,
        "K": _array(NUMBER, 9),
        "R": _array(NUMBER, 9),
        "P": _array(NUMBER, 12),
    },
    "Camera calibration parameters",
)
IMAGE_ANNOTATIONS_SCHEMA = object_schema(
    "foxglove.ImageAnnotations",
    {
        "timestamp": TIME,
        "circles": _array(
            object_schema(
                "foxglove.CircleAnnotation",
                {
                    "timestamp": TIME,
                    "position": _POINT2,
                    "diameter": NUMBER,
                    "thickness": NUMBER,
                    "fill_color": _COLOR,
                    "outline_color": _COLOR,
                    "metadata": _METADATA,
                },
                optional=("metadata",),
            )
        ),
        "points": _array(
            object_schema(
                "foxglove.PointsAnnotation",
                {
                    "timestamp": TIME,
                    "type": _enum(
                        "foxglove.PointsAnnotationType",
                        "UNKNOWN",
                        "POINTS",
                        "LINE_LOOP",
                        "LINE_STRIP",
                        "LINE_LIST",
                    ),
                    "points": _array(_POINT2),
                    "outline_color": _COLOR,
                    "outline_colors": _array(_COLOR),
                    "fill_color": _COLOR,
                    "thickness": NUMBER,
                    "metadata": _METADATA,
                },
                optional=("metadata",),
            )
        ),
        "texts": _array(
            object_schema(
                "foxglove.TextAnnotation",
                {
                    "timestamp": TIME,
                    "position": _POINT2,
                    "text": STRING,
                    "font_size": NUMBER,
                    "text_color": _COLOR,
                    "background_color": _COLOR,
                    "metadata": _METADATA,
                },
                optional=("metadata",),
            )
        ),
        "metadata": _METADATA,
    },
    "Array of annotations for a 2D image",
    optional=("timestamp", "metadata"),
)
