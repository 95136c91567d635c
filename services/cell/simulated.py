"""A simulated UR10 cell in its own process: the robot and camera ``handeye drive`` talks to when
there is no real cell.

The child process owns everything a real cell has and the service must not see: the arm's physics
(MuJoCo, the UR10's position servos; ``movej`` blocks until they settle, as a controller's does),
the camera's true pose and its measurement noise, and where the target really is. The parent holds
:class:`SimulatedCell`, a proxy that implements :class:`~services.cell.protocol.Robot` and
:class:`~services.cell.protocol.Camera` over a pipe, so the client's code path is the one a real
cell's would be: nothing but joint readings and camera sightings cross to it.

Three sim-only calls stand for what the real world does by hand or cannot do at all:
``place_target`` (someone puts the target down), ``truth`` (the true target and tip, for scoring)
and ``camera_pose`` (the true camera, for scoring a calibration only). Two more let a session
interrupted on the simulated cell go on as if it had not been: ``state`` (the camera's random
stream and MuJoCo's integration state: JSON, kept in ``handeye drive``'s session file) and
``restore`` (a new cell put back into that state, so its moves and noise from then on are the
interrupted cell's, to the bit).

With ``render`` the cell also has a camera that takes pictures: the arm carries marker plates and
the target sits among its own (:mod:`services.cell.scene`), ``grab_image`` renders what the
hidden camera sees (MuJoCo offscreen, ``MUJOCO_GL=egl`` where there is no display), and
:class:`RenderedSource` hands those frames to the vision code as any camera's would be: pixels
are all that cross. The rig's secrets (where the plates sit on the flange, so the needle tip's
offset on them) stay in the child with the camera pose; ``tip_offsets`` returns them for scoring a
pivot calibration only.

Why a separate process: the truth is out of the client's reach by construction (a bug cannot leak
it into a request), and the client pays the same serialisation and waiting a real controller costs.
The child is started with ``spawn``, so it shares no MuJoCo or torch state with the parent.

Frames and units: joints in radians (UR convention), points in the base frame (``_base_m``) or the
camera frame with OpenCV axes (``_cam_m``), metres; noise in mm per axis.
"""

from __future__ import annotations

import multiprocessing
import os
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from services.cell.scene import (
    CameraRenderer,
    MarkerRig,
    RenderSettings,
    mujoco_camera_quaternion,
    rendered_model,
)
from services.robot import kinematics, workspace
from services.robot.arms import UR10, Arm
from services.robot.sim import MAX_STEPS, ArmSim
from services.task.camera import CameraPose
from services.vision.intrinsics import Intrinsics
from services.vision.setup import MarkerSetup

# One move_to gives up after 4 s of simulated time; a movej keeps the goal and calls it again, up
# to this many times (64 s), before it reports the arm did not settle (a goal the servos cannot
# hold, which a real controller would report as a protective stop).
_MAX_MOVE_CALLS = 16
# Spawning the child imports numpy, scipy and MuJoCo: a few seconds on a loaded 2-core machine.
_START_TIMEOUT_S = 120.0
# The longest call is a movej across the box: well under a second of wall time.
_CALL_TIMEOUT_S = 120.0
# How often a waiting parent checks that the child is still alive.
_POLL_S = 0.2

# The calls the child answers; anything else is refused there.
_METHODS = frozenset(
    {
        "joints_rad",
        "movej",
        "see",
        "place_target",
        "truth",
        "camera_pose",
        "pid",
        "grab_image",
        "marker_setup",
        "tip_offsets",
        "state",
        "restore",
    }
)
# What of MuJoCo's state the next steps depend on: all of it that is integrated (joints,
# velocities, controls, the solver's warm start, mocap bodies), so a restored arm moves as the
# one saved would have.
_PHYSICS_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


class CellError(RuntimeError):
    """The simulated cell refused a call or its process died. The message is the child's own
    (``TypeName: message``); ``child_traceback`` holds the child's traceback when there is one."""

    def __init__(self, message: str, child_traceback: str | None = None):
        super().__init__(message)
        self.child_traceback = child_traceback


@dataclass(frozen=True)
class CellConfig:
    """Everything the child needs to build the cell; pickled across the pipe once."""

    camera: CameraPose
    noise_mm: float
    seed: int | Sequence[int]
    q_start_rad: np.ndarray
    rig: MarkerRig | None = None
    render: RenderSettings | None = None
    arm: Arm = UR10


class _Cell:
    """The cell itself, living in the child process. Plain methods; ``_serve`` dispatches to them."""

    def __init__(self, config: CellConfig):
        if not (np.isfinite(config.noise_mm) and config.noise_mm >= 0):
            raise ValueError(f"noise_mm must be a finite number >= 0 (mm per axis), got {config.noise_mm}")
        self._camera = config.camera
        self._noise_m = float(config.noise_mm) / 1000.0
        # The camera's own random stream: the same seed gives the same noise on every run.
        self._rng = np.random.default_rng(config.seed)
        self._target_base_m: np.ndarray | None = None
        self._rig = config.rig
        self._renderer: CameraRenderer | None = None
        if config.render is not None and config.rig is not None:
            model = rendered_model(config.rig, config.render, config.arm)
            self._sim = ArmSim(model, config.arm)
            self._renderer = CameraRenderer(model, config.render)
            self._sim.set_camera_pose(config.camera.position_m, mujoco_camera_quaternion(config.camera))
        else:
            self._sim = ArmSim(arm=config.arm)
        self._image_noise = 0.0 if config.render is None else config.render.image_noise
        # The last render, kept until the arm or the target moves: frames of a still scene differ
        # by the sensor's noise only.
        self._image: np.ndarray | None = None
        self._sim.reset(_joint_vector(config.q_start_rad, "q_start_rad"))

    def pid(self) -> int:
        return os.getpid()

    def joints_rad(self) -> np.ndarray:
        return self._sim.joints_rad()

    def movej(self, q_rad: Any) -> None:
        """Drive the servos to ``q_rad`` and return once they have settled (every joint within
        1.2e-5 rad of its goal and at rest, which keeps the tip within 0.05 mm of fk(q))."""
        q_goal = _joint_vector(q_rad, "q_rad")
        self._image = None
        for _ in range(_MAX_MOVE_CALLS):
            # move_to returns MAX_STEPS or more only when it gave up before the arm settled.
            if self._sim.move_to(q_goal) < MAX_STEPS:
                return
        raise RuntimeError(
            f"movej to {np.round(q_goal, 4).tolist()} rad did not settle within "
            f"{_MAX_MOVE_CALLS * 4} s of simulated time; joints now "
            f"{np.round(self._sim.joints_rad(), 4).tolist()} rad"
        )

    def see(self) -> tuple[np.ndarray, np.ndarray]:
        """The target and the tip as the camera sees them: true point in the camera frame plus
        independent Gaussian noise on each axis of each point."""
        if self._target_base_m is None:
            raise RuntimeError("the camera sees no target: place one first (place_target)")
        target_cam_m = self._camera.to_camera(self._target_base_m)
        tip_cam_m = self._camera.to_camera(self._sim.tip_base_m())
        if self._noise_m > 0:
            noise_target_m, noise_tip_m = self._rng.normal(0.0, self._noise_m, (2, 3))
            target_cam_m, tip_cam_m = target_cam_m + noise_target_m, tip_cam_m + noise_tip_m
        return target_cam_m, tip_cam_m

    def place_target(self, p_base_m: Any) -> None:
        p = np.asarray(p_base_m, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"p_base_m must be 3 finite numbers (base frame, m), got {p.tolist()}")
        self._target_base_m = p.copy()
        self._image = None
        if self._rig is None:
            self._sim.set_target_marker(p)
        else:
            self._sim.set_target_marker(*self._rig.target_pose(p))

    def grab_image(self) -> np.ndarray:
        """One frame of the hidden camera: the scene as it is now, with fresh sensor noise."""
        if self._renderer is None:
            raise RuntimeError("this cell has no rendered camera (start it with render=RenderSettings(...))")
        if self._image is None:
            self._image = self._renderer.render(self._sim.data)
        if self._image_noise <= 0:
            return self._image.copy()
        noisy = self._image + self._rng.normal(0.0, self._image_noise, self._image.shape)
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    def marker_setup(self) -> MarkerSetup:
        """What a user knows of the markers: ids, sizes, the target point on its markers."""
        if self._rig is None:
            raise RuntimeError("this cell has no marker rig")
        return self._rig.setup

    def tip_offsets(self) -> dict[int, np.ndarray]:
        """The needle tip in each tool marker's frame, by id: for scoring a pivot calibration."""
        if self._rig is None:
            raise RuntimeError("this cell has no marker rig")
        return self._rig.tip_offsets_marker_m

    def state(self) -> dict[str, Any]:
        """The camera's random stream and the arm's integration state, as JSON."""
        physics = np.empty(mujoco.mj_stateSize(self._sim.model, _PHYSICS_STATE))
        mujoco.mj_getState(self._sim.model, self._sim.data, physics, _PHYSICS_STATE)
        return {"noise": self._rng.bit_generator.state, "physics": physics.tolist()}

    def restore(self, state: dict[str, Any]) -> None:
        """Back to a :meth:`state` of a cell built alike (the same seed, camera and arm)."""
        physics = np.asarray(state["physics"], float)
        size = mujoco.mj_stateSize(self._sim.model, _PHYSICS_STATE)
        if physics.shape != (size,):
            raise ValueError(f"a physics state of this cell has {size} numbers, got shape {physics.shape}")
        self._rng.bit_generator.state = state["noise"]
        mujoco.mj_setState(self._sim.model, self._sim.data, physics, _PHYSICS_STATE)
        mujoco.mj_kinematics(self._sim.model, self._sim.data)  # the sites, as after a move
        self._image = None

    def truth(self) -> tuple[np.ndarray, np.ndarray]:
        """``(target_base_m, tip_base_m)``: where they really are, for scoring only."""
        if self._target_base_m is None:
            raise RuntimeError("no target placed yet (place_target)")
        return self._target_base_m.copy(), self._sim.tip_base_m()

    def camera_pose(self) -> CameraPose:
        return self._camera


def _joint_vector(q_rad: Any, name: str) -> np.ndarray:
    """Six finite joint angles inside the UR10's limits, or ValueError, as a controller refuses."""
    q = np.asarray(q_rad, dtype=float)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be 6 finite joint angles (rad), got shape {q.shape}: {q.tolist()}")
    violation = kinematics.limit_violation(q)  # every UR's joints have the same limits
    if violation:
        raise ValueError(f"{name}: {violation}")
    return q


def _serve(conn, config: CellConfig) -> None:
    """The child's main loop: one request ``(method, args)`` in, one answer out, until the parent
    sends None (close) or goes away. Every error is answered with its message and traceback, so
    the parent can raise it; the child keeps serving after a refused call, as a controller does."""
    try:
        cell = _Cell(config)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        return
    conn.send(("ok", os.getpid()))
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):  # the parent is gone: nobody is left to answer
            return
        if request is None:
            conn.send(("ok", None))
            return
        name, args = request
        try:
            if name not in _METHODS:
                raise AttributeError(f"the simulated cell has no call {name!r}")
            result = getattr(cell, name)(*args)
        except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
            conn.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        else:
            conn.send(("ok", result))


class SimulatedCell:
    """A simulated UR arm and camera in a child process; implements Robot and Camera.

    ``camera`` is the true camera pose (hidden from the service), ``noise_mm`` the camera's noise
    (std per axis, per seen point), ``seed`` its random stream, ``q_start_rad`` where the arm stands
    at rest when the cell starts (default: on the workspace's IK branch, near every home pose).
    ``arm`` is the true arm, also hidden: a nominal one, or one off its DH as a real arm is
    (services/robot/arm_calibration.perturbed_arm), whose kinematics the service then does not know.
    Use it as a context manager, or call :meth:`close`; the child is a daemon, so it never outlives
    the parent either way. Errors in the child raise :class:`CellError` with its message.
    """

    # The simulated arm's needle (the tip site of ur_arm.xml) in the flange frame, m: what a real
    # integrator measures on their own tool and sends with every step and calibration.
    tool_offset_m: tuple[float, float, float] = tuple(kinematics.TOOL_OFFSET_M.tolist())

    def __init__(
        self,
        camera: CameraPose,
        noise_mm: float = 0.0,
        seed: int | Sequence[int] = 0,
        q_start_rad: ArrayLike | None = None,
        rig: MarkerRig | None = None,
        render: RenderSettings | None = None,
        arm: Arm = UR10,
    ):
        q_start = workspace.HOME_BRANCH_SEED_RAD if q_start_rad is None else q_start_rad
        if (rig is None) != (render is None):
            raise ValueError("a rendered camera needs both a marker rig and render settings")
        if render is not None:
            # Offscreen rendering on the CPU when there is no display; the child inherits it.
            os.environ.setdefault("MUJOCO_GL", "egl")
        self.render = render
        config = CellConfig(camera, float(noise_mm), seed, np.asarray(q_start, dtype=float), rig, render, arm)
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe()
        self._process = ctx.Process(
            target=_serve, args=(child_conn, config), name="handeye-sim-cell", daemon=True
        )
        self._process.start()
        # Only the child holds its end now, so the parent sees EOF as soon as the child dies.
        child_conn.close()
        self._closed = False
        try:
            self._pid: int = self._answer(_START_TIMEOUT_S, "start")
        except BaseException:
            self.close()
            raise

    # -- Robot ------------------------------------------------------------------------------------

    def joints_rad(self) -> np.ndarray:
        return self._call("joints_rad")

    def movej(self, q_rad: ArrayLike, *, long_move: bool = False) -> None:
        """The servos take any goal within the limits: a long move is a move like any other."""
        self._call("movej", np.asarray(q_rad, dtype=float))

    # -- Camera -----------------------------------------------------------------------------------

    def see(self) -> tuple[np.ndarray, np.ndarray]:
        return self._call("see")

    # -- sim only: what the real world does by hand, or cannot do -------------------------------

    def place_target(self, p_base_m: ArrayLike) -> None:
        """Put the target at ``p_base_m`` (base frame, m), as someone would by hand."""
        self._call("place_target", np.asarray(p_base_m, dtype=float))

    def truth(self) -> tuple[np.ndarray, np.ndarray]:
        """``(target_base_m, tip_base_m)`` as they really are: for scoring, never for driving."""
        return self._call("truth")

    def camera_pose(self) -> CameraPose:
        """The true camera pose: for scoring a calibration only."""
        return self._call("camera_pose")

    def state(self) -> dict[str, Any]:
        """The cell's camera noise stream and arm state as JSON, for :meth:`restore`."""
        return self._call("state")

    def restore(self, state: dict[str, Any]) -> None:
        """Put this cell (built with the same seed, camera and arm) back into ``state``: from here
        it moves and sees as the cell that was saved would have."""
        self._call("restore", state)

    # -- the rendered camera ----------------------------------------------------------------------

    def grab_image(self) -> np.ndarray:
        """One BGR frame of the hidden camera (a cell started with ``render``)."""
        return self._call("grab_image")

    def marker_setup(self) -> MarkerSetup:
        """The markers as a user knows them: ids, sizes, the target point's offsets."""
        return self._call("marker_setup")

    def tip_offsets(self) -> dict[int, np.ndarray]:
        """The needle tip in each tool marker's frame: for scoring a pivot calibration only."""
        return self._call("tip_offsets")

    @property
    def pid(self) -> int:
        """The child's process id, as the child itself reports it."""
        return self._pid

    # -- lifetime ---------------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the child: asked to exit first, terminated if it does not within 5 s."""
        if self._closed:
            return
        self._closed = True
        if self._process.is_alive():
            try:
                self._conn.send(None)
                if self._conn.poll(5.0):
                    self._conn.recv()
            except (EOFError, OSError):
                pass
            self._process.join(5.0)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(5.0)
        self._conn.close()

    def __enter__(self) -> SimulatedCell:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- the pipe ---------------------------------------------------------------------------------

    def _call(self, name: str, *args: Any) -> Any:
        if self._closed:
            raise CellError(f"the simulated cell is closed; cannot call {name}")
        try:
            self._conn.send((name, args))
        except (BrokenPipeError, OSError) as exc:
            raise self._died(name) from exc
        return self._answer(_CALL_TIMEOUT_S, name)

    def _answer(self, timeout_s: float, what: str) -> Any:
        deadline = time.monotonic() + timeout_s
        while not self._conn.poll(_POLL_S):
            if not self._process.is_alive() and not self._conn.poll(0):
                raise self._died(what)
            if time.monotonic() > deadline:
                raise CellError(f"the simulated cell did not answer {what} within {timeout_s:g} s")
        try:
            answer = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise self._died(what) from exc
        if answer[0] == "error":
            _, message, child_traceback = answer
            raise CellError(f"simulated cell, {what}: {message}", child_traceback)
        return answer[1]

    def _died(self, what: str) -> CellError:
        self._process.join(1.0)
        # The commonest way to die at start: spawn re-imports the parent's main script, and one that
        # starts a cell at import time would start another, which multiprocessing refuses.
        hint = ""
        if what == "start":
            hint = (
                "; its stderr has the reason (a script that starts a SimulatedCell must do so "
                'under `if __name__ == "__main__":`, since spawn re-imports the main module)'
            )
        return CellError(
            f"the simulated cell's process (pid {self._process.pid}) exited with code "
            f"{self._process.exitcode} during {what}{hint}"
        )


class RenderedSource:
    """The rendered cell's camera as a :class:`~services.vision.frames.FrameSource`: frames from
    the cell's process, and the renderer's exact intrinsics (an intrinsics calibration from its
    ChArUco images estimates the same, see ``benchmarks/bench_vision.py``)."""

    def __init__(self, cell: SimulatedCell):
        if cell.render is None:
            raise ValueError("the simulated cell has no rendered camera: start it with rig and render")
        self._cell = cell
        self._intrinsics = cell.render.intrinsics

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def grab(self) -> np.ndarray:
        return self._cell.grab_image()

    def close(self) -> None:
        """The frames belong to the cell, which closes on its own."""
