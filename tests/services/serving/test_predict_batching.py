"""``/predict``'s policy mode at scale (services/serving/predict.py): every request's targets, and
concurrent requests coalesced, stepped as one vectorised episode give each target the answer of
its own one-target episode, whatever it was batched with, in either ``sim``: the physics servo
environments stepped together, or the kinematic episode as arrays (services/learning/kinematic_episodes.py).

The model is trained here: a tiny 3-D physics job with camera noise (so each episode also draws
from the environment's seeded generator) whose episodes end at different steps, some at the step
limit. The reference is the one-target episode ``predict`` ran before it batched, in a fresh
environment of the same ``sim``.
"""

from __future__ import annotations

import io
import threading
from collections.abc import Callable

import numpy as np
import pytest
import torch

from services.learning import episodes, kinematic_episodes
from services.learning.policy import act_padded
from services.learning.training import train
from services.serving import loaded_model
from services.serving.loaded_model import SIMS, LoadedModel, load_model
from services.serving.predict import predict
from services.task.camera import CameraPose
from services.task.env import HandEyeEnv

SPEC = {
    "dimension": 3,
    "sim": "physics",
    "seed": 7,
    "camera": {"noise_mm": 0.3},
    "budget": {"max_episodes": 200, "max_seconds": 300, "stop_at_success": None},
    "eval_episodes": 20,
    "ppo": {"n_envs": 4, "rollout_steps": 256, "epochs": 4, "log_std_init": 0.0},
}
# The documented tolerance against the former batch-1 forward passes (module docstring of
# services/serving/predict.py): float32 rounding of the policy's output, nothing more.
JOINTS_TOL_RAD = 1e-6
TIP_TOL_M = 1e-6
# The array episode against the environment's kinematic one: numpy's trigonometry against math's,
# the last bits of a float64 (measured: 9e-15 rad).
ARRAYS_TOL = 1e-9


def _load(policy) -> LoadedModel:
    weights = io.BytesIO()
    policy.save(weights)
    return load_model("a" * 32, "sha", weights.getvalue())


@pytest.fixture(scope="module")
def loaded() -> LoadedModel:
    """The trained model with its step limit lowered to its median episode's steps, so that
    whatever training gives, about half the episodes reach and the rest end at the limit."""
    torch.set_num_threads(1)
    policy = train(SPEC).policy
    steps = sorted(
        r["steps"] for r in predict(_load(policy), targets_cam(_load(policy), 70, seed=0), sim="physics")
    )
    policy.spec = {**policy.spec, "max_steps": steps[len(steps) // 2]}
    return _load(policy)


def targets_cam(loaded: LoadedModel, n: int, seed: int, camera: CameraPose | None = None) -> np.ndarray:
    """``n`` targets in the model's box as ``camera`` (None: the model's) sees them."""
    p_base = np.random.default_rng(seed).uniform(loaded.box_lo_m, loaded.box_hi_m, (n, 3))
    return np.array([(camera or loaded.camera).to_camera(p) for p in p_base])


def one_target_episode(
    loaded: LoadedModel,
    p_cam: np.ndarray,
    act: Callable[[np.ndarray], np.ndarray],
    camera: CameraPose | None = None,
    sim: str = "physics",
) -> dict:
    """The episode ``predict`` ran per target before it batched: a fresh environment of ``sim``,
    reset with the evaluation seed, one policy call of one row a step."""
    camera = camera or loaded.camera
    env = HandEyeEnv(loaded.spec.model_copy(update={"sim": sim}))
    options = {"target_base_m": camera.to_base(p_cam), "camera": camera}
    obs, _ = env.reset(seed=loaded.spec.eval_seed, options=options)
    while True:
        obs, _, terminated, truncated, info = env.step(act(obs[None])[0])
        if terminated or truncated:
            return {
                "joint_goals_rad": info["joints_rad"].tolist(),
                "tip_base_m": info["tip_base_m"].tolist(),
                "steps": int(info["steps"]),
                "reached": bool(info["success"]),
                "final_error_m": float(info["ttd_m"]),
            }


def answer(result: dict) -> dict:
    return {k: result[k] for k in ("joint_goals_rad", "tip_base_m", "steps", "reached", "final_error_m")}


def test_padded_policy_rows_do_not_depend_on_the_batch(loaded):
    """What the batching rests on (POLICY_ROWS): a row's action is the same bits in any padded
    batch, alone or among others, at any position."""
    obs = np.random.default_rng(0).normal(size=(300, 6)).astype(np.float32)
    alone = np.concatenate([act_padded(loaded.policy, obs[i : i + 1]) for i in range(len(obs))])
    for n in (2, 3, 15, 16, 17, 50, 64, 255, 300):
        assert np.array_equal(act_padded(loaded.policy, obs[:n]), alone[:n]), n
    shuffled = np.random.default_rng(1).permutation(len(obs))
    assert np.array_equal(act_padded(loaded.policy, obs[shuffled]), alone[shuffled])


def _close(new: dict, old: dict, tol: float) -> None:
    assert (new["steps"], new["reached"]) == (old["steps"], old["reached"])
    assert np.abs(np.subtract(new["joint_goals_rad"], old["joint_goals_rad"])).max() <= tol
    assert np.abs(np.subtract(new["tip_base_m"], old["tip_base_m"])).max() <= tol
    assert abs(new["final_error_m"] - old["final_error_m"]) <= tol


@pytest.mark.parametrize("sim", SIMS)
def test_a_batch_gives_each_target_its_own_episode(loaded, sim):
    targets = targets_cam(loaded, 70, seed=0)  # more than MAX_ENVS: later targets start as slots free
    results = predict(loaded, targets, sim=sim)
    steps = [r["steps"] for r in results]
    assert len(set(steps)) > 1 and max(steps) == loaded.spec.max_steps  # mixed lengths, some truncated
    assert not all(r["reached"] for r in results) and any(r["reached"] for r in results)
    assert all(r["sim"] == sim for r in results)

    padded = [one_target_episode(loaded, p, lambda o: act_padded(loaded.policy, o), sim=sim) for p in targets]
    if sim == "physics":
        assert [answer(r) for r in results] == padded  # bit for bit
    else:
        for new, old in zip(results, padded, strict=True):
            _close(new, old, ARRAYS_TOL)

    # Against the former batch-1 forward passes: within float32 rounding, the same steps and verdict.
    former = [one_target_episode(loaded, p, loaded.policy.act, sim=sim) for p in targets]
    for new, old in zip(results, former, strict=True):
        _close(new, old, JOINTS_TOL_RAD)


def test_the_kinematic_answer_is_the_physics_one_but_for_the_servo(loaded):
    """The default answer (the arm at its joint goals) against the simulator the model was trained
    in: the same verdict and steps for nearly every target; where the steps agree, the tips differ
    by what the servo leaves (it settles within 0.05 mm of its goal) and the policy's answer to it
    (measured: 200 of 200 alike, tips at most 0.059 mm apart)."""
    targets = targets_cam(loaded, 200, seed=11)
    arrays, servo = predict(loaded, targets), predict(loaded, targets, sim="physics")
    same = [(a, p) for a, p in zip(arrays, servo, strict=True) if a["steps"] == p["steps"]]
    assert len(same) >= 0.95 * len(targets)
    alike = sum(a["reached"] == p["reached"] for a, p in zip(arrays, servo, strict=True))
    assert alike >= 0.97 * len(targets)
    for a, p in same:
        assert np.abs(np.subtract(a["tip_base_m"], p["tip_base_m"])).max() < 2e-4


@pytest.mark.parametrize("sim", SIMS)
def test_the_same_request_gets_the_same_answer_in_any_company(loaded, sim):
    targets = targets_cam(loaded, 40, seed=1)
    alone = [predict(loaded, [p], sim=sim)[0] for p in targets[:5]]
    in_batch = predict(loaded, targets, sim=sim)[:5]
    others = np.concatenate([targets[:5], targets_cam(loaded, 19, seed=2)])
    in_other_batch = predict(loaded, others, sim=sim)[:5]
    reversed_batch = predict(loaded, targets[:5][::-1], sim=sim)[::-1]
    assert alone == in_batch == in_other_batch == reversed_batch
    assert predict(loaded, targets, sim=sim) == predict(loaded, targets, sim=sim)


@pytest.mark.parametrize("sim", SIMS)
def test_concurrent_requests_are_coalesced_and_each_client_gets_its_own_answer(loaded, sim):
    moved = loaded.camera.moved(np.array([2.0, -1.0, 0.5]), np.array([0.01, 0.0, -0.02]))
    requests: list[tuple[np.ndarray, CameraPose | None]] = []
    for i in range(24):
        n = 1 if i % 4 else 3  # mostly one target, some small batches
        camera = moved if i % 5 == 0 else None
        requests.append((targets_cam(loaded, n, seed=100 + i, camera=camera), camera))
    expected = [
        [answer(r) | {"target_cam_m": p.tolist()} for r, p in zip(predict(loaded, t, c, sim), t, strict=True)]
        for t, c in requests
    ]

    batcher = loaded.batcher
    before = (batcher.counts.requests, batcher.counts.rounds)
    batcher.max_wait_s = 0.2  # a round waits for the others: coalescing is certain, not likely
    got: list[list[dict] | None] = [None] * len(requests)
    start = threading.Barrier(len(requests))

    def client(i: int) -> None:
        start.wait()
        got[i] = [answer(r) | {"target_cam_m": r["target_cam_m"]} for r in predict(loaded, *requests[i], sim)]

    try:
        threads = [threading.Thread(target=client, args=(i,)) for i in range(len(requests))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
    finally:
        batcher.max_wait_s = 0.0
    assert got == expected
    requests_run = batcher.counts.requests - before[0]
    rounds_run = batcher.counts.rounds - before[1]
    assert requests_run == len(requests) and rounds_run <= 3, (requests_run, rounds_run)


@pytest.mark.parametrize("sim", SIMS)
def test_requests_beyond_a_round_wait_for_the_next_one(loaded, sim):
    """Pending requests over MAX_ROUND_TARGETS targets are carried to the next round; an empty
    request answers at once and troubles no round."""
    big, rest = targets_cam(loaded, 200, seed=5), targets_cam(loaded, 100, seed=6)
    expected = [predict(loaded, big, sim=sim), predict(loaded, rest, sim=sim)]
    batcher = loaded.batcher
    rounds = batcher.counts.rounds
    batcher.max_wait_s = 0.2
    got: list[list[dict] | None] = [None, None]
    start = threading.Barrier(3)

    def client(i: int, targets: np.ndarray) -> None:
        start.wait()
        got[i] = predict(loaded, targets, sim=sim)

    try:
        threads = [threading.Thread(target=client, args=(i, t)) for i, t in enumerate((big, rest))]
        for t in threads:
            t.start()
        start.wait()
        assert predict(loaded, np.zeros((0, 3))) == []
        for t in threads:
            t.join(timeout=120)
    finally:
        batcher.max_wait_s = 0.0
    assert got == expected
    assert batcher.counts.rounds - rounds == 2  # 200 + 100 > 256: one round each


@pytest.mark.parametrize("sim", SIMS)
def test_a_round_that_fails_fails_its_requests_and_the_batcher_serves_on(loaded, monkeypatch, sim):
    target = targets_cam(loaded, 1, seed=3)
    good = predict(loaded, target, sim=sim)

    def broken(*args, **kwargs):
        raise RuntimeError("policy exploded")

    monkeypatch.setattr(episodes, "act_padded", broken)
    monkeypatch.setattr(kinematic_episodes, "act_padded", broken)
    with pytest.raises(RuntimeError, match="policy exploded"):
        predict(loaded, target, sim=sim)
    monkeypatch.undo()
    assert predict(loaded, target, sim=sim) == good


def test_an_idle_batcher_thread_ends_and_the_next_request_starts_one(loaded):
    batcher = loaded_model.Batcher(loaded, idle_s=0.05)
    target = targets_cam(loaded, 1, seed=4)
    base = np.array([loaded.camera.to_base(p) for p in target])
    first = batcher.submit(base, loaded.camera).result()
    thread = batcher._thread
    assert thread is not None
    thread.join(timeout=10)
    assert not thread.is_alive() and batcher._thread is None
    again = batcher.submit(base, loaded.camera).result()
    assert np.array_equal(first[0]["joints_rad"], again[0]["joints_rad"])
    assert batcher.counts.rounds == 2 and batcher.counts.requests == 2


def test_a_request_given_up_on_is_dropped_and_the_batcher_serves_on(loaded):
    """An async route's cancelled await cancels its request's Future: the round drops it (was: its
    answer raised in the batcher thread, which died, and every later request for the model waited
    for ever)."""
    batcher = loaded_model.Batcher(loaded)
    base = np.array([loaded.camera.to_base(p) for p in targets_cam(loaded, 200, seed=8)])
    busy = batcher.submit(base, loaded.camera, sim="physics")  # a round long enough to queue behind
    while batcher.counts.rounds == 0:
        threading.Event().wait(0.001)
    given_up = batcher.submit(base[:1], loaded.camera)
    assert given_up.cancel()
    after = batcher.submit(base[1:2], loaded.camera)
    assert len(busy.result(timeout=120)) == 200
    (info,) = after.result(timeout=120)
    assert np.array_equal(info["target_base_m"], base[1])
    assert batcher.counts.requests == 2  # the busy round's and the one after; not the dropped one
