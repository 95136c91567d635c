"""A model's kinematic episodes for many targets at once, as arrays: ``/predict``'s default path,
and the stop rule's screen while a job trains (services/learning/training.py).

The episode is ``HandEyeEnv``'s with ``sim="kinematic"``, step for step (the same observation,
noise draws, action function, inverse kinematics and termination; tests hold the two together),
but every target's arm is a row of one array: a step is one padded policy call, one numpy inverse
kinematics and one forward kinematics for all of them, where the environment runs a Python IK and
a MuJoCo update per target. The arm is where its joint goals put it, as on a position-controlled
UR10; the physics servo episode (``sim=physics``) settles within 0.05 mm of the same joints.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium.utils import seeding

from services.learning.episodes import EvaluatedEpisode, StepCounts, finished
from services.learning.policy import Actor, act_padded
from services.robot import kinematics
from services.spec import JobSpec
from services.task.camera import CameraPose, seen_point_noise
from services.task.env import clip_action, home_joints_rad, observation_batch
from services.task.shaping import ActionFunction


def run_kinematic(
    policy: Actor,
    spec: JobSpec,
    action_fn: ActionFunction,
    targets_base_m: np.ndarray,
    cameras: Sequence[CameraPose],
    seeds: Sequence[int],
    counts: StepCounts | None = None,
) -> list[EvaluatedEpisode]:
    """One deterministic kinematic episode per target (base frame, with its true camera) from the
    home pose, episode ``i`` seeded with ``seeds[i]`` as ``HandEyeEnv.reset(seed=...)`` seeds its
    generator (the seeding rule of services/learning/episodes.py). Returns each episode's record;
    ``counts`` adds the policy calls and env steps."""
    n = len(targets_base_m)
    targets_base_m = np.asarray(targets_base_m, float).reshape(n, 3)
    R_cam_base = np.stack([c.R_base_cam.T for c in cameras])  # (N, 3, 3): base -> camera
    arm = spec.arm()
    q_rad = np.tile(home_joints_rad(spec), (n, 1))
    tip_base_m = kinematics.fk_batch(q_rad, arm=arm)
    prev_action = np.zeros((n, len(action_fn.free_axes)), np.float32)
    steps = np.zeros(n, int)
    ttd_m = np.empty(n)  # every episode takes at least one step, which sets it
    noise_m = spec.camera.noise_mm / 1000.0
    along_m = spec.camera.along_noise_mm / 1000.0
    position_m = np.stack([c.position_m for c in cameras])
    static = spec.shaping.action == "static"
    if len(seeds) != n:
        raise ValueError(f"{len(seeds)} seeds for {n} targets: give one seed per episode")
    # Each episode's own generator, seeded as HandEyeEnv.reset(seed=seed) seeds its np_random.
    noisy = noise_m > 0 or along_m > 0
    rngs = [seeding.np_random(int(s))[0] for s in seeds] if noisy or static else []
    running = np.arange(n)
    while len(running):
        e_cam_m = np.einsum("nij,nj->ni", R_cam_base[running], targets_base_m[running] - tip_base_m[running])
        if noisy:  # the seen target's noise minus the seen tip's, as HandEyeEnv._observe
            draws = np.stack([rngs[i].normal(0.0, 1.0, (2, 3)) for i in running])
            seen_cam_m = np.einsum(
                "nij,nkj->nki",
                R_cam_base[running],
                np.stack([targets_base_m[running], tip_base_m[running]], axis=1) - position_m[running, None],
            )
            seen_noise = seen_point_noise(draws, seen_cam_m, noise_m, along_m)
            e_cam_m += seen_noise[:, 0] - seen_noise[:, 1]
        obs, ttd_seen_m = observation_batch(e_cam_m, prev_action[running], action_fn)
        action = clip_action(act_padded(policy, obs))
        if counts is not None:
            counts.policy_calls += 1
            counts.env_steps += len(running)
        noise = np.stack([action_fn.exploration_noise(rngs[i]) for i in running]) if static else None
        p_goal_m = action_fn.goal_batch(action, tip_base_m[running], ttd_seen_m, noise)
        # An unreachable goal leaves the arm where it is, as in the environment.
        q_rad[running] = kinematics.ik_batch(p_goal_m, q_rad[running], arm=arm)[0]
        tip_base_m[running] = kinematics.fk_batch(q_rad[running], arm=arm)
        ttd_m[running] = np.linalg.norm(targets_base_m[running] - tip_base_m[running], axis=1)
        prev_action[running] = action
        steps[running] += 1
        done = (ttd_m[running] <= spec.tolerance_m) | (steps[running] >= spec.max_steps)
        running = running[~done]
    return [
        finished(
            {
                "ttd_m": ttd_m[i],
                "success": ttd_m[i] <= spec.tolerance_m,
                "joints_rad": q_rad[i],
                "tip_base_m": tip_base_m[i],
                "target_base_m": targets_base_m[i],
                "steps": steps[i],
                "unsettled_moves": 0,  # no servo: the arm is at its goal
            },
            ep_return=float("nan"),  # the arrays compute no reward
            start={},
            trace=None,
        )
        for i in range(n)
    ]
