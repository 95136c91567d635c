"""The calibration stored with each model, and how it is read back.

After training, the worker fits ``T_base_cam`` from the policy's episodes
(:func:`services.calibration.from_policy.calibrate`) and stores a record in ``models.calibration``:

* ``{"status": "ok", <the calibration report>, "seconds": ...}``, or
* ``{"status": "unavailable", "reason": "..."}`` when the model cannot be calibrated (a 1-D model)
  or the calibration failed. The model is registered either way: its policy works without it.

Models registered before migration 0002 have no record (NULL); :func:`record_of` answers for them
with an unavailable record saying so, so every reader sees one of the two shapes above.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.registry.tables import Model

OK = "ok"
UNAVAILABLE = "unavailable"


class CalibrationUnavailable(RuntimeError):
    """The model has no usable ``T_base_cam``; the message says why and what to do."""


def unavailable(reason: str) -> dict[str, Any]:
    return {"status": UNAVAILABLE, "reason": reason}


def record_of(model: Model) -> dict[str, Any]:
    if model.calibration is not None:
        return model.calibration
    return unavailable(
        "the model was registered before calibrations were stored with models (registry migration "
        "0002); train its spec again (POST /jobs) to get one, or run `handeye calibrate` on its weights"
    )


def fitted_T_base_cam(model: Model) -> np.ndarray:
    """The stored fitted ``T_base_cam`` (4x4: p_base = R p_cam + t); raises CalibrationUnavailable."""
    record = record_of(model)
    if record.get("status") != OK:
        raise CalibrationUnavailable(f"model {model.id} has no calibration: {record.get('reason')}")
    return np.asarray(record["T_base_cam"], float)
