"""What a UR controller says over ur_rtde, for :mod:`services.cell.ur_rtde`: its safety modes and
robot status in words, what a person at the cell does about each mode that does not move the
arm, the two ur_rtde interfaces as the driver uses them, and how long a joint move takes.

The numbers are UR's (the RTDE guide; ``ur_dashboard_msgs/SafetyMode``) and the interfaces
ur_rtde's (``include/ur_rtde/rtde_control_interface.h``, ``rtde_receive_interface.h``,
``src/rtde_python_bindings.cpp``); nothing here talks to a controller.
"""

from __future__ import annotations

import math
from typing import Protocol

# getSafetyMode's values (UR's RTDE guide; ur_dashboard_msgs/SafetyMode has the same numbers).
SAFETY_MODES = {
    1: "normal",
    2: "reduced",
    3: "protective stop",
    4: "recovery",
    5: "safeguard stop",
    6: "system emergency stop",
    7: "robot emergency stop",
    8: "violation",
    9: "fault",
    10: "validate joint id",
    11: "undefined safety mode",
    12: "automatic mode safeguard stop",
    13: "system three-position enabling stop",
}
PROTECTIVE_STOP = 3
# The modes in which the controller moves the arm at all.
MOVING_SAFETY_MODES = frozenset({1, 2})
# What a person at the cell does about each mode that does not move the arm.
WHAT_TO_DO = {
    3: "find the cause (a collision, a safety limit), clear the stop on the pendant, check the arm's "
    "pose, then recover (URRTDERobot.recover uploads ur_rtde's control script again)",
    4: "the arm is outside a safety limit: move it back inside in the pendant's recovery mode",
    5: "a safeguard input (a door, a light curtain, a scanner) is open: clear the cell and reset it",
    6: "release the emergency stop and re-enable the arm on the pendant",
    7: "release the emergency stop and re-enable the arm on the pendant",
    8: "the safety system found a violation: read the pendant's log and restart the safety system",
    9: "the safety system reports a fault: read the pendant's log; restart the controller if it asks",
    10: "confirm the joint ids on the pendant",
    11: "the controller reports no safety mode yet: wait for it to boot and check the pendant",
    12: "an automatic-mode safeguard input is open: clear the cell and reset it",
    13: "the three-position enabling device was let go: hold it in its middle position",
}
# getRobotStatus's bits 0-3 (rtde_receive_interface.h).
ROBOT_STATUS_BITS = ("power on", "program running", "teach button pressed", "power button pressed")
PROGRAM_RUNNING_BIT = 1 << 1


class RTDEControl(Protocol):
    """The part of ``rtde_control.RTDEControlInterface`` this class uses (ur_rtde's
    ``include/ur_rtde/rtde_control_interface.h`` and ``src/rtde_python_bindings.cpp``)."""

    def moveJ(
        self, q: list[float], speed: float, acceleration: float, asynchronous: bool = False
    ) -> bool: ...

    def getAsyncOperationProgress(self) -> int: ...

    def isSteady(self) -> bool: ...

    def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> None: ...

    def isConnected(self) -> bool: ...

    def reconnect(self) -> bool: ...

    def reuploadScript(self) -> bool: ...

    def stopScript(self) -> None: ...

    def disconnect(self) -> None: ...


class RTDEReceive(Protocol):
    """The part of ``rtde_receive.RTDEReceiveInterface`` this class uses (ur_rtde's
    ``include/ur_rtde/rtde_receive_interface.h``)."""

    def getActualQ(self) -> list[float]: ...

    def isProtectiveStopped(self) -> bool: ...

    def isEmergencyStopped(self) -> bool: ...

    def getSafetyMode(self) -> int: ...

    def getRobotStatus(self) -> int: ...

    def getTargetSpeedFraction(self) -> float: ...

    def isConnected(self) -> bool: ...

    def reconnect(self) -> bool: ...

    def disconnect(self) -> None: ...


def move_time_s(turn_rad: float, speed_rad_s: float, accel_rad_s2: float) -> float:
    """How long a joint move of ``turn_rad`` (the leading joint's) takes at ``speed_rad_s`` and
    ``accel_rad_s2``: a trapezoid's ramps and cruise, or a triangle when the turn is too short to
    reach the speed (URScript's movej profile)."""
    ramp_rad = speed_rad_s**2 / accel_rad_s2  # turned while speeding up and slowing down
    if turn_rad >= ramp_rad:
        return turn_rad / speed_rad_s + speed_rad_s / accel_rad_s2
    return 2.0 * math.sqrt(turn_rad / accel_rad_s2)
