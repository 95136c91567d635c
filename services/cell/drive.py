"""``handeye drive``: a robot cell driven by a trained policy over the HTTP API, then calibrated
from what its camera saw on the way.

This is the reference loop for integrators: everything it sends the service is what a real cell
measures (camera sightings in the camera frame, the controller's joints), and the service answers
joint goals. Per target, one episode (:func:`services.cell.episode.run_episode`); then
``POST /calibrations`` fits ``T_base_cam`` to the samples, and a touch test sends new camera-seen
targets to ``/predict?mode=transform&calibration_id=`` and moves there from home.

The cell (:mod:`services.cell.cells`) is the simulated UR10 with its 3-D point camera, the same
arm seen through markers by a rendered camera, or a real UR and camera. A simulated camera stands
where the client put it (the model's nominal camera moved by a random turn and shift drawn from
``seed``), which the service never learns; the cell's truth scores each target (reached: true
tip-target distance within the model's tolerance), the calibration (against the true camera), the
touches and a pivot calibration's tip offsets. A real cell has no truth: those figures are null,
and the seen distances stand in for them.

A marker camera needs the needle tip's offset on the tool's markers: from ``--tip-offset``, or
found first by a pivot calibration the arm makes at the box's centre (its moves counted in
``moves``, every robot move the session made).

Random streams, all from ``seed``: ``[seed, 0]`` the camera placement, ``[seed, 1]`` the targets,
``[seed, 2]`` the touch targets, ``[seed, 3]`` the camera noise (in the cell's process).

With ``session`` the session is kept in a file as it goes, and ``resume`` goes on with one after
an interruption (:mod:`services.cell.session_file`): the finished work is not done again, and a
simulated cell is put back into its saved state (the noise stream's and the arm's), so a resumed
session takes the samples an uninterrupted one would have. A busy service (429, 503) is waited
for as its Retry-After says, within the client's bound (:mod:`services.cell.retries`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, TextIO

import numpy as np

from services.cell.cameras import MarkerCamera
from services.cell.cells import DriveCell, VisionOptions, check_kinds, open_real, open_simulated
from services.cell.client import HandEyeClient
from services.cell.drive_recording import DriveRecorder
from services.cell.drive_report import episode_summary, no_calibration, no_touches
from services.cell.dry_run import DryRunRobot
from services.cell.episode_targets import SAMPLE_MODES, SampleMode, calibrate_episodes, drive_targets
from services.cell.model_geometry import ModelGeometry
from services.cell.planned import CalibrationGoal, calibration_to_use
from services.cell.progress import SessionProgress
from services.cell.protocol import Robot
from services.cell.reach import reach_session
from services.cell.recorded_camera import recording
from services.cell.session_file import SessionFile, SessionFileError, session_arguments
from services.cell.tip_offset import session_tip_offsets
from services.cell.touch import touch_test
from services.robot import arms
from services.robot.arm_calibration import DELTA_KEYS, perturbed_arm
from services.robot.arms import Arm
from services.spec import ArmKinematics
from services.task.camera import CameraPose
from services.vision.setup import MarkerSetup

DriveMode = Literal["episodes", "calibrate", "reach"]
DRIVE_MODES: tuple[DriveMode, ...] = ("episodes", "calibrate", "reach")
# What a simulated cell whose arm is the nominal one tells the service: its kinematics, exactly.
EXACT_SIMULATED_ARM: dict[str, Any] = {
    "deltas": {key: [0.0] * 6 for key in DELTA_KEYS},
    "source": "simulated cell: the nominal arm",
}


class CountingRobot:
    """A robot that counts its moves: on a real cell they, not the CPU, set how long a session takes."""

    def __init__(self, robot: Robot, moves: int = 0):
        self._robot = robot
        self.moves = moves  # a resumed session's count goes on from the moves made before

    def joints_rad(self) -> np.ndarray:
        return self._robot.joints_rad()

    def movej(self, q_rad: np.ndarray, *, long_move: bool = False) -> None:
        self.moves += 1
        self._robot.movej(q_rad, long_move=long_move)


def draw_placement(
    nominal: CameraPose, offset_deg: float, offset_m: float, seed: int
) -> tuple[CameraPose, np.ndarray, np.ndarray]:
    """The hidden camera: ``nominal`` turned by uniform +-``offset_deg`` about each camera axis and
    shifted by uniform +-``offset_m`` along each base axis (as ``camera.randomise`` draws them in
    training). Returns ``(pose, rotation_deg (3,), shift_m (3,))``."""
    rng = np.random.default_rng([seed, 0])
    rotation_deg = rng.uniform(-offset_deg, offset_deg, 3)
    shift_m = rng.uniform(-offset_m, offset_m, 3)
    return nominal.moved(rotation_deg, shift_m), rotation_deg, shift_m


def drive(
    api_url: str,
    model_id: str,
    targets: int = 50,
    camera_offset_deg: float = 0.0,
    camera_offset_m: float = 0.0,
    noise_mm: float = 0.0,
    seed: int = 0,
    touches: int = 20,
    samples: SampleMode = "all",
    api_key: str | None = None,
    dry_run: bool = False,
    progress: bool = True,
    out: TextIO | None = None,
    client: HandEyeClient | None = None,
    camera: str = "sim",
    robot: str = "sim",
    vision: VisionOptions | None = None,
    record: Path | None = None,
    ask: Callable[[str], str] = input,
    mode: DriveMode = "episodes",
    goal: CalibrationGoal | None = None,
    calibration_id: str | None = None,
    kinematics: dict[str, Any] | None = None,
    sim_arm_error: int | None = None,
    session: Path | None = None,
    resume: Path | None = None,
) -> dict[str, Any]:
    """Drive a cell through ``targets`` episodes, calibrate from them, touch-test the
    calibration; returns the report (the JSON ``handeye drive`` prints last).

    ``camera`` and ``robot`` pick the cell (:mod:`services.cell.cells`); ``vision`` says how a
    marker camera sees; ``record`` writes its sightings as MCAP. ``client`` replaces the HTTP
    client built from ``api_url``/``api_key`` (e.g. one over FastAPI's TestClient for an
    in-process run). Progress bar and per-target lines go to ``out`` (stderr), and so does each
    retry of a busy or unreachable service; ``ask`` prompts a person on a real cell. Raises
    ValueError (bad arguments), ServiceError (the service refused or could not be reached),
    CellError (the simulated cell failed), NotSeen (the pivot calibration's first pose, or a
    touch target, not seen) or the real robot's and camera's errors. ``dry_run``: the arm never
    moves; goals are printed, and the calibration and the touch test are skipped.

    ``mode``: "episodes" (the above); "calibrate": no episodes, the poses ``POST
    /calibrations/plan`` chooses until ``goal`` (:mod:`services.cell.planned`), then the touch
    test; "reach": the targets through a calibration first (:mod:`services.cell.reach`), the
    stored ``calibration_id`` if a check finds the camera unmoved, else a planned one.

    ``kinematics`` (the JSON form of the arm's own kinematics) goes with every request, so the
    service computes the tips with the arm's chain; a simulated cell's nominal arm sends its exact
    kinematics (zero deltas: no allowance for an arm error it does not have). ``sim_arm_error``:
    the simulated arm is off its nominal DH by that seed's made-up factory calibration
    (services/robot/arm_calibration.perturbed_arm: 2 mm on each a and d, 0.05 deg on each joint
    zero), hidden from the service, which then allows for an uncalibrated arm.

    ``session``: keep the session in that file as it goes; ``resume``: go on with the session kept
    in that file, with the same arguments (:mod:`services.cell.session_file`). A failure then
    leaves the file at its last good state, with the reason, and the exception a note saying so.
    """
    _check_args(targets, camera_offset_deg, camera_offset_m, noise_mm, touches, samples)
    if mode not in DRIVE_MODES:
        raise ValueError(f"mode must be one of {', '.join(DRIVE_MODES)}, got {mode!r}")
    if mode != "episodes" and dry_run:
        raise ValueError(f"a dry run cannot {mode} (the arm stays home, so every sample is one pose)")
    if calibration_id is not None and mode != "reach":
        raise ValueError("calibration_id is for --mode reach (the calibration it reaches through)")
    if session is not None and resume is not None:
        raise ValueError("give --session FILE (a new session) or --resume FILE (go on with one), not both")
    check_kinds(camera, robot)
    vision = vision or VisionOptions()
    goal = goal or CalibrationGoal()
    out = out or sys.stderr
    owned = client is None
    if kinematics is None and robot == "sim" and sim_arm_error is None:
        kinematics = EXACT_SIMULATED_ARM  # the simulated arm is the nominal one, and we know it
    client = (client or HandEyeClient(api_url, api_key)).with_kinematics(kinematics)
    if progress:
        client = client.with_retry_notices(lambda line: print(line, file=out))
    started = time.monotonic()
    store: SessionFile | None = None
    if session is not None or resume is not None:
        arguments = session_arguments(
            model_id, mode, camera, robot, seed, camera_offset_deg, camera_offset_m, noise_mm, touches,
            dry_run, kinematics, sim_arm_error, targets, samples, goal, calibration_id, vision,
        )  # fmt: skip
        if resume is not None:
            store = SessionFile.resume(resume, arguments, client.base_url)
        elif session is not None:
            store = SessionFile.start(session, arguments, client.base_url)
    done = store.progress if store is not None else SessionProgress()
    kept = {"resumed": resume is not None, "session_file": None if store is None else str(store.path)}
    try:
        if done.report is not None:  # resumed after it was complete: nothing left to do
            print(f"the session in {resume} is complete: its report, nothing moved", file=out)
            return done.report | kept | {"moves_this_run": 0, "wall_s": round(time.monotonic() - started, 3)}
        geometry = ModelGeometry.from_record(client.model(model_id))
        arm = session_arm(geometry.robot, kinematics or geometry.kinematics)
        if not dry_run:  # a missing key would otherwise show only after the whole session
            client.check_calibration_access()
        hidden, rotation_deg, shift_m = draw_placement(
            geometry.nominal_camera, camera_offset_deg, camera_offset_m, seed
        )
        report: dict[str, Any] = {
            "api": client.base_url,
            "model_id": model_id,
            "targets": targets,
            "camera": camera,
            "robot": robot,
            "camera_offset_deg": camera_offset_deg,
            "camera_offset_m": camera_offset_m,
            "noise_mm": noise_mm,
            "seed": seed,
            "samples": samples,
            "mode": mode,
            "dry_run": dry_run,
            "tolerance_m": geometry.tolerance_m,
            "max_steps": geometry.max_steps,
        }
        if robot == "sim":
            if store is not None:
                store.placement(rotation_deg, shift_m)
            report |= {
                "camera_rotation_deg": rotation_deg.tolist(),
                "camera_shift_m": shift_m.tolist(),
                "trained_camera_randomise": geometry.camera_randomise,
                "placement_inside_trained_range": _inside(rotation_deg, shift_m, geometry.camera_randomise),
            }
            true_arm = arms.arm(geometry.robot)
            if sim_arm_error is not None:
                true_arm = perturbed_arm(true_arm, sim_arm_error)
                report["sim_arm_error"] = sim_arm_error
            cell = open_simulated(
                camera, hidden, geometry.nominal_camera, geometry.box_centre_m, noise_mm, [seed, 3],
                geometry.home_joints_rad, vision, true_arm,
            )  # fmt: skip
        else:
            cell = open_real(camera, robot, vision, ask)
        try:
            report |= _session(client, model_id, cell, geometry, arm, targets, seed, noise_mm, touches,
                               samples, dry_run, progress, out, vision, record, mode, goal,
                               calibration_id, done, store)  # fmt: skip
        finally:
            cell.close()
            if store is not None:
                store.snapshot = None  # the cell is gone: the file keeps its last state
        report |= kept | {"wall_s": round(time.monotonic() - started, 3)}
        done.report = report
        done.saved()
        return report
    except BaseException as exc:
        if store is not None:
            try:
                store.interrupted(exc)
            except SessionFileError as unwritten:  # the reason is lost, not the last good state
                exc.add_note(str(unwritten))
            exc.add_note(
                f"the session so far ({store.moves} moves) is kept in {store.path}: go on with it "
                f"with --resume {store.path}"
            )
        raise
    finally:
        if owned:
            client.close()


def _session(
    client: HandEyeClient,
    model_id: str,
    cell: DriveCell,
    geometry: ModelGeometry,
    arm: Arm,
    targets: int,
    seed: int,
    noise_mm: float,
    touches: int,
    samples: SampleMode,
    dry_run: bool,
    progress: bool,
    out: TextIO,
    vision: VisionOptions,
    record: Path | None,
    mode: DriveMode,
    goal: CalibrationGoal,
    calibration_id: str | None,
    done: SessionProgress,
    store: SessionFile | None,
) -> dict[str, Any]:
    """Tip offsets (a marker camera), the episodes and the calibration from them (or the planned
    calibration), and the touches on one cell whose arm the service computes as ``arm``; every
    sighting after the tip offsets recorded in ``record``. What ``done`` holds is not done again;
    a simulated cell is first put back into the state ``store`` kept."""
    assert cell.robot is not None, "drive's cells all have a robot"
    cell.arm = arm
    counting = CountingRobot(cell.robot, 0 if store is None else store.moves)
    if store is not None:
        if store.cell_state is not None and cell.sim is not None:
            cell.sim.restore(store.cell_state)
        sim = cell.sim
        store.snapshot = lambda: (counting.moves, None if sim is None else sim.state())
        store.save()
    before = counting.moves
    robot: Robot = DryRunRobot(counting, out) if dry_run else counting
    if dry_run:
        print(
            "dry run: the arm reports its joints but never moves; each goal is printed "
            "instead, and the calibration and touch test are skipped",
            file=out,
        )
    report: dict[str, Any] = {}
    if isinstance(cell.camera, MarkerCamera):
        if done.tip_setup is None:
            done.tip_report = session_tip_offsets(cell, robot, geometry, arm, vision, dry_run)
            done.tip_setup = cell.camera.setup.to_dict()
            done.saved()
        else:  # found before the interruption: the pivot is not made again
            cell.camera.setup = MarkerSetup.from_dict(done.tip_setup)
        report |= done.tip_report or {}
    rows = None
    metadata = {"model_id": model_id, "mode": mode}
    with recording(record, cell, robot, arm, geometry.nominal_camera, noise_mm, metadata) as recorder:
        if mode == "episodes":
            found, rows = _episodes_session(
                client, model_id, cell, robot, geometry, targets, seed, noise_mm, touches, samples, dry_run,
                progress, out, recorder, done,
            )  # fmt: skip
        else:
            found = _calibrated_session(
                client, model_id, cell, robot, geometry, targets, seed, noise_mm, touches, mode, goal,
                calibration_id, out, progress, recorder, done,
            )  # fmt: skip
    report |= found
    if recorder is not None:
        report |= {"recording": str(recorder.path), "recorded_sightings": recorder.sightings}
    report["moves"] = counting.moves
    report["moves_this_run"] = counting.moves - before
    if rows is not None:
        report["episodes"] = rows
    return report


def _episodes_session(
    client: HandEyeClient,
    model_id: str,
    cell: DriveCell,
    robot: Robot,
    geometry: ModelGeometry,
    targets: int,
    seed: int,
    noise_mm: float,
    touches: int,
    samples: SampleMode,
    dry_run: bool,
    progress: bool,
    out: TextIO,
    recorder: DriveRecorder | None,
    done: SessionProgress,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The episodes, the calibration from their samples and the touches through it: the report's
    keys and the episodes' rows."""
    _phase(recorder, "episodes")
    drawn = geometry.draw_targets(targets, [seed, 1]) if cell.simulated else [None] * targets
    episodes, rows = drive_targets(
        client, model_id, cell, robot, geometry, drawn, noise_mm, progress, out, recorder, done.targets,
        done.saved,
    )  # fmt: skip
    report = episode_summary(episodes, rows)
    if dry_run:
        return report | no_calibration("dry run: nothing moved") | no_touches(touches), rows
    if done.calibration is None:
        done.calibration = calibrate_episodes(client, model_id, cell, episodes, samples)
        done.saved()
    report |= done.calibration
    if report["calibration_id"] is None:
        return report | no_touches(touches), rows
    _stored(recorder, client, report["calibration_id"])
    _phase(recorder, "touch")
    return report | touch_test(
        client, model_id, cell, robot, geometry, report["calibration_id"], touches, seed, done.touches,
        done.saved,
    ), rows  # fmt: skip


def _calibrated_session(
    client: HandEyeClient,
    model_id: str,
    cell: DriveCell,
    robot: Robot,
    geometry: ModelGeometry,
    targets: int,
    seed: int,
    noise_mm: float,
    touches: int,
    mode: DriveMode,
    goal: CalibrationGoal,
    calibration_id: str | None,
    out: TextIO,
    progress: bool,
    recorder: DriveRecorder | None,
    done: SessionProgress,
) -> dict[str, Any]:
    """``--mode calibrate`` (the planned calibration, then the touches) or ``--mode reach`` (a
    calibration to use, then the targets through it)."""
    known = calibration_id if mode == "reach" else None
    if known is not None:
        _stored(recorder, client, known)  # what the session starts from, until a check says otherwise
    if done.calibration is None:
        _phase(recorder, "calibration")
        done.calibration = calibration_to_use(client, model_id, cell, robot, geometry.box_centre_m, noise_mm,
                                              goal, known, out, progress, done)  # fmt: skip
        done.saved()
    report = dict(done.calibration)
    if report["calibration_id"] != known:
        _stored(recorder, client, report["calibration_id"])
    if mode == "calibrate":
        _phase(recorder, "touch")
        return report | touch_test(client, model_id, cell, robot, geometry, report["calibration_id"], touches,
                                    seed, done.touches, done.saved)  # fmt: skip
    _phase(recorder, "reach")
    return report | reach_session(client, model_id, report["calibration_id"], cell, robot, geometry, targets,
                                  seed, noise_mm, out, progress, recorder, done.targets,
                                  done.saved) | no_touches(touches)  # fmt: skip


def _phase(recorder: DriveRecorder | None, phase: str) -> None:
    """Tell the recording, if any, what the session does now."""
    if recorder is not None:
        recorder.phase = phase


def _stored(recorder: DriveRecorder | None, client: HandEyeClient, calibration_id: str) -> None:
    """Tell the recording, if any, the stored calibration the session goes on with."""
    if recorder is not None:
        recorder.stored(np.asarray(client.calibration(calibration_id)["T_base_cam"], float), calibration_id)


def session_arm(robot: str, kinematics: dict[str, Any] | None) -> Arm:
    """The arm a session's tips and flange poses are computed on, as the service computes them:
    the arm's own ``kinematics`` (their JSON form: the session's, else the model's), else its
    nominal DH. ValueError when the kinematics are not that arm's."""
    if kinematics is None:
        return arms.arm(robot)
    return ArmKinematics.model_validate(kinematics).arm(robot)


def _inside(rotation_deg: np.ndarray, shift_m: np.ndarray, randomise: dict[str, float] | None) -> bool:
    """Whether the hidden placement lies in the range the model was trained on (a model trained on
    one camera only has the nominal placement in its range)."""
    max_deg, max_m = (0.0, 0.0) if randomise is None else (randomise["rotation_deg"], randomise["position_m"])
    return bool(np.abs(rotation_deg).max() <= max_deg + 1e-9 and np.abs(shift_m).max() <= max_m + 1e-12)


def _check_args(
    targets: int, offset_deg: float, offset_m: float, noise_mm: float, touches: int, samples: str
) -> None:
    if targets < 1:
        raise ValueError(f"targets must be at least 1, got {targets}")
    if touches < 0:
        raise ValueError(f"touches must be 0 or more, got {touches}")
    for name, value in (
        ("camera_offset_deg", offset_deg),
        ("camera_offset_m", offset_m),
        ("noise_mm", noise_mm),
    ):
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    if samples not in SAMPLE_MODES:
        raise ValueError(f"samples must be one of {', '.join(SAMPLE_MODES)}, got {samples!r}")
