"""A registered model as ``/predict`` and ``/act`` serve it: the policy loaded once (cached by model
id and weights sha256, so a warm request runs no torch.load, no hashing and no set-up), its box,
camera and pooled environments, and its :class:`Batcher`, which runs the policy-mode episodes of
every request for the model waiting when a round starts as one vectorised episode, one policy
call a step for all of them (services/serving/predict.py says how the episodes are run).
"""

from __future__ import annotations

import copy
import io
import queue
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from pydantic import ValidationError

from services.learning.episodes import EvaluatedEpisode, StepCounts, run_episodes
from services.learning.kinematic_episodes import run_kinematic
from services.learning.learners import load_policy
from services.learning.policy import Policy
from services.lru import LRU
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
class Counts(StepCounts):
    """What a model's batcher has done since it was loaded (machine-independent load figures):
    besides the policy calls and env steps of its episodes, the requests, their targets and the
    rounds (one vectorised episode for each sim their requests asked for)."""

    requests: int = 0
    targets: int = 0
    rounds: int = 0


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
        self._models: LRU[tuple[str, str], LoadedModel] = LRU(capacity)
        self._lock = threading.Lock()

    def peek(self, model_id: str, weights_sha256: str) -> LoadedModel | None:
        """The loaded model if it is cached, else None (no load)."""
        with self._lock:
            return self._models.get((model_id, weights_sha256))

    def get(self, model_id: str, weights_sha256: str, weights: Callable[[], bytes]) -> LoadedModel:
        """The loaded model; on a miss ``weights()`` fetches (and checks) the bytes to load."""
        cached = self.peek(model_id, weights_sha256)
        if cached is not None:
            return cached
        loaded = load_model(model_id, weights_sha256, weights())
        with self._lock:
            self._models.put((model_id, weights_sha256), loaded)
        return loaded

    def loaded(self) -> list[LoadedModel]:
        """The models loaded now, least recently used first."""
        with self._lock:
            return self._models.values()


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


# How a policy-mode answer runs its episodes: "kinematic" (the default) as arrays, the arm at its
# joint goals (services/learning/kinematic_episodes.py); "physics" in the MuJoCo servo simulator
# (services/learning/episodes.py, in the model's pooled environments).
SIMS = ("kinematic", "physics")


@dataclass
class _Request:
    targets_base_m: np.ndarray
    camera: CameraPose
    sim: str
    answer: Future[list[EvaluatedEpisode]] = field(default_factory=Future)


class Batcher:
    """Coalesces one model's concurrent policy-mode requests: a thread runs rounds, each one
    vectorised episode per sim (:func:`run_kinematic`, :func:`run_episodes`) over the targets of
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
    ) -> Future[list[EvaluatedEpisode]]:
        """The record of each target's episode (base frame, ``camera`` the true one, ``sim`` one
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
        loaded = self.loaded
        # One seed for every episode: an answer is the same whatever requests share its round.
        seeds = [loaded.spec.eval_seed] * len(targets)
        try:
            if sim == "physics":
                with loaded.envs(min(len(targets), MAX_ENVS)) as envs:
                    episodes = run_episodes(
                        loaded.policy, loaded.spec, targets, seeds, cameras, envs=envs, counts=self.counts
                    )
            else:
                episodes = run_kinematic(
                    loaded.policy, loaded.spec, loaded.action_fn, targets, cameras, seeds, self.counts
                )
        except Exception as exc:  # every waiting request hears of it; the thread serves on
            for request in batch:
                request.answer.set_exception(exc)
            return
        start = 0
        for request in batch:
            request.answer.set_result(episodes[start : start + len(request.targets_base_m)])
            start += len(request.targets_base_m)
