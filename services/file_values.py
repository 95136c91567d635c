"""A value as a message shows it, and a number read from a user's file (YAML or JSON).

The readers of the cell's files (intrinsics, marker setup) name the field a bad value is in, and
quote that value: :func:`number` tells a number from what is none without raising (float() would
raise naming neither the field nor the file), :func:`shown` quotes what was read, cut so that a
long value cannot fill the message. The API's echoes of a path or a query value
(``api.errors.quoted``) are quoted by :func:`shown` too.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# What a message quotes of a value: enough to recognise it, never a page of it.
SHOWN_CHARS = 64


def shown(value: Any, limit: int = SHOWN_CHARS) -> str:
    """``value`` as a message quotes it: its repr, cut to ``limit`` characters with its length
    said (a string's own characters, so that a 10 kB name is "'xxx...'... (10,000 characters)")."""
    if isinstance(value, str):
        return repr(value) if len(value) <= limit else f"{value[:limit]!r}... ({len(value):,} characters)"
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text):,} characters)"


def number(value: Any) -> float | None:
    """``value`` as a float when it is a number, None when not (a file's "a", a list, true), so the
    message can name the field. A string float() reads is a number: YAML 1.1 reads 6e-2 or 1e-3
    (without a dot) as a string."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        return None
    return float(value)
