"""One episode of the closed loop on a cell: the loop a real cell runs, over ``/act`` only.

    movej(home_joints_rad)                                   # where every training episode began
    up to max_steps times:
        target_cam_m, tip_cam_m (+ covariances) = camera     # the arm is at rest
        sample (tip_cam_m, joints_rad)                       # a calibration pair, this pose
        answer = POST /models/{id}/act (..., prev_action)    # prev_action: the last answer's action
        stop if answer.done, else movej(answer.joint_goals_rad)

After the last allowed move the settled pose is seen and sampled once more (not acted on). A
camera that sees with covariances (:class:`~services.cell.protocol.SightingCamera`) sends them
with every step and sample; one that cannot see a point (:class:`NotSeen`) ends the episode
there, with nothing sent for that pose.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from services.cell.client import HandEyeClient, Sample, ServiceError
from services.cell.protocol import Camera, NotSeen, Robot, SightingCamera
from services.vision.sighting import Sighting


class SightingRecorder(Protocol):
    """Gets every sighting of an episode with the joints it was taken at and what ``/act`` said
    (None for the last pose, or when the episode ended there); ``sighting`` is None for a camera
    that sees only the two points."""

    def sighting(
        self,
        episode: int,
        step: int,
        joints_rad: np.ndarray,
        sighting: Sighting | None,
        answer: dict[str, Any] | None,
    ) -> None: ...


@dataclass
class Episode:
    """One target's episode as the cell lived it: a sample per settled pose (in order), the
    moves made, whether the service said ``done``, every ``/act`` round trip's latency, the
    service's message if it refused a step part-way, the camera's if it could not see, and the
    sightings' noise (along / across the line of sight, mm, per point) when the camera reports it."""

    samples: list[Sample] = field(default_factory=list)
    moves: int = 0
    done: bool = False
    act_latency_ms: list[float] = field(default_factory=list)
    refused: str | None = None
    unseen: str | None = None
    noise_mm: list[tuple[float, float, float, float]] = field(default_factory=list)
    noise_warning: str | None = None


def run_episode(
    client: HandEyeClient,
    model_id: str,
    robot: Robot,
    camera: Camera,
    home_joints_rad: ArrayLike,
    max_steps: int,
    tool_offset_m: ArrayLike | None = None,
    camera_noise_mm: float | None = None,
    recorder: SightingRecorder | None = None,
    index: int = 0,
    go_home: bool = True,
    tool_rotation: Callable[[np.ndarray], np.ndarray | None] | None = None,
    target_still: bool = False,
    calibration_id: str | None = None,
) -> Episode:
    """One episode from home towards the target the camera sees (module docstring).

    Uses nothing but the Robot and Camera protocols, so it is the loop a real cell runs. A step
    the service refuses (422) at the home pose is raised: the cell's setup is wrong for this model
    (units, tool, a target outside the trained box), and every episode would fail the same way. A
    refusal later in the episode ends it, with the service's message in ``refused``; a point the
    camera cannot see ends it with the camera's message in ``unseen``. ``camera_noise_mm`` is sent
    for a camera without covariances; ``recorder`` gets each sighting, ``index`` the episode's.
    ``go_home=False`` starts where the arm is (after a move through a calibration).
    ``tool_rotation`` (the tool's orientation in the base frame at given joints: the arm's forward
    kinematics) and the target lying still through the episode (``target_still``: since the
    camera's sighting before the episode, too) are told to a camera that sights.
    """
    episode = Episode()
    if go_home:
        robot.movej(np.asarray(home_joints_rad, float), long_move=True)
    prev_action: list[float] | None = None
    while True:
        joints_rad = np.asarray(robot.joints_rad(), float)
        sighting: Sighting | None = None
        try:
            if isinstance(camera, SightingCamera):
                still = target_still or episode.moves > 0
                rotation = None if tool_rotation is None else tool_rotation(joints_rad)
                sighting = camera.sight(tool_rotation_base=rotation, target_still=still)
                target_cam_m, tip_cam_m = sighting.target.p_cam_m, sighting.tip.p_cam_m
            else:
                target_cam_m, tip_cam_m = camera.see()
        except NotSeen as exc:
            episode.unseen = str(exc)
            return episode
        covariances: dict[str, np.ndarray] = {}
        if sighting is not None:
            covariances = {
                "target_cov_cam_mm2": sighting.target.cov_cam_m2 * 1e6,
                "tip_cov_cam_mm2": sighting.tip.cov_cam_m2 * 1e6,
            }
            episode.noise_mm.append(
                (
                    sighting.target.sigma_along_axis_mm,
                    sighting.target.sigma_across_axis_mm,
                    sighting.tip.sigma_along_axis_mm,
                    sighting.tip.sigma_across_axis_mm,
                )
            )
        episode.samples.append(
            Sample(np.asarray(tip_cam_m, float), joints_rad, covariances.get("tip_cov_cam_mm2"))
        )
        if episode.moves >= max_steps:  # the last pose is sampled for the calibration, not acted on
            _record(recorder, index, episode.moves, joints_rad, sighting, None)
            return episode
        start = time.perf_counter()
        try:
            answer = client.act(
                model_id,
                target_cam_m,
                tip_cam_m,
                joints_rad,
                prev_action,
                tool_offset_m,
                None if covariances else camera_noise_mm,
                **covariances,
                calibration_id=calibration_id,
            )
        except ServiceError as exc:
            if exc.status != 422 or episode.moves == 0:
                raise
            episode.refused = str(exc)
            _record(recorder, index, episode.moves, joints_rad, sighting, None)
            return episode
        finally:
            episode.act_latency_ms.append((time.perf_counter() - start) * 1e3)
        episode.noise_warning = episode.noise_warning or answer.get("noise_warning")
        _record(recorder, index, episode.moves, joints_rad, sighting, answer)
        if answer["done"]:
            episode.done = True
            return episode
        robot.movej(np.asarray(answer["joint_goals_rad"], float))
        prev_action = answer["action"]
        episode.moves += 1


def _record(
    recorder: SightingRecorder | None,
    index: int,
    step: int,
    joints_rad: np.ndarray,
    sighting: Sighting | None,
    answer: dict[str, Any] | None,
) -> None:
    if recorder is not None:
        recorder.sighting(index, step, joints_rad, sighting, answer)
