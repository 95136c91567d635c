"""A real UR10 as a :class:`~services.cell.protocol.Robot`, over SDU Robotics' ur_rtde.

    with URRTDERobot("192.168.1.10") as robot:           # pip install 'handeye-rl[ur]'
        robot.movej(home_joints_rad, long_move=True)      # going home: a deliberate long move
        robot.movej(answer["joint_goals_rad"])            # a policy step: at most 0.5 rad a joint

ur_rtde's two interfaces do the work: ``RTDEReceiveInterface`` reads the controller's state
(``getActualQ``, ``isProtectiveStopped``, ``isEmergencyStopped``, ``getSafetyMode``,
``getRobotStatus``) and ``RTDEControlInterface`` moves the arm (``moveJ``, ``isSteady``). Every
``movej`` is checked before anything is sent (a goal of 6 finite angles inside the UR10's limits,
no joint turning more than ``max_step_rad``, a controller that is connected and not stopped),
sent as one blocking ``moveJ`` at the configured joint speed and acceleration, and checked after
(no protective stop, the arm at rest, the actual joints at the goal). Anything else raises: a goal
this class refuses is a ValueError and nothing is sent; a controller that refuses, stops or does
not arrive is a :class:`RobotError` whose message has the controller's own state in words.

It has not run on a real arm here: tests/services/cell/test_ur_rtde.py drives it through fakes of
ur_rtde's two interfaces (the calls and their order recorded), not through a controller or URSim.

The step rule is the service's: no policy step turns a joint more than 0.5 rad
(``services.serving.closed_loop.MAX_JOINT_STEP_RAD``), so a larger turn between two sightings is an
IK branch change or a wrist flip, which a cell must not make on the policy's behalf. Moves that are
meant to be long (going to the home pose before an episode, parking the arm) say so with
``movej(q, long_move=True)``: the same checks and the same slow speed, without the step limit. A
long move is a straight line in joint space, not in the workspace: check on the teach pendant that
it clears the cell before the first one.

Frames and units: joints in radians in the UR controller's convention (as ``getActualQ`` reports
them, the published DH), speeds in rad/s and accelerations in rad/s^2 of the leading joint.
"""

from __future__ import annotations

import math
import time
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from services.robot import kinematics

# The service's step rule (services.serving.closed_loop.MAX_JOINT_STEP_RAD; the cell may not import
# the serving layer): no policy step ever turns a joint this far.
DEFAULT_MAX_STEP_RAD = 0.5
# ur_rtde refuses moveJ speeds and accelerations outside these (rtde_control_interface.h,
# UR_JOINT_VELOCITY_MAX and UR_JOINT_ACCELERATION_MAX): refuse them here, before the first move.
_MAX_SPEED_RAD_S = 3.14
_MAX_ACCEL_RAD_S2 = 40.0
# How often a settling arm is asked whether it is steady: one RTDE cycle at 125 Hz.
_STEADY_POLL_S = 0.008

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
# The modes in which the controller moves the arm at all.
_MOVING_SAFETY_MODES = frozenset({1, 2})
# getRobotStatus's bits 0-3 (rtde_receive_interface.h).
_ROBOT_STATUS_BITS = ("power on", "program running", "teach button pressed", "power button pressed")
_PROGRAM_RUNNING_BIT = 1 << 1


class RobotError(RuntimeError):
    """The controller refused a move, stopped during it, or the arm is not where it was sent. The
    message says what happened and the controller's state in words (safety mode, robot status)."""


class RTDEControl(Protocol):
    """The part of ``rtde_control.RTDEControlInterface`` this class uses (ur_rtde's
    ``include/ur_rtde/rtde_control_interface.h`` and ``src/rtde_python_bindings.cpp``)."""

    def moveJ(
        self, q: list[float], speed: float, acceleration: float, asynchronous: bool = False
    ) -> bool: ...

    def isSteady(self) -> bool: ...

    def isConnected(self) -> bool: ...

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

    def isConnected(self) -> bool: ...

    def disconnect(self) -> None: ...


class URRTDERobot:
    """A UR10 driven over RTDE; implements :class:`~services.cell.protocol.Robot`.

    ``host`` is the controller's address. ``speed_rad_s`` and ``accel_rad_s2`` are every moveJ's
    joint speed and acceleration (of the leading joint): the service sends positions, so these are
    the cell's speed limit; keep them low and the controller's reduced mode on. ``max_step_rad`` is
    the most any joint may turn in one ``movej`` without ``long_move=True``.
    ``settle_timeout_s`` bounds the wait for the arm to come to rest after moveJ returns, and
    ``goal_tolerance_rad`` how far any actual joint may then be from its goal.

    ``control`` and ``receive`` are ur_rtde's ``RTDEControlInterface`` and
    ``RTDEReceiveInterface`` when the caller has them already (or a test's fakes); when either is
    None, this class imports ur_rtde and connects to ``host`` itself. Use it as a context manager
    or call :meth:`close`, which stops the control script and disconnects both.
    """

    def __init__(
        self,
        host: str,
        speed_rad_s: float = 0.3,
        accel_rad_s2: float = 0.5,
        max_step_rad: float = DEFAULT_MAX_STEP_RAD,
        *,
        settle_timeout_s: float = 5.0,
        goal_tolerance_rad: float = 1e-3,
        control: RTDEControl | None = None,
        receive: RTDEReceive | None = None,
    ):
        _check_range("speed_rad_s", speed_rad_s, _MAX_SPEED_RAD_S, "rad/s")
        _check_range("accel_rad_s2", accel_rad_s2, _MAX_ACCEL_RAD_S2, "rad/s^2")
        _check_range("max_step_rad", max_step_rad, math.pi, "rad")
        _check_range("settle_timeout_s", settle_timeout_s, math.inf, "s")
        _check_range("goal_tolerance_rad", goal_tolerance_rad, 0.1, "rad")
        self.host = host
        self.speed_rad_s = float(speed_rad_s)
        self.accel_rad_s2 = float(accel_rad_s2)
        self.max_step_rad = float(max_step_rad)
        self.settle_timeout_s = float(settle_timeout_s)
        self.goal_tolerance_rad = float(goal_tolerance_rad)
        self._closed = False
        if control is None or receive is None:
            control, receive = _connect(host, control, receive)
        self._control: RTDEControl = control
        self._receive: RTDEReceive = receive

    # -- Robot ------------------------------------------------------------------------------------

    def joints_rad(self) -> np.ndarray:
        """The actual joint angles (6,), radians, UR convention, as ``getActualQ`` reports them."""
        self._check_open("joints_rad")
        q = np.asarray(self._receive.getActualQ(), dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise RobotError(
                f"UR at {self.host}: getActualQ answered {q.tolist()}, not 6 finite joint angles (rad); "
                f"controller: {self._state()}"
            )
        return q

    def movej(self, q_rad: ArrayLike, *, long_move: bool = False) -> None:
        """Move to ``q_rad`` (6,), radians, and return once the arm is at rest there.

        Refused before anything is sent (ValueError) when the goal is not 6 finite angles inside
        the UR10's limits or, unless ``long_move``, turns a joint more than ``max_step_rad`` from
        the actual joints; refused (RobotError) when the controller is not connected, or is
        protective- or emergency-stopped. Raises RobotError when moveJ fails, the arm stops or does
        not settle, or it settles more than ``goal_tolerance_rad`` from the goal."""
        self._check_open("movej")
        q_goal = np.asarray(q_rad, dtype=float)
        if q_goal.shape != (6,) or not np.all(np.isfinite(q_goal)):
            raise ValueError(
                f"q_rad must be 6 finite joint angles (rad), got shape {q_goal.shape}: {q_goal.tolist()}"
            )
        violation = kinematics.limit_violation(q_goal)
        if violation:
            raise ValueError(f"q_rad: {violation}; nothing was sent")
        self._check_ready()
        q_now = self.joints_rad()
        turn_rad = np.abs(q_goal - q_now)
        if not long_move and turn_rad.max() > self.max_step_rad:
            i = int(turn_rad.argmax())
            raise ValueError(
                f"q_rad turns joint {i} ({kinematics.JOINT_NAMES[i]}) by {turn_rad[i]:.4f} rad (from "
                f"{q_now[i]:.4f} to {q_goal[i]:.4f} rad), more than the {self.max_step_rad} rad one "
                "step may turn (an IK branch change or a wrist flip); nothing was sent. A deliberate "
                "long move, such as going home, is movej(q, long_move=True)"
            )
        try:
            done = self._control.moveJ(
                q_goal.tolist(), self.speed_rad_s, self.accel_rad_s2, asynchronous=False
            )
        except RuntimeError as exc:  # ur_rtde raises when the connection or the control script is gone
            raise RobotError(f"UR at {self.host}: moveJ failed: {exc}; controller: {self._state()}") from exc
        if not done:
            raise RobotError(
                f"UR at {self.host}: moveJ to {np.round(q_goal, 4).tolist()} rad was refused or did "
                f"not complete; controller: {self._state()}"
            )
        self._check_not_stopped("during moveJ")
        self._wait_until_steady()
        q_at = self.joints_rad()
        off_rad = np.abs(q_at - q_goal)
        if off_rad.max() > self.goal_tolerance_rad:
            i = int(off_rad.argmax())
            raise RobotError(
                f"UR at {self.host}: the arm is not where it was sent: joint {i} "
                f"({kinematics.JOINT_NAMES[i]}) is at {q_at[i]:.5f} rad, sent to {q_goal[i]:.5f} rad "
                f"({off_rad[i]:.5f} rad off, tolerance {self.goal_tolerance_rad} rad); "
                f"controller: {self._state()}"
            )

    # -- lifetime ---------------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the control script on the controller and disconnect both interfaces (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            # Leaves the controller free for the pendant or another client; ur_rtde would upload
            # its script again on the next connection.
            self._control.stopScript()
        finally:
            try:
                self._control.disconnect()
            finally:
                self._receive.disconnect()

    def __enter__(self) -> URRTDERobot:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- checks -----------------------------------------------------------------------------------

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise RobotError(f"UR at {self.host}: closed; cannot {what}")

    def _check_ready(self) -> None:
        """Refuse to send to a controller that cannot move the arm now."""
        if not (self._receive.isConnected() and self._control.isConnected()):
            raise RobotError(
                f"UR at {self.host}: not connected (receive {_yes(self._receive.isConnected())}, "
                f"control {_yes(self._control.isConnected())}); nothing was sent: check the network "
                "and that the controller is in remote control, then reconnect"
            )
        self._check_not_stopped("before moveJ; nothing was sent")

    def _check_not_stopped(self, when: str) -> None:
        if self._receive.isEmergencyStopped():
            raise RobotError(
                f"UR at {self.host}: emergency-stopped {when}: release the emergency stop and re-enable "
                f"the arm on the pendant; controller: {self._state()}"
            )
        if self._receive.isProtectiveStopped():
            raise RobotError(
                f"UR at {self.host}: protective stop {when}: find the cause (a collision, a safety "
                f"limit), clear it on the pendant, then check the arm's pose; controller: {self._state()}"
            )

    def _wait_until_steady(self) -> None:
        """moveJ returns when the controller's trajectory ends; the joints may still be settling."""
        deadline = time.monotonic() + self.settle_timeout_s
        while not self._control.isSteady():
            self._check_not_stopped("while settling")
            if time.monotonic() > deadline:
                raise RobotError(
                    f"UR at {self.host}: the arm did not come to rest within {self.settle_timeout_s:g} s "
                    f"after moveJ; controller: {self._state()}"
                )
            time.sleep(_STEADY_POLL_S)

    def _state(self) -> str:
        """The controller's state in words, as the receive interface reports it."""
        mode = int(self._receive.getSafetyMode())
        status = int(self._receive.getRobotStatus())
        bits = [name for i, name in enumerate(_ROBOT_STATUS_BITS) if status & (1 << i)]
        protective, emergency = self._receive.isProtectiveStopped(), self._receive.isEmergencyStopped()
        words = (
            f"safety mode {mode} ({SAFETY_MODES.get(mode, 'unknown')}), robot status {status:#06b} "
            f"({', '.join(bits) or 'power off'}), protective stop {_yes(protective)}, "
            f"emergency stop {_yes(emergency)}"
        )
        if mode in _MOVING_SAFETY_MODES and status & 1 and not status & _PROGRAM_RUNNING_BIT:
            words += (
                " (ur_rtde's control script is not running: a program was started or stopped on the pendant)"
            )
        return words


def _connect(
    host: str, control: RTDEControl | None, receive: RTDEReceive | None
) -> tuple[RTDEControl, RTDEReceive]:
    """ur_rtde's interfaces to ``host``, for the ones the caller did not give."""
    try:
        import rtde_control
        import rtde_receive
    except ImportError as exc:
        raise ImportError(
            "URRTDERobot needs SDU Robotics' ur_rtde (the rtde_control and rtde_receive modules): "
            "pip install 'handeye-rl[ur]'"
        ) from exc
    opened: list[Any] = []
    try:
        if receive is None:
            receive = rtde_receive.RTDEReceiveInterface(host)
            opened.append(receive)
        if control is None:
            # Uploads ur_rtde's control script: the controller must be in remote control.
            control = rtde_control.RTDEControlInterface(host)
            opened.append(control)
    except RuntimeError as exc:
        for interface in opened:
            interface.disconnect()
        raise RobotError(
            f"cannot connect to the UR at {host} over RTDE: {exc} (is the controller reachable, in remote "
            "control, and not held by another RTDE client?)"
        ) from exc
    return control, receive


def _check_range(name: str, value: float, most: float, unit: str) -> None:
    if not (math.isfinite(value) and 0 < value <= most):
        raise ValueError(f"{name} must be a number in (0, {most:g}] {unit}, got {value}")


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"
