"""A real UR10 as a :class:`~services.cell.protocol.Robot`, over SDU Robotics' ur_rtde.

    with URRTDERobot("192.168.1.10") as robot:           # pip install 'handeye-rl[ur]'
        robot.movej(home_joints_rad, long_move=True)      # going home: a deliberate long move
        robot.movej(answer["joint_goals_rad"])            # a policy step: at most 0.5 rad a joint

ur_rtde's two interfaces do the work: ``RTDEReceiveInterface`` reads the controller's state
(``getActualQ``, ``getSafetyMode``, ``isProtectiveStopped``, ``isEmergencyStopped``,
``getRobotStatus``, ``getTargetSpeedFraction``) and ``RTDEControlInterface`` moves the arm
(``moveJ``, ``getAsyncOperationProgress``, ``isSteady``, ``stopJ``). Every ``movej`` is checked
before anything is sent (a goal of 6 finite angles inside the UR10's limits, no joint turning more
than ``max_step_rad``, a controller that is connected and in normal or reduced safety mode: every
other safety mode is refused by its name), sent as one asynchronous ``moveJ`` at the configured
joint speed and acceleration, and followed until the arm is at rest: each poll checks the
connection and the safety mode, and a move that outlasts its bound (its trajectory's time at the
pendant's speed slider, plus ``settle_timeout_s``) or whose controller leaves normal or reduced
mode is stopped with ``stopJ``. Ctrl-C (KeyboardInterrupt) or any other exception while the arm
moves sends ``stopJ`` first and is then raised. After the move the safety mode is checked again
and the arm must be at the goal. A goal this class refuses is a ValueError and nothing is sent; a
controller that refuses, stops or does not arrive is a :class:`RobotError` whose message has the
controller's own state in words and what to do.

After a protective stop is cleared on the pendant, :meth:`URRTDERobot.recover` reconnects what
lost its connection and uploads ur_rtde's control script again (a protective stop ends it), and
the session can go on; ``handeye drive`` asks the person at the cell and does so
(:class:`services.cell.cells.RecoveringRobot`).

It has not run on a real arm here, nor on URSim: tests/services/cell/test_ur_rtde.py drives it
through fakes of ur_rtde's two interfaces (the calls and their order recorded, time on a fake
clock), written from ur_rtde's headers and control script, not from a controller's behaviour.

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
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from services.cell.ur_controller import (
    MOVING_SAFETY_MODES,
    PROGRAM_RUNNING_BIT,
    PROTECTIVE_STOP,
    ROBOT_STATUS_BITS,
    SAFETY_MODES,
    WHAT_TO_DO,
    RTDEControl,
    RTDEReceive,
    move_time_s,
)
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

# A move's bound takes the pendant's speed slider into account down to this fraction: a slider
# below it is treated as at it, and so such a slow move is stopped at its bound.
_MIN_SPEED_FRACTION = 0.05


class RobotError(RuntimeError):
    """The controller refused a move, stopped during it, or the arm is not where it was sent. The
    message says what happened and the controller's state in words (safety mode, robot status).
    ``safety_mode`` is getSafetyMode's value when that was the reason (3: a protective stop, which
    :meth:`URRTDERobot.recover` can resume from once it is cleared), else None."""

    def __init__(self, message: str, safety_mode: int | None = None):
        super().__init__(message)
        self.safety_mode = safety_mode


class URRTDERobot:
    """A UR10 driven over RTDE; implements :class:`~services.cell.protocol.Robot`.

    ``host`` is the controller's address. ``speed_rad_s`` and ``accel_rad_s2`` are every moveJ's
    joint speed and acceleration (of the leading joint): the service sends positions, so these are
    the cell's speed limit; keep them low and the controller's reduced mode on. ``max_step_rad`` is
    the most any joint may turn in one ``movej`` without ``long_move=True``.
    ``settle_timeout_s`` is each move's margin: a move is stopped (stopJ) when it has not come to
    rest within its trajectory's time (from its joint distance, speed and acceleration, at the
    pendant's speed slider) plus this. ``goal_tolerance_rad`` is how far any actual joint may then
    be from its goal. ``stop_decel_rad_s2`` is stopJ's deceleration (ur_rtde's default).

    ``control`` and ``receive`` are ur_rtde's ``RTDEControlInterface`` and
    ``RTDEReceiveInterface`` when the caller has them already (or a test's fakes); when either is
    None, this class imports ur_rtde and connects to ``host`` itself. ``clock`` and ``sleep`` are
    the time a move is followed by (a test's fake clock). Use it as a context manager or call
    :meth:`close`, which stops the control script and disconnects both.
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
        stop_decel_rad_s2: float = 2.0,
        control: RTDEControl | None = None,
        receive: RTDEReceive | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        _check_range("speed_rad_s", speed_rad_s, _MAX_SPEED_RAD_S, "rad/s")
        _check_range("accel_rad_s2", accel_rad_s2, _MAX_ACCEL_RAD_S2, "rad/s^2")
        _check_range("max_step_rad", max_step_rad, math.pi, "rad")
        _check_range("settle_timeout_s", settle_timeout_s, math.inf, "s")
        _check_range("goal_tolerance_rad", goal_tolerance_rad, 0.1, "rad")
        _check_range("stop_decel_rad_s2", stop_decel_rad_s2, _MAX_ACCEL_RAD_S2, "rad/s^2")
        self.host = host
        self.speed_rad_s = float(speed_rad_s)
        self.accel_rad_s2 = float(accel_rad_s2)
        self.max_step_rad = float(max_step_rad)
        self.settle_timeout_s = float(settle_timeout_s)
        self.goal_tolerance_rad = float(goal_tolerance_rad)
        self.stop_decel_rad_s2 = float(stop_decel_rad_s2)
        self._clock = clock
        self._sleep = sleep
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
        the actual joints; refused (RobotError) when the controller is not connected or not in
        normal or reduced safety mode. Raises RobotError, after stopJ, when the move outlasts its
        bound, the safety mode leaves normal or reduced, or the connection is lost; and when moveJ
        is refused or the arm settles more than ``goal_tolerance_rad`` from the goal. Any other
        exception while the arm moves (KeyboardInterrupt too) sends stopJ and is raised."""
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
        bound_s = self._bound_s(float(turn_rad.max()))
        self._send(q_goal)
        try:
            self._follow(q_goal, bound_s)
        except BaseException as exc:
            # Whatever ended the wait (a bound, a stop, a lost link, Ctrl-C), the arm may be moving.
            failed_stop = self._stop_arm()
            if isinstance(exc, RuntimeError) and not isinstance(exc, RobotError):
                # ur_rtde raises RuntimeError when the link or the control script is gone.
                exc = RobotError(
                    f"UR at {self.host}: ur_rtde failed during the move: {exc}; stopJ was sent; "
                    f"controller: {self._state_or_why()}"
                ).with_traceback(exc.__traceback__)
            if failed_stop:
                exc.add_note(failed_stop)
            raise exc
        self._check_safety("after moveJ")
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

    # -- recovery ---------------------------------------------------------------------------------

    def recover(self) -> list[str]:
        """Resume after a stop that a person has cleared on the pendant (a protective stop, say):
        reconnect an interface that lost its connection, check the controller is back in normal or
        reduced safety mode (RobotError naming the mode if not: nothing is uploaded), and upload
        ur_rtde's control script again if it is not running (a protective stop ends it). Returns
        what was done, in words (empty when nothing was needed). No move is sent."""
        self._check_open("recover")
        done: list[str] = []
        for name, interface in (("receive", self._receive), ("control", self._control)):
            if not interface.isConnected():
                if not interface.reconnect():
                    raise RobotError(
                        f"UR at {self.host}: the {name} interface could not reconnect: check the "
                        "network and that the controller is in remote control"
                    )
                done.append(f"{name} interface reconnected")
        self._check_safety("before recovery; nothing was uploaded")
        if not int(self._receive.getRobotStatus()) & PROGRAM_RUNNING_BIT:
            if not self._control.reuploadScript():
                raise RobotError(
                    f"UR at {self.host}: uploading ur_rtde's control script again failed: is the "
                    f"controller in remote control, with no program running? controller: {self._state()}"
                )
            done.append("ur_rtde's control script uploaded again")
        return done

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

    # -- a move -----------------------------------------------------------------------------------

    def _bound_s(self, turn_rad: float) -> float:
        """How long a move of ``turn_rad`` (the leading joint's) may take before it is stopped: its
        trajectory's time, slowed by the pendant's speed slider, plus ``settle_timeout_s``."""
        fraction = float(self._receive.getTargetSpeedFraction())
        if not math.isfinite(fraction):
            fraction = _MIN_SPEED_FRACTION
        fraction = min(max(fraction, _MIN_SPEED_FRACTION), 1.0)
        return move_time_s(turn_rad, self.speed_rad_s, self.accel_rad_s2) / fraction + self.settle_timeout_s

    def _send(self, q_goal: np.ndarray) -> None:
        """One asynchronous moveJ: it returns once the controller has the move, so this process
        can stop it (a blocking moveJ holds the caller up to ur_rtde's 300 s timeout)."""
        try:
            accepted = self._control.moveJ(
                q_goal.tolist(), self.speed_rad_s, self.accel_rad_s2, asynchronous=True
            )
        except RuntimeError as exc:  # ur_rtde raises when the connection or the control script is gone
            raise RobotError(f"UR at {self.host}: moveJ failed: {exc}; controller: {self._state()}") from exc
        if not accepted:
            raise RobotError(
                f"UR at {self.host}: moveJ to {np.round(q_goal, 4).tolist()} rad was refused; "
                f"controller: {self._state()}"
            )

    def _follow(self, q_goal: np.ndarray, bound_s: float) -> None:
        """Poll the move until the arm is at rest, checking the link and the safety mode each cycle.

        The move is done when ur_rtde's async progress is negative (its move thread has ended) and
        the arm is steady. The control script starts that thread after moveJ has returned
        (scripts/rtde_control.script), so the first polls may see the progress of no move yet: a
        move counts as done only once it was seen running, or the arm is already at the goal."""
        deadline = self._clock() + bound_s
        seen_running = False
        while True:
            self._check_connected("during the move", moving=True)
            self._check_safety("during the move")
            running = self._control.getAsyncOperationProgress() >= 0 or not self._control.isSteady()
            seen_running = seen_running or running
            if not running and (seen_running or self._at(q_goal)):
                return
            if self._clock() > deadline:
                raise RobotError(
                    f"UR at {self.host}: the move did not come to rest within its bound of {bound_s:.2f} s "
                    f"(its trajectory at the speed slider plus settle_timeout_s {self.settle_timeout_s:g} s)"
                    f"; stopJ was sent; controller: {self._state()}"
                )
            self._sleep(_STEADY_POLL_S)

    def _at(self, q_goal: np.ndarray) -> bool:
        return bool(np.abs(self.joints_rad() - q_goal).max() <= self.goal_tolerance_rad)

    def _stop_arm(self) -> str | None:
        """stopJ, blocking until the arm is at rest. None once sent; when it fails (the link is
        gone), a note for the error the person sees: the arm may still be moving."""
        try:
            self._control.stopJ(self.stop_decel_rad_s2, False)
        except Exception as exc:  # noqa: BLE001 - noted on the error that is raised
            return (
                f"UR at {self.host}: stopJ failed too ({exc}): the arm may still be moving; stop it "
                "on the pendant"
            )
        return None

    # -- checks -----------------------------------------------------------------------------------

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise RobotError(f"UR at {self.host}: closed; cannot {what}")

    def _check_ready(self) -> None:
        """Refuse to send to a controller that cannot move the arm now."""
        self._check_connected("before moveJ; nothing was sent", moving=False)
        self._check_safety("before moveJ; nothing was sent")

    def _check_connected(self, when: str, *, moving: bool) -> None:
        receive, control = self._receive.isConnected(), self._control.isConnected()
        if not (receive and control):
            # Nothing on the controller stops a move whose sender is gone: a person must.
            warning = ": the arm may still be moving; stop it on the pendant" if moving else ""
            raise RobotError(
                f"UR at {self.host}: not connected {when} (receive {_yes(receive)}, control "
                f"{_yes(control)}){warning}. Check the network and that the controller is in remote "
                "control, then recover (URRTDERobot.recover reconnects)"
            )

    def _check_safety(self, when: str) -> None:
        """Refuse any safety mode but normal and reduced, by name; the stop flags are checked too,
        so a controller whose mode and flags disagree is refused either way."""
        mode = int(self._receive.getSafetyMode())
        if mode not in MOVING_SAFETY_MODES:
            name = SAFETY_MODES.get(mode, f"unknown safety mode {mode}")
            what_to_do = WHAT_TO_DO.get(mode, "read the pendant's log")
            raise RobotError(
                f"UR at {self.host}: {name} {when}: the arm moves only in normal or reduced safety "
                f"mode; {what_to_do}; controller: {self._state()}",
                safety_mode=mode,
            )
        if self._receive.isEmergencyStopped():
            raise RobotError(
                f"UR at {self.host}: emergency-stopped {when}: release the emergency stop and re-enable "
                f"the arm on the pendant; controller: {self._state()}",
                safety_mode=mode,
            )
        if self._receive.isProtectiveStopped():
            raise RobotError(
                f"UR at {self.host}: protective stop {when}: {WHAT_TO_DO[PROTECTIVE_STOP]}; "
                f"controller: {self._state()}",
                safety_mode=PROTECTIVE_STOP,
            )

    def _state_or_why(self) -> str:
        """The controller's state, or why it cannot be read (the link that failed)."""
        try:
            return self._state()
        except RuntimeError as exc:
            return f"unreadable ({exc})"

    def _state(self) -> str:
        """The controller's state in words, as the receive interface reports it."""
        mode = int(self._receive.getSafetyMode())
        status = int(self._receive.getRobotStatus())
        bits = [name for i, name in enumerate(ROBOT_STATUS_BITS) if status & (1 << i)]
        protective, emergency = self._receive.isProtectiveStopped(), self._receive.isEmergencyStopped()
        words = (
            f"safety mode {mode} ({SAFETY_MODES.get(mode, 'unknown')}), robot status {status:#06b} "
            f"({', '.join(bits) or 'power off'}), protective stop {_yes(protective)}, "
            f"emergency stop {_yes(emergency)}"
        )
        if mode in MOVING_SAFETY_MODES and status & 1 and not status & PROGRAM_RUNNING_BIT:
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
