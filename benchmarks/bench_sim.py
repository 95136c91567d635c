"""Speed of the raw UR10 simulation: mj_step, IK, and move_to for large and small tip moves.

Run: python benchmarks/bench_sim.py. Prints the median over REPEATS runs of each measurement.
"""

import statistics
import time

import mujoco
import numpy as np

from services.robot.kinematics import fk, ik
from services.robot.sim import ArmSim
from services.robot.workspace import home_joints_rad, target_box_base_m

REPEATS = 5
DIMENSION = 3


def median_us(run, calls):
    """Median over REPEATS of the time per call of `run(calls)`, microseconds."""
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        run(calls)
        times.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(times)


def bench_mj_step(sim):
    sim.reset(home_joints_rad(DIMENSION))
    sim.data.ctrl[:] += 0.01
    return median_us(lambda n: mujoco.mj_step(sim.model, sim.data, nstep=n), 20_000)


def bench_ik(rng):
    lo, hi = target_box_base_m(DIMENSION)
    goals = rng.uniform(lo, hi, size=(1000, 3))
    q_near = home_joints_rad(DIMENSION)

    def run(calls):
        for i in range(calls):
            ik(goals[i % len(goals)], q_near)

    return median_us(run, 5_000)


def bench_move_to(sim, rng, move_m, moves=300):
    """Random tip moves of `move_m` inside the box, as an env step does them."""
    lo, hi = target_box_base_m(DIMENSION)
    q_goals = []
    q = home_joints_rad(DIMENSION)
    p = fk(q)[0]
    for _ in range(moves):
        direction = rng.normal(size=3)
        p = np.clip(p + move_m * direction / np.linalg.norm(direction), lo, hi)
        q = ik(p, q)
        q_goals.append(q)
    steps, errors_m = [], []

    def run(calls):
        sim.reset(home_joints_rad(DIMENSION))
        for q_goal in q_goals[:calls]:
            steps.append(sim.move_to(q_goal))

    us = median_us(run, moves)
    sim.reset(home_joints_rad(DIMENSION))
    peak_speed = np.zeros(6)
    for q_goal in q_goals:
        sim.move_to(q_goal)
        errors_m.append(np.linalg.norm(sim.tip_base_m() - fk(q_goal)[0]))
    # Peak joint speeds, sampled every step (move_to only sees every few).
    sim.reset(home_joints_rad(DIMENSION))
    for q_goal in q_goals[:50]:
        sim.data.ctrl[:] = q_goal
        for _ in range(150):
            mujoco.mj_step(sim.model, sim.data)
            peak_speed = np.maximum(peak_speed, np.abs(sim.data.qvel))
    return us, statistics.mean(steps), max(errors_m), peak_speed


def main():
    rng = np.random.default_rng(0)
    sim = ArmSim()
    print(
        f"mj_step            {bench_mj_step(sim):7.2f} us/step "
        f"(timestep {sim.model.opt.timestep * 1e3:.0f} ms)"
    )
    print(f"ik                 {bench_ik(rng):7.2f} us/call")
    for move_m in (0.17, 0.03, 0.003):
        us, steps, error_m, peak = bench_move_to(sim, rng, move_m)
        print(
            f"move_to {move_m * 1e3:5.0f} mm   {us:7.1f} us/move, {steps:5.1f} substeps, "
            f"max tip error {error_m * 1e3:.4f} mm, peak joint speed "
            f"{np.array2string(peak, precision=2)} rad/s"
        )


if __name__ == "__main__":
    main()
