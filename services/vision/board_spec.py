"""The command line's board spec: comma-separated ``key=value`` fields (``squares=7x5,square=0.04``),
read into the numbers a board takes. Every error names the spec, says what is wrong and ends with
the board's format."""

from __future__ import annotations

import re
from collections.abc import Collection

_TRUE, _FALSE = ("true", "yes", "1"), ("false", "no", "0")


def spec_fields(text: str, keys: Collection[str], required: Collection[str], form: str) -> dict[str, str]:
    """``text``'s fields as {key: value}: each one of ``keys``, none twice, every ``required`` one
    there. ``form`` is the format the errors quote."""
    fields: dict[str, str] = {}
    for item in text.split(","):
        key, sep, value = (part.strip() for part in item.partition("="))
        if not sep or not key or not value:
            raise spec_error(text, f"{item.strip()!r} is not key=value", form)
        if key not in keys:
            raise spec_error(text, f"unknown key {key!r}", form)
        if key in fields:
            raise spec_error(text, f"{key} given twice", form)
        fields[key] = value
    missing = [key for key in required if key not in fields]
    if missing:
        raise spec_error(text, f"missing {', '.join(missing)}", form)
    return fields


def spec_kind(text: str, default: str) -> str:
    """The value of ``text``'s ``kind=`` field, or ``default`` when it has none (the full parse of
    the kind's spec then checks every field)."""
    for item in text.split(","):
        key, _, value = (part.strip() for part in item.partition("="))
        if key == "kind":
            return value
    return default


def grid(text: str, key: str, value: str, form: str) -> tuple[int, int]:
    """A count across and down, ``<X>x<Y>``."""
    found = re.fullmatch(r"(\d+)[xX](\d+)", value)
    if found is None:
        raise spec_error(text, f"{key} must be <X>x<Y> whole numbers, got {value!r}", form)
    return int(found[1]), int(found[2])


def lengths_m(text: str, fields: dict[str, str], keys: Collection[str], form: str) -> list[float]:
    """The ``keys``' values as lengths in metres (plain numbers)."""
    try:
        return [float(fields[key]) for key in keys]
    except ValueError as exc:
        raise spec_error(text, f"{' and '.join(keys)} must be lengths in metres ({exc})", form) from exc


def switch(text: str, key: str, value: str, form: str) -> bool:
    """A yes-or-no field: true/false (or yes/no, 1/0)."""
    if value.lower() in _TRUE:
        return True
    if value.lower() in _FALSE:
        return False
    raise spec_error(text, f"{key} must be true or false, got {value!r}", form)


def spec_error(text: str, problem: str, form: str) -> ValueError:
    return ValueError(f"board {text!r}: {problem}; the format is {form}")
