"""What the ``handeye`` commands check their arguments with: bounded number types for argparse,
the ``--spec`` file, the ``--out`` directory or file, the settings, and the one error a user sees
(:class:`UserError`: one ``handeye: ...`` line, exit 2)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, TypeAdapter, ValidationError

# CLI-only bounds of numbers that are not spec fields (a spec field's flag checks the field's own).
COUNT = Annotated[int, Field(ge=1)]
AT_LEAST_0 = Annotated[int, Field(ge=0)]
POSITIVE = Annotated[float, Field(gt=0)]
PORT = Annotated[int, Field(ge=0, le=65535)]

Command = Callable[..., argparse.ArgumentParser]  # adds one subcommand: (name, **add_parser's kwargs)
# What an argparse type says of a bad value, by pydantic's error type (else pydantic's message).
_BAD_VALUE = {
    "int_parsing": "must be an integer",
    "float_parsing": "must be a number",
    "greater_than_equal": "must be >= {ge}",
    "greater_than": "must be > {gt}",
    "less_than_equal": "must be <= {le}",
    "less_than": "must be < {lt}",
}


class UserError(Exception):
    """Something the user gave is wrong (a path, a file, a setting): :func:`main` prints the message
    as one ``handeye: ...`` line and exits 2, with no traceback."""


def checked(annotation: Any) -> Callable[[str], Any]:
    """An argparse ``type``: the text validated as ``annotation`` (a type with pydantic bounds), so a
    bad value is argparse's usage and error line (exit 2) before anything runs."""
    adapter: TypeAdapter[Any] = TypeAdapter(annotation)

    def parse(text: str) -> Any:
        try:
            return adapter.validate_strings(text)
        except ValidationError as exc:
            err = exc.errors()[0]
            template = _BAD_VALUE.get(err["type"])
            why = template.format(**err.get("ctx", {})) if template else err["msg"]
            raise argparse.ArgumentTypeError(f"{why}, got {text}") from None

    return parse


def spec_field(model: Any, name: str) -> Callable[[str], Any]:
    """The argparse ``type`` of a flag that sets the spec field ``model.name``: its type and bounds."""
    info = model.model_fields[name]
    annotation: Any = Annotated[info.annotation, info]
    return checked(annotation)


def read_spec_file(name: str) -> dict[str, Any]:
    """The JSON object in the ``--spec`` file (validated later, with the flags merged in)."""
    try:
        raw = json.loads(Path(name).read_bytes())
    except OSError as exc:
        raise UserError(f"cannot read --spec {name}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise UserError(
            f"--spec {name} is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    except UnicodeDecodeError:
        raise UserError(f"--spec {name} is not valid JSON: not UTF-8 text") from None
    if not isinstance(raw, dict):
        raise UserError(
            f"--spec {name} holds a JSON {type(raw).__name__}; a job spec is a JSON object, {{...}}"
        )
    return raw


def out_dir(name: str) -> Path:
    """The ``--out`` directory, made if missing; call it once everything else has been checked."""
    out = Path(name)
    try:
        if out.exists() and not out.is_dir():
            raise UserError(f"--out {out} is a file; expected a directory (made if missing)")
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a read-only place, a file on the way, no permission
        raise UserError(f"--out {out}: cannot make this directory ({exc.strerror}: {exc.filename})") from None
    return out


def out_file(flag: str, path: Path) -> Path:
    """A file a command writes at its end (an image, a YAML): its folder must exist now, before the
    command's work (a sighting takes seconds, a pivot calibration minutes), and the path must not
    be a folder. The folder is not made: a mistyped one is more likely than a new one."""
    folder = path.parent
    if path.is_dir():
        raise UserError(f"{flag} {path} is a folder; expected a file in a folder that exists")
    if not folder.is_dir():
        why = "is a file" if folder.exists() else "does not exist"
        raise UserError(f"{flag} {path}: its folder {folder} {why}; expected a file in a folder that exists")
    return path


def validation_line(exc: ValidationError, limit: int = 4) -> str:
    """A pydantic error in one line: each bad field's dotted path and message (the first ``limit``
    of them, then how many more), without pydantic's input dumps and links."""
    errors = exc.errors()
    shown = [
        f"{'.'.join(map(str, e['loc'])) or 'the document'}: {e['msg'].removeprefix('Value error, ')}"
        for e in errors[:limit]
    ]
    more = f" (and {len(errors) - limit} more)" if len(errors) > limit else ""
    return "; ".join(shown) + more


def user_settings():
    """The HANDEYE_* settings; a bad one is a user error naming its variable."""
    from services.settings import get_settings

    try:
        return get_settings()
    except ValidationError as exc:
        raise UserError(
            "; ".join(
                f"invalid setting HANDEYE_{'_'.join(map(str, e['loc'])).upper()}: {e['msg']}"
                for e in exc.errors()
            )
        ) from None


def store_errors() -> tuple[type[Exception], ...]:
    """What a wrong database URL or revision, or an unreachable database or Redis, raises."""
    from alembic.util import CommandError
    from redis.exceptions import ConnectionError as RedisConnectionError
    from sqlalchemy.exc import ArgumentError, OperationalError

    return CommandError, RedisConnectionError, ArgumentError, OperationalError


def first_line(exc: Exception) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def spec_from_args(args: argparse.Namespace):
    from services.recipes import RECIPES, merged
    from services.spec import JobSpec

    raw = read_spec_file(args.spec) if args.spec else {}
    if getattr(args, "recipe", None):
        raw = merged(RECIPES[args.recipe], raw)
    for flag, key in (
        ("dimension", "dimension"),
        ("seed", "seed"),
        ("sim", "sim"),
        ("tolerance_m", "tolerance_m"),
        ("algorithm", "algorithm"),
    ):
        if getattr(args, flag) is not None:
            raw[key] = getattr(args, flag)
    for section, flags in (
        ("shaping", ("reward", "action")),
        ("budget", ("max_episodes", "max_seconds", "stop_at_success")),
    ):
        for flag in flags:
            # a section that is not an object is left for the spec's check to name
            if getattr(args, flag) is not None and isinstance(raw.setdefault(section, {}), dict):
                raw[section][flag] = getattr(args, flag)
    return JobSpec.model_validate(raw)
