"""The cells ``handeye drive`` can drive: a robot, a camera, and how a target gets placed.

- ``--robot sim --camera sim``: the simulated UR10 and its 3-D point camera (Gaussian noise per
  axis), as the service's own evaluation sees the world;
- ``--robot sim --camera rendered``: the same arm, seen by a rendered camera through markers
  (:mod:`services.cell.scene`), the vision code turning pixels into points;
- ``--robot ur-rtde:HOST --camera opencv:DEV | files:GLOB | realsense[:SERIAL]``: a real UR over
  RTDE and a real camera. Nobody knows the truth there; a person places each target when asked.

A simulated cell knows its truth (where the target and the tip really are, the true camera, the
true tip offsets on the tool's markers) and keeps it in its own process; ``truth`` is None on a
real one, and every figure that needs it is reported as null.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.cell.cameras import MarkerCamera, open_camera
from services.cell.choices import CAMERA_FORMS, ROBOT_FORMS
from services.cell.protocol import Camera, Robot
from services.cell.scene import RENDERED_CAMERA, MarkerRig, RenderSettings
from services.cell.simulated import RenderedSource, SimulatedCell
from services.cell.ur_controller import PROTECTIVE_STOP
from services.cell.ur_rtde import RobotError, URRTDERobot
from services.robot import kinematics
from services.robot.arms import UR10, Arm
from services.task.camera import CameraPose
from services.vision.intrinsics import Intrinsics
from services.vision.setup import MarkerSetup
from services.vision.sighting import SightingSettings


@dataclass(frozen=True)
class VisionOptions:
    """How a marker camera sees: the markers file (required for a real camera; the rendered cell
    tells its own), intrinsics (a real camera without its own), the tip offsets (else a pivot
    calibration runs first), frames per sighting, and the rendered camera's settings."""

    markers: Path | None = None
    intrinsics: Path | None = None
    tip_offset: Path | None = None
    frames: int = 4
    render: RenderSettings = RENDERED_CAMERA
    depth: bool = False  # an RGB-D camera's depth at each marker, reported beside the markers'

    @property
    def sighting(self) -> SightingSettings:
        return SightingSettings(frames=self.frames)


@dataclass
class DriveCell:
    """A robot and a camera to drive, and what only a simulation has (``robot`` None: a camera
    alone, for a look through it or a pivot recorded by hand)."""

    robot: Robot | None
    camera: Camera
    place: Callable[[str, np.ndarray | None], None]  # (which target, e.g. 'target 3 of 20'; the drawn one)
    sim: SimulatedCell | None = None
    close: Callable[[], None] = lambda: None
    # The arm the session computes flange poses on (the service's view of it): its forward
    # kinematics give the tool's orientation at every pose, which a marker camera uses.
    arm: Arm | None = None

    @property
    def simulated(self) -> bool:
        return self.sim is not None

    def tool_rotation_base(self, joints_rad: np.ndarray) -> np.ndarray | None:
        """The tool's orientation in the base frame at ``joints_rad`` (None without an arm)."""
        return None if self.arm is None else kinematics.flange_pose(joints_rad, self.arm)[:3, :3]

    def truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        return None if self.sim is None else self.sim.truth()

    def true_camera(self) -> CameraPose | None:
        return None if self.sim is None else self.sim.camera_pose()

    def true_tip_offsets(self) -> dict[int, np.ndarray] | None:
        return (
            None if self.sim is None or not isinstance(self.camera, MarkerCamera) else self.sim.tip_offsets()
        )


def check_kinds(camera: str, robot: str) -> None:
    """Refuse a pairing that cannot work, naming what is allowed."""
    simulated_camera = camera in ("sim", "rendered")
    if robot == "sim" and not simulated_camera:
        raise ValueError(
            f"--camera {camera} is a real camera, which cannot see the simulated arm: use --robot "
            f"ur-rtde:HOST with it, or --camera sim|rendered (cameras: {'; '.join(CAMERA_FORMS)})"
        )
    if robot != "sim":
        if not robot.startswith("ur-rtde:") or not robot.removeprefix("ur-rtde:"):
            raise ValueError(f"--robot must be one of {'; '.join(ROBOT_FORMS)}, got {robot!r}")
        if simulated_camera:
            raise ValueError(
                f"--camera {camera} belongs to the simulated cell; a real robot needs a real camera "
                "(opencv:DEV, files:GLOB, realsense[:SERIAL])"
            )


def open_simulated(
    camera_kind: str,
    hidden: CameraPose,
    nominal: CameraPose,
    box_centre_m: np.ndarray,
    noise_mm: float,
    seed: list[int],
    home_joints_rad: np.ndarray,
    vision: VisionOptions,
    arm: Arm = UR10,
) -> DriveCell:
    """The simulated cell with its camera hidden at ``hidden`` and its arm ``arm`` (also hidden):
    point camera or rendered markers."""
    if camera_kind == "sim":
        sim = SimulatedCell(hidden, noise_mm, seed=seed, q_start_rad=home_joints_rad, arm=arm)
        return DriveCell(sim, sim, _placer(sim), sim, sim.close)
    rig = MarkerRig.facing(nominal, box_centre_m)
    sim = SimulatedCell(
        hidden, 0.0, seed=seed, q_start_rad=home_joints_rad, rig=rig, render=vision.render, arm=arm
    )
    try:
        setup = MarkerSetup.load(vision.markers) if vision.markers else sim.marker_setup()
        intrinsics = Intrinsics.load(vision.intrinsics) if vision.intrinsics else None
        camera = MarkerCamera(RenderedSource(sim), setup, intrinsics, vision.sighting)
    except BaseException:
        sim.close()
        raise
    return DriveCell(sim, camera, _placer(sim), sim, sim.close)


def _placer(sim: SimulatedCell) -> Callable[[str, np.ndarray | None], None]:
    """A simulated cell puts the drawn target down itself."""

    def place(_: str, target_base_m: np.ndarray | None) -> None:
        assert target_base_m is not None, "a simulated cell's targets are drawn"
        sim.place_target(target_base_m)

    return place


def open_real(
    camera_spec: str, robot_spec: str, vision: VisionOptions, ask: Callable[[str], str]
) -> DriveCell:
    """A UR over RTDE and a real marker camera; each target is placed by a person, when asked."""
    if vision.markers is None:
        raise ValueError(
            "a real camera needs --markers (the marker setup: ids, sizes, the target point's offsets)"
        )
    setup = MarkerSetup.load(vision.markers)
    intrinsics = Intrinsics.load(vision.intrinsics) if vision.intrinsics else None
    camera = open_camera(camera_spec, setup, intrinsics, vision.sighting, vision.depth)
    try:
        ur = URRTDERobot(robot_spec.removeprefix("ur-rtde:"))
    except BaseException:
        camera.close()
        raise
    robot = RecoveringRobot(ur, ask)

    def place(which: str, _: np.ndarray | None) -> None:
        ask(f"place {which} inside the model's box, in the camera's view, and press Enter: ")

    def close() -> None:
        ur.close()
        camera.close()

    return DriveCell(robot, camera, place, None, close)


class RecoveringRobot:
    """A real UR whose protective stops a person at the cell clears, and the session goes on.

    A move refused or stopped for a protective stop (getSafetyMode 3) asks the person to clear it
    on the pendant and press Enter; then :meth:`URRTDERobot.recover` (reconnect, upload ur_rtde's
    control script again) and the same goal is sent again, its step checked from where the arm
    stopped. Answering q, any other refusal or stop, and any other error are raised as they are:
    only a stop a person has looked at is resumed from."""

    def __init__(self, robot: URRTDERobot, ask: Callable[[str], str]):
        self._robot = robot
        self._ask = ask

    def joints_rad(self) -> np.ndarray:
        return self._robot.joints_rad()

    def movej(self, q_rad: np.ndarray, *, long_move: bool = False) -> None:
        while True:
            try:
                self._robot.movej(q_rad, long_move=long_move)
                return
            except RobotError as exc:
                self._ask_to_clear(exc)
            self._recover()

    def _recover(self) -> None:
        while True:
            try:
                self._robot.recover()
                return
            except RobotError as exc:  # still stopped: ask again
                self._ask_to_clear(exc)

    def _ask_to_clear(self, stop: RobotError) -> None:
        """Return once the person says the protective stop is cleared; raise ``stop`` otherwise."""
        if stop.safety_mode != PROTECTIVE_STOP:
            raise stop
        answer = self._ask(
            f"{stop}\nClear the protective stop on the pendant and check the arm's path is clear; "
            "press Enter to recover and go on, or q and Enter to stop the session: "
        )
        if answer.strip().lower() in {"q", "quit"}:
            raise stop
