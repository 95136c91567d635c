"""``handeye drive``: a robot cell driven by a trained policy over the HTTP API, then calibrated
from what its camera saw on the way.

This is the reference loop for integrators: everything it sends the service is what a real cell
measures (camera sightings in the camera frame, the controller's joints), and the service answers
joint goals. Per target::

    movej(home_joints_rad)                                   # where every training episode began
    up to spec.max_steps times:
        target_cam_m, tip_cam_m = camera.see()               # the arm is at rest
        sample (tip_cam_m, joints_rad)                       # a calibration pair, this pose
        answer = POST /models/{id}/act (..., prev_action)    # prev_action: the last answer's action
        stop if answer.done, else movej(answer.joint_goals_rad)

After the last allowed move the settled pose is seen and sampled once more (not acted on). Then
``POST /calibrations`` fits ``T_base_cam`` to the samples, and a touch test sends new camera-seen
targets to ``/predict?mode=transform&calibration_id=`` and moves there from home.

The cell here is :class:`~services.cell.simulated.SimulatedCell`: its camera stands where the
client put it (the model's nominal camera moved by a random turn and shift drawn from ``seed``),
which the service never learns. The cell's truth scores each target (reached: true tip-target
distance within the model's tolerance), the calibration (against the true camera) and the touches.

Random streams, all from ``seed``: ``[seed, 0]`` the camera placement, ``[seed, 1]`` the targets,
``[seed, 2]`` the touch targets, ``[seed, 3]`` the camera noise (in the cell's process).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Any, Literal, TextIO

import numpy as np
from numpy.typing import ArrayLike

from services.calibration.fit import pose_errors
from services.cell.client import HandEyeClient, Sample, ServiceError
from services.cell.dry_run import DryRunRobot
from services.cell.protocol import Camera, Robot
from services.cell.simulated import SimulatedCell
from services.task.camera import CameraPose

SampleMode = Literal["all", "final"]
SAMPLE_MODES: tuple[SampleMode, ...] = ("all", "final")


@dataclass
class Episode:
    """One target's episode as the cell lived it: a sample per settled pose (in order), the
    moves made, whether the service said ``done``, every ``/act`` round trip's latency, and the
    service's message if it refused a step part-way."""

    samples: list[Sample] = field(default_factory=list)
    moves: int = 0
    done: bool = False
    act_latency_ms: list[float] = field(default_factory=list)
    refused: str | None = None


@dataclass(frozen=True)
class ModelGeometry:
    """What the loop needs from ``GET /models/{id}``."""

    home_joints_rad: np.ndarray
    box_lo_m: np.ndarray
    box_hi_m: np.ndarray
    max_steps: int
    tolerance_m: float
    nominal_camera: CameraPose
    # The spec's camera.randomise ({rotation_deg, position_m}) or None: the placements it trained on.
    camera_randomise: dict[str, float] | None

    @classmethod
    def from_record(cls, model: dict[str, Any]) -> ModelGeometry:
        if model.get("home_joints_rad") is None:
            raise ServiceError(
                f"model {model.get('id')} has no home_joints_rad: this service version cannot "
                "step it (it needs GET /models/{id} with home_joints_rad and POST /models/{id}/act)"
            )
        box = model["target_box_base_m"]
        return cls(
            home_joints_rad=np.asarray(model["home_joints_rad"], float),
            box_lo_m=np.asarray(box["lo"], float),
            box_hi_m=np.asarray(box["hi"], float),
            max_steps=int(model["spec"]["max_steps"]),
            tolerance_m=float(model["spec"]["tolerance_m"]),
            nominal_camera=CameraPose.from_quaternion(**model["camera_pose_base"]),
            camera_randomise=(model["spec"].get("camera") or {}).get("randomise"),
        )

    def draw_targets(self, n: int, seed: list[int]) -> np.ndarray:
        """``n`` targets (n, 3), base frame, uniform in the model's box, from their own stream."""
        return np.random.default_rng(seed).uniform(self.box_lo_m, self.box_hi_m, (n, 3))


def run_episode(
    client: HandEyeClient,
    model_id: str,
    robot: Robot,
    camera: Camera,
    home_joints_rad: ArrayLike,
    max_steps: int,
    tool_offset_m: ArrayLike | None = None,
    camera_noise_mm: float | None = None,
) -> Episode:
    """One episode from home towards the target the camera sees, over ``/act`` only.

    Uses nothing but the Robot and Camera protocols, so it is the loop a real cell runs. A step
    the service refuses (422) at the home pose is raised: the cell's setup is wrong for this model
    (units, tool, a target outside the trained box), and every episode would fail the same way. A
    refusal later in the episode ends it, with the service's message in ``refused``.
    """
    episode = Episode()
    robot.movej(np.asarray(home_joints_rad, float))
    prev_action: list[float] | None = None
    while True:
        joints_rad = np.asarray(robot.joints_rad(), float)
        target_cam_m, tip_cam_m = camera.see()
        episode.samples.append(Sample(np.asarray(tip_cam_m, float), joints_rad))
        if episode.moves >= max_steps:  # the last pose is sampled for the calibration, not acted on
            return episode
        start = time.perf_counter()
        try:
            answer = client.act(
                model_id, target_cam_m, tip_cam_m, joints_rad, prev_action, tool_offset_m, camera_noise_mm
            )
        except ServiceError as exc:
            if exc.status != 422 or episode.moves == 0:
                raise
            episode.refused = str(exc)
            return episode
        finally:
            episode.act_latency_ms.append((time.perf_counter() - start) * 1e3)
        if answer["done"]:
            episode.done = True
            return episode
        robot.movej(np.asarray(answer["joint_goals_rad"], float))
        prev_action = answer["action"]
        episode.moves += 1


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
) -> dict[str, Any]:
    """Drive a simulated cell through ``targets`` episodes, calibrate from them, touch-test the
    calibration; returns the report (the JSON ``handeye drive`` prints last).

    ``client`` replaces the HTTP client built from ``api_url``/``api_key`` (e.g. one over FastAPI's
    TestClient for an in-process run). Progress bar and per-target lines go to ``out`` (stderr).
    Raises ValueError (bad arguments), ServiceError (the service refused or could not be reached)
    or CellError (the simulated cell failed). ``dry_run``: the arm never moves; goals are printed,
    and the calibration and the touch test are skipped (nothing moved, nothing to fit).
    """
    _check_args(targets, camera_offset_deg, camera_offset_m, noise_mm, touches, samples)
    out = out or sys.stderr
    owned = client is None
    client = client or HandEyeClient(api_url, api_key)
    started = time.monotonic()
    try:
        geometry = ModelGeometry.from_record(client.model(model_id))
        if not dry_run:  # a missing key would otherwise show only after the whole session
            client.check_calibration_access()
        camera, rotation_deg, shift_m = draw_placement(
            geometry.nominal_camera, camera_offset_deg, camera_offset_m, seed
        )
        targets_base_m = geometry.draw_targets(targets, [seed, 1])
        report: dict[str, Any] = {
            "api": client.base_url,
            "model_id": model_id,
            "targets": targets,
            "camera_offset_deg": camera_offset_deg,
            "camera_offset_m": camera_offset_m,
            "noise_mm": noise_mm,
            "seed": seed,
            "samples": samples,
            "dry_run": dry_run,
            "camera_rotation_deg": rotation_deg.tolist(),
            "camera_shift_m": shift_m.tolist(),
            "tolerance_m": geometry.tolerance_m,
            "max_steps": geometry.max_steps,
            "trained_camera_randomise": geometry.camera_randomise,
            "placement_inside_trained_range": _inside(rotation_deg, shift_m, geometry.camera_randomise),
        }
        with SimulatedCell(camera, noise_mm, seed=[seed, 3], q_start_rad=geometry.home_joints_rad) as cell:
            robot: Robot = DryRunRobot(cell, out) if dry_run else cell
            if dry_run:
                print(
                    "dry run: the arm reports its joints but never moves; each goal is printed "
                    "instead, and the calibration and touch test are skipped",
                    file=out,
                )
            episodes, rows = _drive_targets(
                client, model_id, cell, robot, geometry, targets_base_m, noise_mm, progress, out
            )
            report |= _episode_summary(episodes, rows)
            if dry_run:
                report |= _no_calibration("dry run: nothing moved") | _no_touches(touches)
            else:
                report |= _calibrate(client, model_id, cell, episodes, samples)
                if report["calibration_id"] is None:
                    report |= _no_touches(touches)
                else:
                    report |= _touch_test(
                        client, model_id, cell, geometry, report["calibration_id"], touches, seed
                    )
        report["wall_s"] = round(time.monotonic() - started, 3)
        report["episodes"] = rows
        return report
    finally:
        if owned:
            client.close()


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


def _drive_targets(
    client,
    model_id,
    cell: SimulatedCell,
    robot: Robot,
    geometry: ModelGeometry,
    targets_base_m: np.ndarray,
    noise_mm: float,
    progress: bool,
    out: TextIO,
):
    from tqdm import tqdm

    episodes: list[Episode] = []
    rows: list[dict[str, Any]] = []
    errors_mm: list[float] = []
    bar = tqdm(total=len(targets_base_m), unit="target", file=out, disable=not progress, dynamic_ncols=True)
    try:
        for i, target_base_m in enumerate(targets_base_m):
            cell.place_target(target_base_m)
            episode = run_episode(
                client,
                model_id,
                robot,
                cell,
                geometry.home_joints_rad,
                geometry.max_steps,
                SimulatedCell.tool_offset_m,
                noise_mm,
            )
            true_target_m, true_tip_m = cell.truth()
            error_mm = float(np.linalg.norm(true_tip_m - true_target_m) * 1e3)
            row = {
                "target_base_m": target_base_m.tolist(),
                "reached": error_mm <= geometry.tolerance_m * 1e3,
                "error_mm": error_mm,
                "steps": episode.moves,
                "done": episode.done,
                "refused": episode.refused,
            }
            episodes.append(episode)
            rows.append(row)
            errors_mm.append(error_mm)
            reached = sum(r["reached"] for r in rows)
            if progress:
                bar.write(_target_line(i, len(targets_base_m), row), file=out)
            bar.set_postfix(
                reached=f"{reached}/{i + 1}", median_mm=f"{np.median(errors_mm):.2f}", refresh=False
            )
            bar.update()
    finally:
        bar.close()
    return episodes, rows


def _target_line(i: int, n: int, row: dict[str, Any]) -> str:
    line = (
        f"target {i + 1}/{n}: {'reached' if row['reached'] else 'MISSED '} {row['error_mm']:8.3f} mm "
        f"in {row['steps']:2d} steps"
    )
    if row["done"]:
        line += ", done"
    if row["refused"]:
        line += f", refused: {row['refused']}"
    return line


def _episode_summary(episodes: list[Episode], rows: list[dict[str, Any]]) -> dict[str, Any]:
    errors_mm = np.array([r["error_mm"] for r in rows])
    steps = np.array([r["steps"] for r in rows])
    latency_ms = np.array([t for e in episodes for t in e.act_latency_ms])
    return {
        "reached_fraction": float(np.mean([r["reached"] for r in rows])),
        "median_error_mm": float(np.median(errors_mm)),
        "p95_error_mm": float(np.percentile(errors_mm, 95)),
        "max_error_mm": float(errors_mm.max()),
        "mean_steps": float(steps.mean()),
        "max_steps_taken": int(steps.max()),
        "done_fraction": float(np.mean([r["done"] for r in rows])),
        # The service's promise: done means within the tolerance by the truth. Counted, not assumed.
        "done_but_missed": int(sum(r["done"] and not r["reached"] for r in rows)),
        "refused_episodes": int(sum(r["refused"] is not None for r in rows)),
        "act_calls": int(len(latency_ms)),
        "act_latency_ms_p50": float(np.median(latency_ms)) if len(latency_ms) else None,
        "act_latency_ms_p95": float(np.percentile(latency_ms, 95)) if len(latency_ms) else None,
    }


def _calibrate(
    client: HandEyeClient, model_id: str, cell: SimulatedCell, episodes: list[Episode], mode: SampleMode
) -> dict[str, Any]:
    """POST the samples, score the answer against the cell's true camera. A 422 (e.g. a 1-D model,
    whose tips lie on a line) is reported in ``calibration_error``; other failures are raised."""
    chosen = [s for e in episodes for s in e.samples] if mode == "all" else [e.samples[-1] for e in episodes]
    try:
        answer = client.calibrate(chosen, model_id=model_id, tool_offset_m=SimulatedCell.tool_offset_m)
    except ServiceError as exc:
        if exc.status != 422:
            raise
        return _no_calibration(str(exc)) | {"samples_sent": len(chosen)}
    rotation_error_deg, translation_error_mm = pose_errors(
        np.asarray(answer["T_base_cam"], float), cell.camera_pose().T_base_cam
    )
    rotation_sigma_deg = answer.get("rotation_sigma_deg")
    translation_sigma_mm = answer.get("translation_sigma_mm")
    return {
        "calibration_id": answer["id"],
        "calibration_error": None,
        "samples_sent": len(chosen),
        "n_samples": answer.get("n_samples"),
        "n_inliers": answer.get("n_inliers"),
        "residual_rms_mm": answer.get("residual_rms_mm"),
        "rotation_error_deg": rotation_error_deg,
        "translation_error_mm": translation_error_mm,
        "rotation_sigma_deg": rotation_sigma_deg,
        "translation_sigma_mm": translation_sigma_mm,
        # Whether the service's uncertainty covers the error it made (3 sigma), by the truth.
        "rotation_within_3_sigma": _within(rotation_error_deg, rotation_sigma_deg),
        "translation_within_3_sigma": _within(translation_error_mm, translation_sigma_mm),
    }


def _within(error: float, sigma: float | None, k: float = 3.0) -> bool | None:
    return None if sigma is None else bool(error <= k * sigma)


def _no_calibration(reason: str) -> dict[str, Any]:
    keys = (
        "calibration_id",
        "samples_sent",
        "n_samples",
        "n_inliers",
        "residual_rms_mm",
        "rotation_error_deg",
        "translation_error_mm",
        "rotation_sigma_deg",
        "translation_sigma_mm",
        "rotation_within_3_sigma",
        "translation_within_3_sigma",
    )
    return dict.fromkeys(keys) | {"calibration_error": reason}


def _touch_test(
    client: HandEyeClient,
    model_id: str,
    cell: SimulatedCell,
    geometry: ModelGeometry,
    calibration_id: str,
    touches: int,
    seed: int,
) -> dict[str, Any]:
    """New targets, each seen by the camera from home, mapped through the stored calibration by
    ``/predict?mode=transform`` and moved to in one movej; the error is the cell's truth. A target
    the service refuses (422 on ``target``: outside the box or out of reach through this
    calibration) counts as unreachable."""
    targets_base_m = geometry.draw_targets(touches, [seed, 2])
    errors_mm: list[float] = []
    for target_base_m in targets_base_m:
        cell.place_target(target_base_m)
        cell.movej(geometry.home_joints_rad)
        target_cam_m, _ = cell.see()
        try:
            answer = client.predict_transform(model_id, target_cam_m, calibration_id)
        except ServiceError as exc:
            # Only a refused target is a miss of the calibration; any other 422 is a bad request.
            if exc.status != 422 or {f for f, _ in exc.fields} != {"target"}:
                raise
            continue
        cell.movej(np.asarray(answer["joint_goals_rad"], float))
        true_target_m, true_tip_m = cell.truth()
        errors_mm.append(float(np.linalg.norm(true_tip_m - true_target_m) * 1e3))
    errors = np.array(errors_mm)
    return {
        "touches": touches,
        "touches_unreachable": touches - len(errors),
        "touch_median_error_mm": float(np.median(errors)) if len(errors) else None,
        "touch_p95_error_mm": float(np.percentile(errors, 95)) if len(errors) else None,
        "touch_max_error_mm": float(errors.max()) if len(errors) else None,
    }


def _no_touches(touches: int) -> dict[str, Any]:
    return {
        "touches": touches,
        "touches_unreachable": None,
        "touch_median_error_mm": None,
        "touch_p95_error_mm": None,
        "touch_max_error_mm": None,
    }
