"""``handeye drive --mode episodes``: an episode of ``/act`` per target, then ``POST
/calibrations`` with the samples the episodes took, scored by the cell's truth when it has one."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, TextIO

import numpy as np

from services.calibration.fit import pose_errors
from services.cell.cells import DriveCell
from services.cell.client import HandEyeClient, ServiceError
from services.cell.drive_recording import DriveRecorder
from services.cell.drive_report import episode_row, no_calibration, target_line, within
from services.cell.episode import Episode, run_episode
from services.cell.model_geometry import ModelGeometry
from services.cell.protocol import Robot, SightingCamera
from services.robot import kinematics

SampleMode = Literal["all", "final"]
SAMPLE_MODES: tuple[SampleMode, ...] = ("all", "final")


def drive_targets(
    client: HandEyeClient,
    model_id: str,
    cell: DriveCell,
    robot: Robot,
    geometry: ModelGeometry,
    targets_base_m: Any,
    noise_mm: float,
    progress: bool,
    out: TextIO,
    recorder: DriveRecorder | None,
    done: list[tuple[Episode, dict[str, Any]]],
    saved: Callable[[], None] = lambda: None,
) -> tuple[list[Episode], list[dict[str, Any]]]:
    """One episode per target, from home; ``done`` holds the first targets' episodes and rows
    (a session's before an interruption), which are not driven again, and each new one is added
    to it (``saved`` called after each). Returns every target's episode and row."""
    from tqdm import tqdm

    n = len(targets_base_m)
    # A camera with covariances sends them; the point camera its noise, as camera_noise_mm.
    camera_noise_mm = None if isinstance(cell.camera, SightingCamera) else noise_mm
    bar = tqdm(total=n, initial=len(done), unit="target", file=out, disable=not progress, dynamic_ncols=True)
    try:
        for i, target_base_m in enumerate(targets_base_m):
            if i < len(done):
                continue
            cell.place(f"target {i + 1} of {n}", target_base_m)
            episode = run_episode(
                client, model_id, robot, cell.camera, geometry.home_joints_rad, geometry.max_steps,
                kinematics.TOOL_OFFSET_M, camera_noise_mm, recorder, i, tool_rotation=cell.tool_rotation_base,
            )  # fmt: skip
            row = episode_row(cell, geometry.tolerance_m, target_base_m, episode)
            done.append((episode, row))
            saved()
            if progress:
                bar.write(target_line(i, n, row), file=out)
            reached = [r["reached"] for _, r in done if r["reached"] is not None]
            bar.set_postfix(reached=f"{sum(reached)}/{len(reached)}", refresh=False)
            bar.update()
    finally:
        bar.close()
    return [e for e, _ in done], [r for _, r in done]


def calibrate_episodes(
    client: HandEyeClient, model_id: str, cell: DriveCell, episodes: list[Episode], mode: SampleMode
) -> dict[str, Any]:
    """POST the samples, score the answer against the cell's true camera (a simulation). A 422
    (e.g. a 1-D model, whose tips lie on a line) is reported in ``calibration_error``; other
    failures are raised."""
    chosen = (
        [s for e in episodes for s in e.samples]
        if mode == "all"
        else [e.samples[-1] for e in episodes if e.samples]
    )
    try:
        answer = client.calibrate(chosen, model_id=model_id, tool_offset_m=kinematics.TOOL_OFFSET_M)
    except ServiceError as exc:
        if exc.status != 422:
            raise
        return no_calibration(str(exc)) | {"samples_sent": len(chosen)}
    rotation_sigma_deg = answer.get("rotation_sigma_deg")
    translation_sigma_mm = answer.get("translation_sigma_mm")
    true_camera = cell.true_camera()
    rotation_error_deg = translation_error_mm = None
    if true_camera is not None:
        rotation_error_deg, translation_error_mm = pose_errors(
            np.asarray(answer["T_base_cam"], float), true_camera.T_base_cam
        )
    return {
        "calibration_id": answer["id"],
        "calibration_error": None,
        "samples_sent": len(chosen),
        "n_samples": answer.get("n_samples"),
        "n_inliers": answer.get("n_inliers"),
        "residual_rms_mm": answer.get("residual_rms_mm"),
        "calibration_weighted": all(s.tip_cov_cam_mm2 is not None for s in chosen),
        "rotation_error_deg": rotation_error_deg,
        "translation_error_mm": translation_error_mm,
        "rotation_sigma_deg": rotation_sigma_deg,
        "translation_sigma_mm": translation_sigma_mm,
        # Whether the service's uncertainty covers the error it made (3 sigma), by the truth.
        "rotation_within_3_sigma": within(rotation_error_deg, rotation_sigma_deg),
        "translation_within_3_sigma": within(translation_error_mm, translation_sigma_mm),
    }
