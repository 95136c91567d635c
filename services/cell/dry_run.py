"""A dry run: the robot reports its joints but never moves; every goal is printed instead.

For the first session on a real cell: wrap the real robot in :class:`DryRunRobot` and read the
goals the service would send (``handeye drive --dry-run``) before letting the arm follow them.
Since the arm stays where it is, every step of an episode is answered from the same pose, so the
goals show the first move of each episode and how the policy would react, not a whole trajectory.
"""

from __future__ import annotations

import sys
from typing import TextIO

import numpy as np

from services.cell.protocol import Robot


class DryRunRobot:
    """A :class:`Robot` that passes ``joints_rad`` through and prints ``movej`` goals to ``out``
    (default stderr) without sending them."""

    def __init__(self, robot: Robot, out: TextIO | None = None):
        self._robot = robot
        self._out = out
        self.goals_rad: list[np.ndarray] = []  # every goal it was asked for, in order

    def joints_rad(self) -> np.ndarray:
        return self._robot.joints_rad()

    def movej(self, q_rad: np.ndarray, *, long_move: bool = False) -> None:
        q = np.asarray(q_rad, dtype=float)
        self.goals_rad.append(q.copy())
        now = np.asarray(self._robot.joints_rad(), dtype=float)
        print(
            f"dry run: movej {np.round(q, 5).tolist()} rad (largest joint move "
            f"{np.degrees(np.abs(q - now).max()):.2f} deg), not sent",
            file=self._out or sys.stderr,
        )
