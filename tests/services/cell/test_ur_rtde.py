"""URRTDERobot against fakes of ur_rtde's two interfaces: what it reads and sends, in which order,
what it refuses before anything is sent, and how a controller's refusal or stop reaches the caller.

No arm runs here; the fakes answer as a controller would and record every call."""

from __future__ import annotations

import sys
import types
from typing import Any

import numpy as np
import pytest

from services.cell.protocol import Robot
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


class FakeControl:
    """A fake ``rtde_control.RTDEControlInterface``: method names, argument orders and defaults as
    in SDU Robotics' ur_rtde, ``include/ur_rtde/rtde_control_interface.h`` and the pybind11 bindings
    ``src/rtde_python_bindings.cpp`` (``moveJ(q, speed=1.05, acceleration=1.4,
    asynchronous=False) -> bool``, ``isSteady()``, ``stopJ(a=2.0, asynchronous=False)``; read in the
    public GitHub copy medra-ai/ur_rtde). A moveJ puts ``receive``'s arm at the goal plus
    ``arrive_off_rad``, unless ``accept`` is False (refused: the arm stays) or ``protective_stop`` is
    set (the arm stops halfway and the controller reports a protective stop). ``steady`` is what
    successive isSteady calls answer (then True). Calls go to ``log`` as ``("control", name, args)``."""

    def __init__(self, log: list[tuple[str, str, Any]], receive: FakeReceive):
        self.log = log
        self.receive = receive
        self.connected = True
        self.accept = True
        self.protective_stop = False
        self.arrive_off_rad = np.zeros(6)
        self.steady: list[bool] = []

    def _call(self, name: str, *args: Any) -> None:
        self.log.append(("control", name, args))

    def moveJ(
        self, q: list[float], speed: float = 1.05, acceleration: float = 1.4, asynchronous: bool = False
    ) -> bool:
        self._call("moveJ", q, speed, acceleration, asynchronous)
        if not self.accept:
            return False
        if self.protective_stop:
            self.receive.q_rad = (self.receive.q_rad + np.asarray(q)) / 2
            self.receive.protective_stopped, self.receive.safety_mode = True, 3
            return True
        self.receive.q_rad = np.asarray(q, float) + self.arrive_off_rad
        return True

    def isSteady(self) -> bool:
        self._call("isSteady")
        return self.steady.pop(0) if self.steady else True

    def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> None:
        self._call("stopJ", a, asynchronous)

    def isConnected(self) -> bool:
        self._call("isConnected")
        return self.connected

    def reconnect(self) -> bool:
        self._call("reconnect")
        self.connected = True
        return True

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
def control(log, receive) -> FakeControl:
    return FakeControl(log, receive)


@pytest.fixture
def robot(control, receive) -> URRTDERobot:
    return URRTDERobot(HOST, control=control, receive=receive)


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


def test_a_move_checks_the_controller_sends_one_blocking_movej_then_waits_and_checks_arrival(
    robot, control, log
):
    control.steady = [False, False]  # two polls before the arm is at rest
    goal = step(1, 0.2)
    robot.movej(goal)
    assert names(log) == [
        # before: connected, not stopped, and where the arm is (the step rule's reference)
        "receive.isConnected",
        "control.isConnected",
        "receive.isEmergencyStopped",
        "receive.isProtectiveStopped",
        "receive.getActualQ",
        "control.moveJ",
        # after: not stopped during the move, at rest, at the goal
        "receive.isEmergencyStopped",
        "receive.isProtectiveStopped",
        "control.isSteady",
        "receive.isEmergencyStopped",
        "receive.isProtectiveStopped",
        "control.isSteady",
        "receive.isEmergencyStopped",
        "receive.isProtectiveStopped",
        "control.isSteady",
        "receive.getActualQ",
    ]
    [(q, speed, acceleration, asynchronous)] = sent(log)
    assert type(q) is list and q == goal.tolist()  # a plain list of floats, as the binding takes
    assert (speed, acceleration, asynchronous) == (0.3, 0.5, False)  # the defaults; blocking
    np.testing.assert_allclose(robot.joints_rad(), goal)


def test_the_configured_speed_and_acceleration_are_sent(control, receive, log):
    robot = URRTDERobot(HOST, speed_rad_s=0.1, accel_rad_s2=0.2, control=control, receive=receive)
    robot.movej(step(0, 0.1))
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
    assert q == goal.tolist() and (speed, acceleration, asynchronous) == (0.3, 0.5, False)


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


@pytest.mark.parametrize(
    ("flag", "mode", "expected"),
    [
        (
            "protective_stopped",
            3,
            r"protective stop before moveJ; nothing was sent.*safety mode 3 \(protective stop\)",
        ),
        ("emergency_stopped", 7, r"emergency-stopped before moveJ.*safety mode 7 \(robot emergency stop\)"),
    ],
)
def test_a_stopped_controller_is_refused_before_anything_is_sent(robot, receive, log, flag, mode, expected):
    setattr(receive, flag, True)
    receive.safety_mode = mode
    with pytest.raises(RobotError, match=expected):
        robot.movej(step(0, 0.1))
    assert sent(log) == []


def test_a_lost_connection_is_refused_before_anything_is_sent(robot, control, log):
    control.connected = False
    with pytest.raises(RobotError, match=r"not connected \(receive yes, control no\); nothing was sent"):
        robot.movej(step(0, 0.1))
    assert sent(log) == []


# -- what the controller does with a move ---------------------------------------------------------


def test_a_refused_movej_raises_with_the_controllers_reason(robot, control, receive):
    control.accept = False
    receive.robot_status = 0b01  # powered, but ur_rtde's script is no longer running
    with pytest.raises(RobotError) as refused:
        robot.movej(step(0, 0.1))
    message = str(refused.value)
    assert "moveJ to" in message and "was refused or did not complete" in message
    assert "safety mode 1 (normal)" in message and "robot status 0b0001 (power on)" in message
    assert "control script is not running" in message


def test_a_protective_stop_during_the_move_raises_with_the_controllers_state(robot, control, log):
    control.protective_stop = True
    with pytest.raises(RobotError) as stopped:
        robot.movej(step(1, 0.3))
    message = str(stopped.value)
    assert "protective stop during moveJ" in message and "clear it on the pendant" in message
    assert "safety mode 3 (protective stop)" in message and "protective stop yes" in message
    assert "control.isSteady" not in names(log)  # no wait for an arm that stopped


def test_an_arm_that_is_not_where_it_was_sent_raises(robot, control):
    control.arrive_off_rad = np.array([0.004, 0, 0, 0, 0, 0])
    goal = step(0, 0.2)
    with pytest.raises(RobotError) as off:
        robot.movej(goal)
    message = str(off.value)
    assert "the arm is not where it was sent: joint 0 (shoulder_pan)" in message
    assert f"is at {goal[0] + 0.004:.5f} rad, sent to {goal[0]:.5f} rad" in message
    assert "tolerance 0.001 rad" in message


def test_an_arm_that_does_not_come_to_rest_raises(control, receive):
    robot = URRTDERobot(HOST, settle_timeout_s=0.05, control=control, receive=receive)
    control.steady = [False] * 10_000
    with pytest.raises(
        RobotError, match=r"did not come to rest within 0.05 s after moveJ; controller: safety"
    ):
        robot.movej(step(0, 0.1))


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
