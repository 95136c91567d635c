"""MCAP recordings held to Foxglove's published JSON schemas, vendored byte for byte in
tests/data/foxglove_schemas/ (its README says from where): the checks the recordings' tests share.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from jsonschema.validators import validator_for

FOXGLOVE_SCHEMAS = Path(__file__).resolve().parent / "data" / "foxglove_schemas"
# git blob ids of the vendored files, as upstream has them: an edit (or a formatter) shows here
VENDORED_BLOBS = {
    "CameraCalibration.json": "1f9550ddfc68301f234f5167347b66776a77c64f",
    "CompressedImage.json": "9a2f620632fe781420f735cb6755ab60d024d7c3",
    "FrameTransform.json": "2d9930a9406392c76d162bffa41a243f2b8c38d4",
    "ImageAnnotations.json": "f03eb6ba0a2cdd73b6ff5df583eb71b72e71479c",
    "SceneUpdate.json": "4a3bd8092b2fde8f6b889eb6f6c5f6bab6275a41",
}


def git_blob_id(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def published(schema_name: str) -> dict[str, Any]:
    """Foxglove's published JSON schema for ``foxglove.X``: tests/data/foxglove_schemas/X.json."""
    return json.loads((FOXGLOVE_SCHEMAS / f"{schema_name.removeprefix('foxglove.')}.json").read_text())


def strict_json(data: bytes) -> Any:
    """json.loads that refuses NaN and Infinity, which are not JSON (Python writes them by default)."""

    def refuse(constant: str) -> Any:
        raise ValueError(f"{constant} is not JSON")

    return json.loads(data, parse_constant=refuse)


def validator(schema: dict[str, Any]) -> Any:
    """A validator of ``schema``, itself checked against its draft's meta-schema."""
    cls = validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def structure(node: Any) -> Any:
    """A schema without its annotations (descriptions, comments): what a validator reads."""
    if isinstance(node, dict):
        return {k: structure(v) for k, v in node.items() if k not in ("description", "$comment")}
    if isinstance(node, list):
        return [structure(v) for v in node]
    return node


def required(node: Any, path: str = "$") -> dict[str, list[str]]:
    """Each object's ``required`` by its path in the schema."""
    found: dict[str, list[str]] = {}
    if isinstance(node, dict):
        if "required" in node:
            found[path] = sorted(node["required"])
        for key, value in node.items():
            if key != "required":
                found.update(required(value, f"{path}.{key}"))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            found.update(required(value, f"{path}[{i}]"))
    return found


def invalid_messages(messages: Iterable[tuple[Any, Any, Any]]) -> Counter[str]:
    """Every message of ``make_reader(...).iter_messages()`` checked against the schema its file
    embeds and, for a ``foxglove.*`` schema, Foxglove's published one: each error and how often."""
    invalid: Counter[str] = Counter()
    validators: dict[int, list[tuple[str, Any]]] = {}  # by schema id: one per schema, not per message
    for schema, channel, message in messages:
        assert schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
        if schema.id not in validators:
            validators[schema.id] = [("embedded", validator(json.loads(schema.data)))]
            if schema.name.startswith("foxglove."):
                validators[schema.id].append(("published", validator(published(schema.name))))
        msg = strict_json(message.data)
        for which, check in validators[schema.id]:
            for error in check.iter_errors(msg):
                invalid[f"{schema.name} ({which}) {error.json_path}: {error.message}"] += 1
    return invalid


def assert_embedded_schemas_are_published(schemas: Iterable[Any]) -> set[str]:
    """The ``foxglove.*`` schemas a file embeds have the published ones' structure and required
    fields; returns their names."""
    names = set()
    for schema in schemas:
        if not schema.name.startswith("foxglove."):
            continue
        embedded, upstream = json.loads(schema.data), published(schema.name)
        assert embedded["title"] == upstream["title"] == schema.name
        assert required(embedded) == required(upstream), schema.name
        assert structure(embedded) == structure(upstream), schema.name
        names.add(schema.name)
    return names
