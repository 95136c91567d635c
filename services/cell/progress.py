"""What a ``handeye drive`` session has done so far, in the form it goes on from.

Every loop of a session (the pivot, the episodes, a check, a planned calibration, the targets
through a calibration, the touches) adds what it finished to one :class:`SessionProgress` and calls
its ``saved``; with ``--session FILE`` that writes the file (:mod:`services.cell.session_file`),
and ``--resume FILE`` hands the loops the progress read back, so each one starts after what it had
done. A unit of work is kept once finished: a planned or check move with its sample, a whole
episode (one cut short is driven again from home: its policy state is the arm's motion), a target
reached through the calibration, a touch, the pivot's fit, the stored calibration.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.cell.client import Sample
from services.cell.episode import Episode


def _nothing() -> None:
    """No session file: nothing to write."""


@dataclass
class PlanState:
    """A planned calibration part-way: the samples so far (a check's first, when it asked for the
    calibration), the poses where the camera did not see the tool (``unseen_joints_rad``, which the
    plan leaves out) and the planned moves made. ``POST /calibrations/plan`` is stateless: these
    are all it needs to answer the next pose."""

    samples: list[Sample] = field(default_factory=list)
    unseen_joints_rad: list[np.ndarray] = field(default_factory=list)
    moves: int = 0


@dataclass
class SessionProgress:
    """A session's finished work (module docstring); ``saved`` is called after each addition."""

    # The marker setup with the tip offsets found (MarkerSetup.to_dict()) and the report's keys.
    tip_setup: dict[str, Any] | None = None
    tip_report: dict[str, Any] | None = None
    # The episodes of --mode episodes, or the targets of --mode reach, with their report rows.
    targets: list[tuple[Episode, dict[str, Any]]] = field(default_factory=list)
    check_samples: list[Sample] = field(default_factory=list)
    check: dict[str, Any] | None = None  # the check's answer, its samples left out
    plan: PlanState = field(default_factory=PlanState)
    calibration: dict[str, Any] | None = None  # the report's keys of the calibration gone on with
    touches: list[dict[str, Any]] = field(default_factory=list)  # one outcome per touch target
    report: dict[str, Any] | None = None  # the session's report, once it is complete
    saved: Callable[[], None] = _nothing
