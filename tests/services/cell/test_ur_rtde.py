"""URRTDERobot against fakes of ur_rtde's two interfaces: what it reads and sends, in which order,
what it refuses before anything is sent, and how a controller's refusal or stop reaches the caller.

No arm runs here; the fakes answer as a controller would and record every call."""

from __future__ import annotations

import math
import signal
import sys
import types
from typing import Any

import numpy as np
import pytest

from services.cell.cells import RecoveringRobot
from services.cell.protocol import Robot
from services.cell.ur_controller import SAFETY_MODES, move_time_s
from services.cell.ur_rtde import RobotError, URRTDERobot
from services.robot.workspace import HOME_BRANCH_SEED_RAD

HOST = "192.168.1.10"
Q_START_RAD = HOME_BRANCH_SEED_RAD.copy()


class FakeReceive:
    """A fake ``rtde_receive.RTDEReceiveInterface``: method names, argument orders and return types
    as in SDU Robotics' ur_rtde, ``include/ur_rtde/rtde_receive_interface.h`` (read in the public
    GitHub copy medra-ai/ur_rtde). It holds the arm's actual joints and the controller's safety
    state; every call is appended to ``log`` as ``("receive", name, args)``."""

    def __init__(self, log: list[tuple[str, str, Any]], q_rad: np.ndarray):
        self.log = log
        self.q_rad = np.asarray(q_rad, float).copy()
        self.connected = True
        self.protective_stopped = False
        self.emergency_stopped = False
        self.safety_mode = 1  # normal
        self.robot_status = 0b11  # power on, program running
        self.speed_fraction = 1.0  # the pendant's speed slider

    def _call(self, name: str, *args: Any) -> None:
        self.log.append(("receive", name, args))

    def getActualQ(self) -> list[float]:
        self._call("getActualQ")
        return self.q_rad.tolist()

    def isProtectiveStopped(self) -> bool:
        self._call("isProtectiveStopped")
        return self.protective_stopped

    def isEmergencyStopped(self) -> bool:
        self._call("isEmergencyStopped")
        return self.emergency_stopped

    def getSafetyMode(self) -> int:
        self._call("getSafetyMode")
        return self.safety_mode

    def getRobotStatus(self) -> int:
        self._call("getRobotStatus")
        return self.robot_status

    def getTargetSpeedFraction(self) -> float:
        self._call("getTargetSpeedFraction")
        return self.speed_fraction

    def isConnected(self) -> bool:
        self._call("isConnected")
        return self.connected

    def reconnect(self) -> bool:
        self._call("reconnect")
        self.connected = True
        return True

    def disconnect(self) -> None:
        self._call("disconnect")
        self.connected = False


class FakeClock:
    """Time for a robot under test: ``sleep`` moves ``now`` on; nothing waits."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


class FakeControl:
    """A fake ``rtde_control.RTDEControlInterface``: method names, argument orders and defaults as
    in SDU Robotics' ur_rtde, ``include/ur_rtde/rtde_control_interface.h`` and the pybind11 bindings
    ``src/rtde_python_bindings.cpp`` (``moveJ(q, speed=1.05, acceleration=1.4,
    asynchronous=False) -> bool``, ``getAsyncOperationProgress() -> int`` (>= 0 while an async
    move runs, < 0 once it ended), ``isSteady()``, ``stopJ(a=2.0, asynchronous=False)``,
    ``reuploadScript() -> bool``, ``reconnect() -> bool``; read in the public GitHub copy
    medra-ai/ur_rtde). A moveJ puts ``receive``'s arm at the goal plus ``arrive_off_rad``, unless
    ``accept`` is False (refused: the arm stays) or ``protective_stop`` is set (the arm stops halfway
    and the controller reports a protective stop). After a moveJ the progress reads 0 for
    ``running_polls`` polls (inf: a move that never settles), then -1; ``steady`` is what successive
    isSteady calls answer once it ended (then True). ``on_poll`` runs at each progress poll (a test's
    event during the move). stopJ ends the move and notes the clock's time in ``stopped_at``.
    Calls go to ``log`` as ``("control", name, args)``."""

    def __init__(self, log: list[tuple[str, str, Any]], receive: FakeReceive, clock: FakeClock | None = None):
        self.log = log
        self.receive = receive
        self.clock = clock
        self.connected = True
        self.accept = True
        self.protective_stop = False
        self.arrive_off_rad = np.zeros(6)
        self.steady: list[bool] = []
        self.running_polls: float = 1
        self.polls = 0
        self.on_poll: Any = None
        self.stopped_at: float | None = None
        self.reupload_ok = True

    def _call(self, name: str, *args: Any) -> None:
        self.log.append(("control", name, args))

    def moveJ(
        self, q: list[float], speed: float = 1.05, acceleration: float = 1.4, asynchronous: bool = False
    ) -> bool:
        self._call("moveJ", q, speed, acceleration, asynchronous)
        if not self.accept:
            return False
        self.polls = 0
        if self.protective_stop:
            self.receive.q_rad = (self.receive.q_rad + np.asarray(q)) / 2
            self.receive.protective_stopped, self.receive.safety_mode = True, 3
            self.receive.robot_status = 0b01  # a protective stop ends ur_rtde's script
            self.running_polls = 0
            return True
        self.receive.q_rad = np.asarray(q, float) + self.arrive_off_rad
        return True

    def getAsyncOperationProgress(self) -> int:
        self._call("getAsyncOperationProgress")
        self.polls += 1
        if self.on_poll is not None:
            self.on_poll(self.polls)
        return 0 if self.polls <= self.running_polls else -1

    def isSteady(self) -> bool:
        self._call("isSteady")
        return self.steady.pop(0) if self.steady else True

    def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> None:
        self._call("stopJ", a, asynchronous)
        self.running_polls = 0
        if self.clock is not None:
            self.stopped_at = self.clock()

    def isConnected(self) -> bool:
        self._call("isConnected")
        return self.connected

    def reconnect(self) -> bool:
        self._call("reconnect")
        self.connected = True
        return True

    def reuploadScript(self) -> bool:
        self._call("reuploadScript")
        if self.reupload_ok:
            self.receive.robot_status |= 0b10
        return self.reupload_ok

    def stopScript(self) -> None:
        self._call("stopScript")

    def disconnect(self) -> None:
        self._call("disconnect")
        self.connected = False


@pytest.fixture
def log() -> list[tuple[str, str, Any]]:
    return []


@pytest.fixture
def receive(log) -> FakeReceive:
    return FakeReceive(log, Q_START_RAD)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def control(log, receive, clock) -> FakeControl:
    return FakeControl(log, receive, clock)


@pytest.fixture
def robot(control, receive, clock) -> URRTDERobot:
    return URRTDERobot(HOST, control=control, receive=receive, clock=clock, sleep=clock.sleep)


def names(log: list[tuple[str, str, Any]]) -> list[str]:
    return [f"{interface}.{name}" for interface, name, _ in log]


def sent(log: list[tuple[str, str, Any]]) -> list[tuple[Any, ...]]:
    return [args for interface, name, args in log if name == "moveJ"]


def step(joint: int, turn_rad: float) -> np.ndarray:
    q = Q_START_RAD.copy()
    q[joint] += turn_rad
    return q


# -- a normal move --------------------------------------------------------------------------------


def test_is_a_robot_and_reads_the_actual_joints(robot, receive):
    assert isinstance(robot, Robot)
    q = robot.joints_rad()
    assert q.shape == (6,) and q.dtype == float
    np.testing.assert_array_equal(q, Q_START_RAD)


SAFETY = ["receive.getSafetyMode", "receive.isEmergencyStopped", "receive.isProtectiveStopped"]
POLL = ["receive.isConnected", "control.isConnected", *SAFETY, "control.getAsyncOperationProgress"]


def test_a_move_checks_the_controller_sends_one_asynchronous_movej_then_follows_it_to_rest(
    robot, control, log, clock
):
    control.running_polls = 2  # the move runs for two polls, then settles after one more
    control.steady = [False, True]
    goal = step(1, 0.2)
    robot.movej(goal)
    assert names(log) == [
        # before: connected, in a moving safety mode, where the arm is (the step rule's reference)
        "receive.isConnected",
        "control.isConnected",
        *SAFETY,
        "receive.getActualQ",
        "receive.getTargetSpeedFraction",  # the speed slider, for the move's bound
        "control.moveJ",
        # during: each poll checks the link and the safety mode, then the move's progress
        *POLL,
        *POLL,
        *POLL,
        "control.isSteady",  # ended, not yet at rest
        *POLL,
        "control.isSteady",
        # after: still in a moving mode, and at the goal
        *SAFETY,
        "receive.getActualQ",
    ]
    [(q, speed, acceleration, asynchronous)] = sent(log)
    assert type(q) is list and q == goal.tolist()  # a plain list of floats, as the binding takes
    assert (speed, acceleration, asynchronous) == (0.3, 0.5, True)  # the defaults; asynchronous
    assert "control.stopJ" not in names(log)
    np.testing.assert_allclose(robot.joints_rad(), goal)


def test_a_move_that_has_not_started_at_the_first_poll_is_waited_for(robot, control, receive, log):
    """The control script starts its move thread after moveJ returns: a negative progress and a
    steady arm away from the goal are a move not yet begun, not one that ended."""
    goal = step(0, 0.1)
    control.running_polls = 0
    real_move = control.moveJ

    def move_later(q, speed, acceleration, asynchronous):
        accepted = real_move(q, speed, acceleration, asynchronous)
        receive.q_rad = Q_START_RAD.copy()  # not moved yet
        control.running_polls, control.polls = 3, -2  # starts at the third poll, runs for two

        def arrive(polls: int) -> None:
            if polls == 1:
                receive.q_rad = goal.copy()

        control.on_poll = arrive
        return accepted

    control.moveJ = move_later
    robot.movej(goal)
    np.testing.assert_allclose(robot.joints_rad(), goal)
    assert "control.stopJ" not in names(log)


def test_move_time_is_the_trapezoid_or_the_triangle():
    assert move_time_s(1.0, 0.5, 1.0) == pytest.approx(1.0 / 0.5 + 0.5)  # ramps 0.25 rad, cruise
    assert move_time_s(0.01, 0.5, 1.0) == pytest.approx(2 * np.sqrt(0.01))  # never at speed


def test_the_configured_speed_and_acceleration_are_sent(control, receive, log):
    robot = URRTDERobot(HOST, speed_rad_s=0.1, accel_rad_s2=0.2, control=control, receive=receive)
    robot.movej(step(0, 0.1))  # on the wall clock: the fake's move ends at its first poll
    [(_, speed, acceleration, _)] = sent(log)
    assert (speed, acceleration) == (0.1, 0.2)


@pytest.mark.parametrize(("speed", "accel"), [(0.0, 0.5), (3.5, 0.5), (0.3, float("nan")), (0.3, 50.0)])
def test_speeds_outside_what_ur_rtde_takes_are_refused_at_construction(control, receive, speed, accel):
    with pytest.raises(ValueError, match=r"must be a number in \(0, "):
        URRTDERobot(HOST, speed_rad_s=speed, accel_rad_s2=accel, control=control, receive=receive)


# -- refused before anything is sent --------------------------------------------------------------


def test_the_step_rule_refuses_before_anything_is_sent(robot, log):
    with pytest.raises(ValueError) as refused:
        robot.movej(step(2, 0.6))
    message = str(refused.value)
    assert "joint 2 (elbow)" in message and "by 0.6000 rad" in message and "more than the 0.5 rad" in message
    assert f"from {Q_START_RAD[2]:.4f} to {Q_START_RAD[2] + 0.6:.4f} rad" in message
    assert "long_move=True" in message and "nothing was sent" in message
    assert sent(log) == []


def test_a_long_move_says_so_and_is_sent_with_the_same_speed(robot, log):
    goal = step(0, -1.5)
    robot.movej(goal, long_move=True)
    [(q, speed, acceleration, asynchronous)] = sent(log)
    assert q == goal.tolist() and (speed, acceleration, asynchronous) == (0.3, 0.5, True)


def test_a_tighter_step_limit_is_the_cells_own(control, receive, log):
    robot = URRTDERobot(HOST, max_step_rad=0.1, control=control, receive=receive)
    with pytest.raises(ValueError, match=r"joint 4 \(wrist_2\) by 0.1500 rad .*, more than the 0.1 rad"):
        robot.movej(step(4, -0.15))
    assert sent(log) == []


def test_a_goal_outside_the_limits_is_refused_before_anything_is_sent(robot, log):
    with pytest.raises(ValueError, match=r"joint 2 \(elbow\) is 3.5000 rad, outside the UR10's limits"):
        robot.movej(step(2, 3.5 - Q_START_RAD[2]))
    assert sent(log) == []


@pytest.mark.parametrize(
    "goal", [[0.0, -1.0, float("nan"), -1.5, -1.57, 0.0], [0.0, -1.0, 1.0], np.inf * np.ones(6)]
)
def test_a_goal_that_is_not_six_finite_angles_is_refused_before_anything_is_read(robot, log, goal):
    with pytest.raises(ValueError, match="must be 6 finite joint angles"):
        robot.movej(goal)
    assert log == []


def test_a_reading_that_is_not_six_finite_angles_is_refused(robot, receive, log):
    receive.q_rad[3] = np.nan
    with pytest.raises(RobotError, match=r"getActualQ answered .*nan.*not 6 finite joint angles"):
        robot.joints_rad()
    with pytest.raises(RobotError, match="not 6 finite joint angles"):
        robot.movej(Q_START_RAD)
    assert sent(log) == []


@pytest.mark.parametrize("mode", sorted(set(SAFETY_MODES) - {1, 2}) + [0, 14])
def test_every_safety_mode_but_normal_and_reduced_is_refused_by_name_before_anything_is_sent(
    robot, receive, log, mode
):
    receive.safety_mode = mode
    with pytest.raises(RobotError) as refused:
        robot.movej(step(0, 0.1))
    name = SAFETY_MODES.get(mode, f"unknown safety mode {mode}")
    message = str(refused.value)
    assert f"UR at {HOST}: {name} before moveJ; nothing was sent" in message
    assert "the arm moves only in normal or reduced safety mode" in message
    assert f"safety mode {mode} (" in message and refused.value.safety_mode == mode
    assert sent(log) == []


@pytest.mark.parametrize("mode", [1, 2])
def test_normal_and_reduced_mode_move(robot, receive, log, mode):
    receive.safety_mode = mode
    robot.movej(step(0, 0.1))
    assert len(sent(log)) == 1


@pytest.mark.parametrize(
    ("flag", "expected"),
    [
        ("protective_stopped", r"protective stop before moveJ; nothing was sent.*clear the stop on"),
        ("emergency_stopped", r"emergency-stopped before moveJ; nothing was sent.*release the emergency"),
    ],
)
def test_a_stop_flag_is_refused_even_when_the_mode_reads_normal(robot, receive, log, flag, expected):
    setattr(receive, flag, True)
    with pytest.raises(RobotError, match=expected):
        robot.movej(step(0, 0.1))
    assert sent(log) == []


def test_a_lost_connection_is_refused_before_anything_is_sent(robot, control, log):
    control.connected = False
    expected = r"not connected before moveJ; nothing was sent \(receive yes, control no\)\. Check"
    with pytest.raises(RobotError, match=expected):
        robot.movej(step(0, 0.1))
    assert sent(log) == []


# -- what the controller does with a move ---------------------------------------------------------


def test_a_refused_movej_raises_with_the_controllers_reason(robot, control, receive):
    control.accept = False
    receive.robot_status = 0b01  # powered, but ur_rtde's script is no longer running
    with pytest.raises(RobotError) as refused:
        robot.movej(step(0, 0.1))
    message = str(refused.value)
    assert "moveJ to" in message and "was refused" in message
    assert "safety mode 1 (normal)" in message and "robot status 0b0001 (power on)" in message
    assert "control script is not running" in message


@pytest.mark.parametrize("mode", sorted(set(SAFETY_MODES) - {1, 2}))
def test_a_controller_that_leaves_a_moving_mode_during_the_move_is_stopped(
    robot, control, receive, log, mode
):
    control.running_polls = 10

    def leave(polls: int) -> None:
        if polls == 3:
            receive.safety_mode = mode

    control.on_poll = leave
    with pytest.raises(RobotError) as stopped:
        robot.movej(step(1, 0.3))
    assert f"{SAFETY_MODES[mode]} during the move" in str(stopped.value)
    assert stopped.value.safety_mode == mode
    assert names(log)[-1] == "control.stopJ" and log[-1][2] == (2.0, False)  # stopped, then raised


def test_a_protective_stop_during_the_move_raises_with_the_controllers_state(robot, control, log):
    control.protective_stop = True
    with pytest.raises(RobotError) as stopped:
        robot.movej(step(1, 0.3))
    message = str(stopped.value)
    assert "protective stop during the move" in message and "clear the stop on the pendant" in message
    assert "safety mode 3 (protective stop)" in message and "protective stop yes" in message
    assert stopped.value.safety_mode == 3
    assert "control.getAsyncOperationProgress" not in names(log)  # no wait for an arm that stopped
    assert names(log)[-1] == "control.stopJ"


def test_an_arm_that_is_not_where_it_was_sent_raises(robot, control):
    control.arrive_off_rad = np.array([0.004, 0, 0, 0, 0, 0])
    goal = step(0, 0.2)
    with pytest.raises(RobotError) as off:
        robot.movej(goal)
    message = str(off.value)
    assert "the arm is not where it was sent: joint 0 (shoulder_pan)" in message
    assert f"is at {goal[0] + 0.004:.5f} rad, sent to {goal[0]:.5f} rad" in message
    assert "tolerance 0.001 rad" in message


def test_a_move_that_never_settles_is_stopped_within_its_bound_and_a_second(robot, control, clock, log):
    control.running_polls = math.inf
    started = clock.now
    turn = 0.4
    with pytest.raises(RobotError) as late:
        robot.movej(step(3, turn))
    bound = move_time_s(turn, 0.3, 0.5) + 5.0  # the trajectory at full speed, plus settle_timeout_s
    assert f"did not come to rest within its bound of {bound:.2f} s" in str(late.value)
    assert "stopJ was sent" in str(late.value)
    assert control.stopped_at is not None and control.stopped_at - started <= bound + 1.0
    assert control.stopped_at - started >= bound  # not before its bound
    assert names(log)[-1] == "control.stopJ"


def test_the_bound_follows_the_pendants_speed_slider(robot, control, receive, clock):
    receive.speed_fraction = 0.5
    control.running_polls = math.inf
    started = clock.now
    with pytest.raises(RobotError, match="within its bound of"):
        robot.movej(step(3, 0.4))
    bound = move_time_s(0.4, 0.3, 0.5) / 0.5 + 5.0
    assert bound <= control.stopped_at - started <= bound + 1.0


def test_an_arm_that_does_not_come_to_rest_after_its_move_is_stopped(robot, control, clock):
    control.steady = [False] * 100_000
    with pytest.raises(RobotError, match=r"did not come to rest within its bound"):
        robot.movej(step(0, 0.1))
    assert control.stopped_at is not None


def test_a_connection_lost_during_the_move_stops_and_says_the_arm_may_still_move(robot, control, log):
    control.running_polls = 10

    def drop(polls: int) -> None:
        if polls == 2:
            control.connected = False

    control.on_poll = drop
    with pytest.raises(RobotError) as lost:
        robot.movej(step(0, 0.1))
    message = str(lost.value)
    assert "not connected during the move (receive yes, control no)" in message
    assert "the arm may still be moving; stop it on the pendant" in message
    assert names(log)[-1] == "control.stopJ"  # tried all the same


def test_ur_rtde_failing_during_the_move_stops_the_arm_and_a_failed_stop_is_noted(robot, control, log):
    def fail(polls: int) -> None:
        raise RuntimeError("RTDE: connection reset by peer")

    def stop_fails(a: float = 2.0, asynchronous: bool = False) -> None:
        log.append(("control", "stopJ", (a, asynchronous)))
        raise RuntimeError("RTDE: not connected")

    control.on_poll = fail
    control.stopJ = stop_fails
    with pytest.raises(RobotError) as failed:
        robot.movej(step(0, 0.1))
    assert "ur_rtde failed during the move: RTDE: connection reset by peer" in str(failed.value)
    [note] = failed.value.__notes__
    assert "stopJ failed too (RTDE: not connected): the arm may still be moving" in note
    called = names(log)
    assert called[called.index("control.getAsyncOperationProgress") + 1] == "control.stopJ"  # at once


def test_ctrl_c_during_the_move_stops_the_arm_before_it_is_raised(robot, control, log):
    control.running_polls = 10

    def interrupt(polls: int) -> None:
        if polls == 3:
            raise KeyboardInterrupt

    control.on_poll = interrupt
    with pytest.raises(KeyboardInterrupt):
        robot.movej(step(0, 0.1))
    assert names(log)[-1] == "control.stopJ" and log[-1][2] == (2.0, False)  # blocking: at rest


def test_sigint_during_the_move_stops_the_arm_then_handeye_drive_exits_130_with_one_line(
    monkeypatch, robot, control, log, capsys
):
    """SIGINT as Python delivers it (its default handler raises KeyboardInterrupt in the main
    thread), sent while the fake controller is polled mid-move, through ``handeye drive``."""
    from handeye.cli import main

    control.running_polls = 10

    def signal_me(polls: int) -> None:
        if polls == 2:
            signal.raise_signal(signal.SIGINT)

    control.on_poll = signal_me

    def drive(*args: Any, **kwargs: Any) -> dict[str, Any]:
        robot.movej(step(0, 0.1))
        raise AssertionError("the move was not interrupted")

    monkeypatch.setattr("services.cell.drive.drive", drive)
    code = main(["drive", "--api", "http://127.0.0.1:9", "--model", "m", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 130
    assert err == ["handeye drive: interrupted (Ctrl-C); any move under way was stopped"]
    assert "control.stopJ" in names(log) and "control.moveJ" in names(log)


# -- recovery -------------------------------------------------------------------------------------


def test_recover_after_a_cleared_protective_stop_uploads_the_script_and_the_next_move_goes(
    robot, control, receive, log
):
    control.protective_stop = True
    with pytest.raises(RobotError):
        robot.movej(step(1, 0.3))
    with pytest.raises(RobotError, match="protective stop before recovery; nothing was uploaded"):
        robot.recover()  # not cleared yet
    assert "control.reuploadScript" not in names(log)
    receive.protective_stopped, receive.safety_mode = False, 1  # cleared on the pendant
    control.protective_stop = False
    assert robot.recover() == ["ur_rtde's control script uploaded again"]
    assert robot.recover() == []  # running again: nothing to do
    robot.movej(step(1, 0.3))
    np.testing.assert_allclose(robot.joints_rad(), step(1, 0.3))


def test_recover_reconnects_a_lost_interface(robot, control, receive, log):
    control.connected = False
    assert robot.recover() == ["control interface reconnected"]
    assert "control.reconnect" in names(log)


def test_a_failed_reupload_says_what_to_check(robot, control, receive):
    receive.robot_status = 0b01
    control.reupload_ok = False
    with pytest.raises(RobotError, match="uploading ur_rtde's control script again failed: is the"):
        robot.recover()


def test_drive_asks_a_person_to_clear_a_protective_stop_then_recovers_and_sends_the_move_again(
    robot, control, receive, log
):
    control.protective_stop = True
    asked: list[str] = []

    def person(prompt: str) -> str:
        asked.append(prompt)
        receive.protective_stopped, receive.safety_mode = False, 1  # they clear it
        control.protective_stop = False
        return ""

    goal = step(1, 0.3)
    RecoveringRobot(robot, person).movej(goal)
    assert len(asked) == 1 and "protective stop during the move" in asked[0]
    assert "press Enter to recover and go on" in asked[0]
    assert names(log).count("control.reuploadScript") == 1 and len(sent(log)) == 2
    np.testing.assert_allclose(robot.joints_rad(), goal)


def test_drive_raises_other_stops_and_a_person_who_answers_q(robot, control, receive, log):
    receive.safety_mode = 5  # safeguard stop: not a protective stop a person clears and resumes
    with pytest.raises(RobotError, match="safeguard stop before moveJ"):
        RecoveringRobot(robot, lambda prompt: "").movej(step(0, 0.1))
    receive.safety_mode = 1
    control.protective_stop = True
    with pytest.raises(RobotError, match="protective stop during the move"):
        RecoveringRobot(robot, lambda prompt: "q").movej(step(0, 0.1))
    assert "control.reuploadScript" not in names(log)


# -- lifetime -------------------------------------------------------------------------------------


def test_close_stops_the_script_and_disconnects_both_once(robot, log):
    robot.close()
    robot.close()
    assert names(log) == ["control.stopScript", "control.disconnect", "receive.disconnect"]
    with pytest.raises(RobotError, match="closed; cannot movej"):
        robot.movej(Q_START_RAD)


def test_a_context_manager_closes_on_the_way_out(control, receive, log):
    with pytest.raises(ValueError), URRTDERobot(HOST, control=control, receive=receive) as robot:
        robot.movej(step(5, 1.0))
    assert names(log)[-3:] == ["control.stopScript", "control.disconnect", "receive.disconnect"]


def _fake_ur_rtde(monkeypatch, log, control_error: str | None = None) -> None:
    """ur_rtde's two modules, each with its interface class, as ``import rtde_control`` finds them."""

    def control_interface(hostname: str, *args: Any) -> FakeControl:
        log.append(("rtde_control", "RTDEControlInterface", (hostname, *args)))
        if control_error:
            raise RuntimeError(control_error)
        return FakeControl(log, receiver)

    def receive_interface(hostname: str, *args: Any) -> FakeReceive:
        log.append(("rtde_receive", "RTDEReceiveInterface", (hostname, *args)))
        return receiver

    receiver = FakeReceive(log, Q_START_RAD)
    monkeypatch.setitem(
        sys.modules, "rtde_control", types.SimpleNamespace(RTDEControlInterface=control_interface)
    )
    monkeypatch.setitem(
        sys.modules, "rtde_receive", types.SimpleNamespace(RTDEReceiveInterface=receive_interface)
    )


def test_without_injected_interfaces_it_connects_to_the_host(monkeypatch, log):
    _fake_ur_rtde(monkeypatch, log)
    robot = URRTDERobot(HOST)
    assert [(module, args) for module, _, args in log] == [
        ("rtde_receive", (HOST,)),
        ("rtde_control", (HOST,)),
    ]
    robot.movej(step(0, 0.1))
    assert len(sent(log)) == 1


def test_a_failed_connection_says_which_host_and_leaves_nothing_connected(monkeypatch, log):
    _fake_ur_rtde(monkeypatch, log, control_error="ur_rtde: Failed to start control script, before timeout")
    with pytest.raises(
        RobotError, match=rf"cannot connect to the UR at {HOST} over RTDE: ur_rtde: Failed .*remote"
    ):
        URRTDERobot(HOST)
    assert names(log)[-1] == "receive.disconnect"


def test_without_ur_rtde_the_message_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # what an absent module looks like to import
    with pytest.raises(ImportError, match=r"pip install 'handeye-rl\[ur\]'"):
        URRTDERobot(HOST)
