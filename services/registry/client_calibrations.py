"""Calibrations clients fitted from samples of their own robots (table ``calibrations``): store,
read back, list. Not to be confused with :mod:`services.registry.model_calibration`, the one calibration
the worker fits for each model from simulated episodes. Callers commit."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session, undefer

from services.registry.tables import Calibration
from services.spec import ArmKinematics

# The fit record's keys that follow from the stored samples and fit: derived when a record is read
# (api.schemas.calibrations.CalibrationRecordOut.from_row), not stored.
_DERIVED = ("rotation_sigma_model_deg", "translation_sigma_model_mm")


def create_calibration(
    session: Session,
    fit: dict[str, Any],
    samples: list[dict[str, Any]],
    tool_offset_m: list[float],
    model_id: str | None,
    kinematics: dict[str, Any] | None = None,
) -> Calibration:
    """A new row from :func:`services.calibration.samples.fit_samples`'s record (with its arm allowance,
    services/calibration/arm_allowance.py) and the samples it fitted (but the record's covariance
    sigmas, which follow from them); ``kinematics`` the arm's own the fit used (None: nominal DH)."""
    columns = {k: v for k, v in fit.items() if k not in _DERIVED}
    calibration = Calibration(
        model_id=model_id,
        tool_offset_m=list(tool_offset_m),
        samples=samples,
        kinematics=kinematics,
        **columns,
    )
    session.add(calibration)
    session.flush()
    return calibration


def get_calibration(session: Session, calibration_id: str, with_samples: bool = False) -> Calibration | None:
    query = select(Calibration).where(Calibration.id == calibration_id)
    if with_samples:
        query = query.options(undefer(Calibration.samples))
    return session.scalars(query).one_or_none()


def list_calibrations(
    session: Session, limit: int, offset: int, model_id: str | None = None
) -> tuple[list[Calibration], int]:
    """A page of calibrations, newest first (optionally only one model's), and how many there are."""
    query = select(Calibration)
    if model_id is not None:
        query = query.where(Calibration.model_id == model_id)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(
        query.order_by(Calibration.created_at.desc(), Calibration.id).limit(limit).offset(offset)
    ).all()
    return list(rows), total


def kinematics_of(calibration: Calibration) -> ArmKinematics | None:
    """The arm's own kinematics the calibration was fitted with (None: its nominal DH)."""
    return None if calibration.kinematics is None else ArmKinematics.model_validate(calibration.kinematics)


def T_base_cam_of(calibration: Calibration) -> np.ndarray:
    """The stored ``T_base_cam`` (4x4: p_base = R p_cam + t)."""
    return np.asarray(calibration.T_base_cam, float)
