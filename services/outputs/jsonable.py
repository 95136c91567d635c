"""numpy values in JSON.

The simulator and the learners hand back numpy arrays and scalars (``np.float32`` rewards,
``np.bool_`` flags), which ``json`` refuses; every file and record this service writes as JSON
passes them through the one hook below, so they read back as plain lists and numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def json_default(value: Any) -> Any:
    """``json.dumps(..., default=json_default)``: an array as a list, a numpy scalar as the Python
    number it holds; anything else is still refused, as ``json`` would."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")
