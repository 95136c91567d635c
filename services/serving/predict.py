"""Joint goals for camera-seen targets: the registered policy run closed-loop in the simulator,
or (transform mode) the model's stored calibration used the classical way.

A target arrives as the camera sees it (camera frame, metres). The true camera pose (the model's,
or a placement given with the request for a camera that has moved) puts it in the base frame, for
the simulator only; the policy itself sees nothing but camera-frame errors, as on the real robot.
Each target is one deterministic episode from the home pose; the joints it ends at are the goals.
In transform mode the fitted ``T_base_cam`` maps the target to a base-frame goal, IK gives the
joint goals, and one movej in the physics simulator shows where the tip really ends.

Loaded policies are cached by (model id, weights sha256), so a warm predict runs no torch.load,
no hashing and no model set-up.

Policy-mode episodes are stepped together: all targets of a request, and of every request for the
same model that is waiting when a round starts, run as one vectorised episode on the model's
:class:`Batcher` thread, one policy call a step for all of them. ``sim="kinematic"`` (the default)
runs them as arrays (services/learning/kinematic_episodes.py): the arm is at its joint goals after each step,
as a position-controlled UR10 is once it has stopped. ``sim="physics"`` runs each in the MuJoCo
servo simulator, from a pool of environments per model (a MuJoCo state costs more to build than
an episode takes), as ``run_episodes`` does for evaluation; a servo settles within 0.05 mm of its
goal, so the two answers agree but for the rare target whose episode ends a step apart.

A policy call is padded to a multiple of ``policy.POLICY_ROWS`` rows: a batched forward pass then
rounds every row the same way whatever else is in the batch, so a target's answer does not depend
on which requests it was coalesced with, and a GET, a POST batch and a coalesced request give the
same answer for it (``tests/test_predict_scaling.py``).
"""

from __future__ import annotations

import copy
import io
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike
from pydantic import ValidationError

from services.calibration.fit import transform
from services.calibration.from_policy import movej_from_home
from services.learning.kinematic_episodes import run_kinematic
from services.learning.policy import Policy, act_padded, load_policy
from services.robot import kinematics
from services.spec import JobSpec
from services.task.camera import CameraPose
from services.task.env import HandEyeEnv, action_function, target_box
from services.task.shaping import ActionFunction


class TargetOutOfReach(ValueError):
    """The target (base frame) lies outside the box the model was trained to reach."""


class ModelIncompatible(RuntimeError):
    """The model's stored spec does not validate against this version's JobSpec."""


# Environments one round steps at once; a round with more targets starts the rest as these finish.
MAX_ENVS = 64
# Targets one round takes: pending requests beyond it wait for the next round (a larger request
# runs alone), so one big batch delays the one-target requests behind it by one round at most.
MAX_ROUND_TARGETS = 256


@dataclass
class Counts:
    """What a model's batcher has done since it was loaded (machine-independent load figures)."""

    requests: int = 0
    targets: int = 0
    rounds: int = 0  # rounds: one vectorised episode for each sim their requests asked for
    policy_calls: int = 0
    env_steps: int = 0


@dataclass(frozen=True)
class LoadedModel:
    model_id: str
    weights_sha256: str
    policy: Policy
    spec: JobSpec
    box_lo_m: np.ndarray
    box_hi_m: np.ndarray
    camera: CameraPose
    action_fn: ActionFunction
    # Idle environments; a request takes one (or builds one when all are busy) and gives it back.
    _envs: queue.SimpleQueue = field(default_factory=queue.SimpleQueue, repr=False)
    batcher: Batcher = field(init=False, repr=False)
    # placement_report for the model's own camera, the usual request's (a rotation fit: ~0.1 ms).
    _nominal_placement: dict[str, Any] = field(init=False, repr=False)

    @property
    def _physics_spec(self) -> JobSpec:
        """The spec with the MuJoCo servo simulator, whatever sim the model was trained in:
        ``sim=physics`` answers, and transform mode's movej, run in it."""
        return self.spec.model_copy(update={"sim": "physics"})

    def __post_init__(self) -> None:
        object.__setattr__(self, "batcher", Batcher(self))
        object.__setattr__(self, "_nominal_placement", placement_report(self, self.camera))

    def placement(self, camera: CameraPose | None) -> dict[str, Any]:
        """``placement_report`` for ``camera`` (None: the model's own), a copy the caller may keep."""
        if camera is None:
            return copy.deepcopy(self._nominal_placement)
        return placement_report(self, camera)

    @contextmanager
    def env(self) -> Iterator[HandEyeEnv]:
        with self.envs(1) as (env,):
            yield env

    @contextmanager
    def envs(self, n: int) -> Iterator[list[HandEyeEnv]]:
        """``n`` environments from the pool (built when it has fewer), given back afterwards."""
        taken: list[HandEyeEnv] = []
        try:
            for _ in range(n):
                try:
                    taken.append(self._envs.get_nowait())
                except queue.Empty:
                    taken.append(HandEyeEnv(self._physics_spec))
            yield taken
        finally:
            for env in taken:
                self._envs.put(env)


def load_model(model_id: str, weights_sha256: str, weights: bytes) -> LoadedModel:
    policy = load_policy(io.BytesIO(weights))
    try:
        spec = JobSpec.model_validate(policy.spec)
    except ValidationError as exc:
        fields = ", ".join(".".join(map(str, e["loc"])) for e in exc.errors())
        raise ModelIncompatible(
            f"model {model_id} was trained with a spec this version of the service cannot read "
            f"({fields}); re-train it with this version"
        ) from exc
    lo, hi = target_box(spec)
    camera = spec.camera.pose()
    return LoadedModel(model_id, weights_sha256, policy, spec, lo, hi, camera, action_function(spec))


class PolicyCache:
    """Least-recently-used cache of loaded models, safe to share between request threads."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self._models: OrderedDict[tuple[str, str], LoadedModel] = OrderedDict()
        self._lock = threading.Lock()

    def peek(self, model_id: str, weights_sha256: str) -> LoadedModel | None:
        """The loaded model if it is cached, else None (no load)."""
        key = (model_id, weights_sha256)
        with self._lock:
            loaded = self._models.get(key)
            if loaded is not None:
                self._models.move_to_end(key)
            return loaded

    def get(self, model_id: str, weights_sha256: str, weights: Callable[[], bytes]) -> LoadedModel:
        """The loaded model; on a miss ``weights()`` fetches (and checks) the bytes to load."""
        cached = self.peek(model_id, weights_sha256)
        if cached is not None:
            return cached
        key = (model_id, weights_sha256)
        loaded = load_model(model_id, weights_sha256, weights())
        with self._lock:
            self._models[key] = loaded
            while len(self._models) > self.capacity:
                self._models.popitem(last=False)
        return loaded

    def loaded(self) -> list[LoadedModel]:
        """The models loaded now, least recently used first."""
        with self._lock:
            return list(self._models.values())


def check_reachable(loaded: LoadedModel, target_base_m: np.ndarray) -> None:
    """Refuse targets outside the trained box (by more than the tolerance): the policy's actions
    only reach inside it, so it would fail there for certain."""
    slack_m = loaded.spec.tolerance_m
    below = loaded.box_lo_m - slack_m - target_base_m
    above = target_base_m - loaded.box_hi_m - slack_m
    for axis, name in enumerate("xyz"):
        if below[axis] > 0 or above[axis] > 0:
            raise TargetOutOfReach(
                f"target {np.round(target_base_m, 5).tolist()} m (base frame) is "
                f"{max(below[axis], above[axis]) * 1000:.1f} mm outside the model's target box on "
                f"base {name}: the model was trained for {name} in "
                f"[{loaded.box_lo_m[axis]:.5f}, {loaded.box_hi_m[axis]:.5f}] m (tolerance "
                f"{slack_m * 1000:g} mm); train a model whose box contains the target"
            )


def placement_report(loaded: LoadedModel, camera: CameraPose) -> dict[str, Any]:
    """How far ``camera`` is from the model's nominal camera, and whether that is inside the range
    of placements it was trained on (``camera.randomise``; none for a fixed-camera model)."""
    rotation_deg, offset_m = camera.offset_from(loaded.camera)
    span = loaded.spec.camera.randomise
    # Slack of 0.01 deg and 0.1 mm: the nominal's own pose sent back rounded to 4 decimals should
    # still count as the trained camera.
    max_deg, max_m = (span.rotation_deg, span.position_m) if span else (0.0, 0.0)
    inside = bool(np.all(np.abs(rotation_deg) <= max_deg + 0.01) and np.all(np.abs(offset_m) <= max_m + 1e-4))
    return {
        "rotation_deg": rotation_deg.tolist(),
        "offset_m": offset_m.tolist(),
        "trained_range": {"rotation_deg": max_deg, "position_m": max_m},
        "inside_trained_range": inside,
    }


def run_batch(
    loaded: LoadedModel,
    targets_base_m: np.ndarray,
    cameras: Sequence[CameraPose],
    counts: Counts | None = None,
) -> list[dict[str, Any]]:
    """One deterministic episode per target (base frame, with its true camera) from the home pose
    until the tip is within tolerance or time is up, all stepped together: one padded policy call
    a step for every running episode, at most MAX_ENVS at a time. Returns each episode's last info."""
    n = len(targets_base_m)
    infos: list[dict[str, Any]] = [{} for _ in range(n)]
    queued = iter(range(n))
    running: dict[int, tuple[int, np.ndarray]] = {}  # env slot -> (target index, observation)
    with loaded.envs(min(n, MAX_ENVS)) as envs:

        def start(slot: int) -> None:
            i = next(queued, None)
            if i is None:
                return
            # Seeded and given the camera on every reset: a pooled env keeps nothing from its last
            # use, and each episode is the same whichever env and round it runs in.
            options = {"target_base_m": targets_base_m[i], "camera": cameras[i]}
            obs, _ = envs[slot].reset(seed=loaded.spec.eval_seed, options=options)
            running[slot] = (i, obs)

        for slot in range(len(envs)):
            start(slot)
        while running:
            slots = list(running)
            actions = act_padded(loaded.policy, np.stack([running[s][1] for s in slots]))
            if counts is not None:
                counts.policy_calls += 1
                counts.env_steps += len(slots)
            for slot, action in zip(slots, actions, strict=True):
                i = running.pop(slot)[0]
                obs, _, terminated, truncated, info = envs[slot].step(action)
                if terminated or truncated:
                    infos[i] = info
                    start(slot)
                else:
                    running[slot] = (i, obs)
    return infos


# How a policy-mode answer runs its episodes: "kinematic" (the default) as arrays, the arm at its
# joint goals (services/learning/kinematic_episodes.py); "physics" in the MuJoCo servo simulator (run_batch).
SIMS = ("kinematic", "physics")


@dataclass
class _Request:
    targets_base_m: np.ndarray
    camera: CameraPose
    sim: str
    answer: Future[list[dict[str, Any]]] = field(default_factory=Future)


class Batcher:
    """Coalesces one model's concurrent policy-mode requests: a thread runs rounds, each one
    vectorised episode per sim (:func:`run_kinematic`, :func:`run_batch`) over the targets of
    every request pending when it starts (up to MAX_ROUND_TARGETS). Each request is a Future the
    round completes: :func:`predict` waits for it, the async route awaits it. An idle batcher costs
    nothing: its thread starts with the first request and ends after ``idle_s`` without one (so an
    evicted model's thread ends too).

    ``max_wait_s`` is how long a round waits for more requests after the first; 0 runs at once
    with whatever is pending: under load requests pile up while a round runs, and the next round
    takes them all, so a lone request waits for nothing.
    """

    def __init__(self, loaded: LoadedModel, max_wait_s: float = 0.0, idle_s: float = 5.0):
        self.loaded, self.max_wait_s, self.idle_s = loaded, max_wait_s, idle_s
        self.counts = Counts()
        self._pending: queue.SimpleQueue[_Request] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def submit(
        self, targets_base_m: np.ndarray, camera: CameraPose, sim: str = "kinematic"
    ) -> Future[list[dict[str, Any]]]:
        """The last info of each target's episode (base frame, ``camera`` the true one, ``sim`` one
        of SIMS), to come from the next round: a thread waits for it (``.result()``), an async
        caller awaits it (``asyncio.wrap_future``) and holds no thread while the round runs."""
        if sim not in SIMS:
            raise ValueError(f"sim {sim!r} is none of {SIMS}")
        request = _Request(np.asarray(targets_base_m, float).reshape(-1, 3), camera, sim)
        if not len(request.targets_base_m):
            request.answer.set_result([])
            return request.answer
        with self._lock:
            self._pending.put(request)
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._serve, name=f"predict-{self.loaded.model_id[:8]}", daemon=True
                )
                self._thread.start()
        return request.answer

    def _serve(self) -> None:
        # torch's thread count (the API sets one) reaches OpenMP only in the thread that sets it: a
        # new thread's products run on OpenMP's default team, one thread a core, whose hand-offs
        # cost more than these small products (a one-target round: 9 ms with this line, 30-140 ms
        # without, on two loaded cores; OMP_NUM_THREADS=1 in the environment does the same).
        torch.set_num_threads(torch.get_num_threads())
        carried: _Request | None = None  # taken, but did not fit in the last round
        try:
            while True:
                if carried is None:
                    try:
                        carried = self._pending.get(timeout=self.idle_s)
                    except queue.Empty:
                        with self._lock:  # a request put after the timeout finds no thread: start anew
                            if self._pending.empty():
                                self._thread = None
                                return
                        continue
                batch, carried = self._collect(carried)
                self._round(batch)
        except BaseException:
            with self._lock:  # never a dead thread on record: the next request starts a new one
                self._thread = None
            raise

    def _collect(self, first: _Request) -> tuple[list[_Request], _Request | None]:
        """``first`` and the requests pending now (or within max_wait_s) that fit in one round;
        the one that did not fit, if any."""
        batch, size = [first], len(first.targets_base_m)
        deadline = time.monotonic() + self.max_wait_s
        while size < MAX_ROUND_TARGETS:
            try:
                wait_s = deadline - time.monotonic()
                request = self._pending.get(timeout=wait_s) if wait_s > 0 else self._pending.get_nowait()
            except queue.Empty:
                break
            if size + len(request.targets_base_m) > MAX_ROUND_TARGETS:
                return batch, request
            batch.append(request)
            size += len(request.targets_base_m)
        return batch, None

    def _round(self, batch: list[_Request]) -> None:
        # A request its caller gave up on (an async route's cancelled await cancels the Future) is
        # dropped; the others can no longer be cancelled, so answering them cannot fail.
        batch = [r for r in batch if r.answer.set_running_or_notify_cancel()]
        if not batch:
            return
        self.counts.rounds += 1
        for sim in SIMS:  # one vectorised episode per kind the batch holds
            if requests := [r for r in batch if r.sim == sim]:
                self._episodes(requests, sim)

    def _episodes(self, batch: list[_Request], sim: str) -> None:
        targets = np.concatenate([r.targets_base_m for r in batch])
        cameras = [r.camera for r in batch for _ in r.targets_base_m]
        self.counts.requests += len(batch)
        self.counts.targets += len(targets)
        try:
            if sim == "physics":
                infos = run_batch(self.loaded, targets, cameras, self.counts)
            else:
                loaded = self.loaded
                infos, calls = run_kinematic(
                    loaded.policy, loaded.spec, loaded.action_fn, targets, cameras, loaded.spec.eval_seed
                )
                self.counts.policy_calls += calls
                self.counts.env_steps += sum(info["steps"] for info in infos)
        except Exception as exc:  # every waiting request hears of it; the thread serves on
            for request in batch:
                request.answer.set_exception(exc)
            return
        start = 0
        for request in batch:
            request.answer.set_result(infos[start : start + len(request.targets_base_m)])
            start += len(request.targets_base_m)


class Prediction:
    """One policy-mode request on its way: its targets checked and submitted to the model's
    :class:`Batcher` (``pending``), and :meth:`results`, the answers from its episodes' infos.
    :func:`predict` waits for it on the calling thread; an async route awaits ``pending``."""

    def __init__(
        self, loaded: LoadedModel, targets_cam_m: ArrayLike, camera: CameraPose | None, sim: str
    ) -> None:
        """Raises TargetOutOfReach naming the first target outside the model's box."""
        true_camera = camera or loaded.camera
        self.loaded, self.sim = loaded, sim
        self.placement = loaded.placement(camera)
        self.targets_cam_m = np.asarray(targets_cam_m, float)
        targets_base_m = np.array([true_camera.to_base(p) for p in self.targets_cam_m])
        for i, p_base in enumerate(targets_base_m):
            try:
                check_reachable(loaded, p_base)
            except TargetOutOfReach as exc:
                if len(targets_base_m) == 1:
                    raise
                raise TargetOutOfReach(f"targets[{i}]: {exc}") from exc
        self.pending = loaded.batcher.submit(targets_base_m, true_camera, sim)

    def results(self, infos: list[dict[str, Any]]) -> list[dict[str, Any]]:
        loaded, placement = self.loaded, self.placement
        tolerance_m = loaded.spec.tolerance_m
        results = []
        for p_cam, info in zip(self.targets_cam_m, infos, strict=True):
            result = {
                "model_id": loaded.model_id,
                "mode": "policy",
                "sim": self.sim,
                "target_cam_m": p_cam.tolist(),
                "target_base_m": info["target_base_m"].tolist(),
                "goal_base_m": None,
                "joint_goals_rad": info["joints_rad"].tolist(),
                "tip_base_m": info["tip_base_m"].tolist(),
                "steps": int(info["steps"]),
                "reached": bool(info["success"]),
                "final_error_m": float(info["ttd_m"]),
                "placement": placement,
                "detail": None,
            }
            if not result["reached"]:
                result["detail"] = (
                    f"the policy ended {result['final_error_m'] * 1000:.2f} mm from the target after "
                    f"{result['steps']} steps, outside the model's tolerance of "
                    f"{tolerance_m * 1000:g} mm (the model's held-out success is in its metrics)"
                )
                if not placement["inside_trained_range"]:
                    result["detail"] += "; the camera placement is outside the range the model was trained on"
            results.append(result)
        return results


def predict(
    loaded: LoadedModel, targets_cam_m: ArrayLike, camera: CameraPose | None = None, sim: str = "kinematic"
) -> list[dict[str, Any]]:
    """One closed-loop episode per camera-frame target (``sim`` one of SIMS), coalesced with the
    other requests for the model (:class:`Batcher`); raises TargetOutOfReach naming the first
    target that is outside the model's box."""
    prediction = Prediction(loaded, targets_cam_m, camera, sim)
    return prediction.results(prediction.pending.result())


def predict_transform(
    loaded: LoadedModel,
    targets_cam_m: np.ndarray,
    T_base_cam: np.ndarray,
    camera: CameraPose | None = None,
    *,
    calibration_id: str | None = None,
    tool_offset_m: np.ndarray | None = None,
) -> list[dict[str, Any]]:
    """Joint goals through the fitted ``T_base_cam``, no policy: goal = R p_cam + t, IK from the
    home pose, one movej in the physics simulator; the error is the settled tip's distance from
    the target where the true camera (the model's, or ``camera``) puts it.

    With ``calibration_id`` the fit is a client's stored calibration of its own camera, whose true
    pose the service does not know: only ``camera`` can say where it is, and without one
    ``reached`` and ``final_error_m`` are None and ``target_base_m`` is the target mapped through
    the fit. ``tool_offset_m`` (the calibration's tool) is the tip IK places and the tip reported;
    None is the model's needle.

    Every goal is solved before anything moves: raises TargetOutOfReach naming the first target
    whose goal has no joint solution. There is no box check as in policy mode: the arm goes
    wherever IK reaches, though the calibration's accuracy was measured inside the box.
    """
    true_camera = camera if calibration_id is not None else camera or loaded.camera
    fitted_camera = CameraPose(T_base_cam[:3, 3].copy(), T_base_cam[:3, :3].copy())
    placement = placement_report(loaded, true_camera or fitted_camera)
    source = f"calibration {calibration_id}" if calibration_id is not None else "the model's calibration"
    ik_tool_m = kinematics.TOOL_OFFSET_M if tool_offset_m is None else np.asarray(tool_offset_m, float)
    targets_cam_m = np.asarray(targets_cam_m, float)
    goals_base_m = transform(T_base_cam, targets_cam_m)
    tolerance_m = loaded.spec.tolerance_m
    results = []
    with loaded.env() as env:  # only its arm and home pose: no episode runs
        q_goals_rad = []
        for i, goal_base_m in enumerate(goals_base_m):
            try:
                q_goals_rad.append(
                    kinematics.ik(goal_base_m, env.q_home_rad, tool_offset_m=ik_tool_m, arm=env.arm)
                )
            except kinematics.Unreachable as exc:
                which = f"targets[{i}]: " if len(goals_base_m) > 1 else ""
                raise TargetOutOfReach(
                    f"{which}mapped through {source} the target is "
                    f"{np.round(goal_base_m, 5).tolist()} m (base frame), which the arm cannot reach: {exc}"
                ) from exc
        for p_cam, goal_base_m, q_goal_rad in zip(targets_cam_m, goals_base_m, q_goals_rad, strict=True):
            tip_base_m = movej_from_home(env.sim, env.q_home_rad, q_goal_rad)
            if tool_offset_m is not None:  # the client's tool, not the simulator's needle
                tip_base_m = kinematics.fk(env.sim.joints_rad(), ik_tool_m, arm=env.arm)[0]
            result = {
                "model_id": loaded.model_id,
                "mode": "transform",
                "sim": "physics",  # the one movej
                "target_cam_m": p_cam.tolist(),
                "goal_base_m": goal_base_m.tolist(),
                "joint_goals_rad": q_goal_rad.tolist(),
                "tip_base_m": tip_base_m.tolist(),
                "steps": 1,
                "placement": placement,
            }
            if true_camera is None:
                results.append(
                    {
                        **result,
                        "target_base_m": goal_base_m.tolist(),
                        "reached": None,
                        "final_error_m": None,
                        "detail": _no_ground_truth(calibration_id),
                    }
                )
                continue
            target_base_m = true_camera.to_base(p_cam)
            error_m = float(np.linalg.norm(tip_base_m - target_base_m))
            reached = error_m <= tolerance_m
            if calibration_id is not None:
                why = (
                    f"calibration {calibration_id} is that far off for this camera (its sigmas are in "
                    f"GET /calibrations/{calibration_id})"
                )
            else:
                why = (
                    "the camera has moved since training, or the calibration is that far off here (its "
                    f"touch test is in GET /models/{loaded.model_id}/calibration)"
                )
            results.append(
                {
                    **result,
                    "target_base_m": target_base_m.tolist(),
                    "reached": reached,
                    "final_error_m": error_m,
                    "detail": None
                    if reached
                    else (
                        f"through {source} the tip ended {error_m * 1000:.2f} mm from the "
                        f"target, outside the model's tolerance of {tolerance_m * 1000:g} mm: {why}"
                    ),
                }
            )
    return results


def _no_ground_truth(calibration_id: str | None) -> str:
    return (
        f"no ground truth: calibration {calibration_id} is of a client's camera, whose true pose the "
        "service does not know, so reached and final_error_m are null; target_base_m is the target "
        "mapped through the calibration and tip_base_m where the simulated arm's tip settles at the "
        "joint goals (give a camera placement to have the simulator judge them)"
    )
