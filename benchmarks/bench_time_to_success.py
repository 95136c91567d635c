"""Time to success, side by side: 3-D DASS, each algorithm's training wall time and env steps until
held-out success at 5 mm first reaches 0.95 and 0.99.

    python benchmarks/bench_time_to_success.py --ours-seeds 0 1 2 --peer-seeds 0 --cap-seconds 600
    python benchmarks/bench_time_to_success.py --peers sb3-ppo --peer-seeds 0 1 2   # the close peer
    python benchmarks/bench_time_to_success.py --fast ...   # also ours with PPOConfig.fast()

Every run is the default job spec (3-D, DASS reward and action, physics, 5 mm) with the algorithm
and seed changed. Every ``--check-every`` training episodes (at the first report after it) the live
policy runs deterministically on ``--check-episodes`` held-out targets; the clock is paused during
that check, so the times are training time only. A run stops at 0.99 or at the cap; one that never
gets there is reported as "> cap", and a ratio against it is then a lower bound. When a run reaches
0.99, a confirmation on 1,000 other held-out targets is reported beside it (the checks reuse one
target set, so their first pass is an optimistic estimate).

All runs are in this one invocation, ``--workers`` at a time (spawned processes, one torch thread
each), interleaved by seed so that machine load falls on every algorithm alike. The peers use SB3's
own default hyper-parameters (``--peer-config sb3``, the strongest off-the-shelf setting) or
Table 1's (``--peer-config table1``).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import statistics
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from typing import Any

THRESHOLDS = (0.95, 0.99)
PEERS = ("sac", "ddpg", "sb3-ppo")
OURS = ("ppo", "ppo-fast")  # ppo-fast: our PPO with PPOConfig.fast(), the reach-only recipe


def run(algorithm: str, seed: int, args: dict[str, Any]) -> dict[str, Any]:
    """One training run with periodic held-out checks; returns when each threshold was reached."""
    import torch

    from services.learning.baselines import DDPGConfig, SACConfig, SB3PPOConfig
    from services.learning.evaluation import evaluate
    from services.learning.training import learn
    from services.spec import JobSpec

    torch.set_num_threads(1)
    from services.learning.ppo import PPOConfig

    raw: dict[str, Any] = {
        "algorithm": "ppo" if algorithm in OURS else algorithm,
        "dimension": 3,
        "seed": seed,
    }
    if algorithm == "ppo-fast":
        raw["ppo"] = asdict(PPOConfig.fast())
    elif algorithm == "ppo" and args["ours_ppo"]:
        raw["ppo"] = args["ours_ppo"]
    if args["peer_config"] == "sb3":
        raw["sb3"] = {
            name: asdict(cls.sb3_defaults())
            for name, cls in (("sac", SACConfig), ("ddpg", DDPGConfig), ("ppo", SB3PPOConfig))
        }
    spec = JobSpec.model_validate(raw)
    state = {
        "train_s": 0.0,
        "env_steps": 0,
        "episodes": 0,
        "next_check": args["check_every"],
        "checks": [],
        "reached": {},
    }
    resumed = time.perf_counter()

    def on_rollout(rollout, live) -> bool:
        nonlocal resumed
        state["train_s"] += time.perf_counter() - resumed
        state["env_steps"] += rollout.env_steps
        state["episodes"] += len(rollout.episodes)
        if state["episodes"] >= state["next_check"]:
            state["next_check"] = state["episodes"] + args["check_every"]
            success = evaluate(live, spec, args["check_episodes"], spec.eval_seed)["success_rate"]
            state["checks"].append((state["train_s"], state["env_steps"], success))
            for threshold in THRESHOLDS:
                if success >= threshold and threshold not in state["reached"]:
                    state["reached"][threshold] = {
                        "seconds": state["train_s"],
                        "env_steps": state["env_steps"],
                        "episodes": state["episodes"],
                    }
            if max(THRESHOLDS) in state["reached"]:
                state["confirm"] = evaluate(live, spec, 1000, spec.eval_seed + 1)
                return False
        resumed = time.perf_counter()
        return state["train_s"] < args["cap_seconds"]

    learn(spec, on_rollout)
    return {
        "algorithm": algorithm,
        "seed": seed,
        "reached": state["reached"],
        "confirm": state.get("confirm"),
        "checks": state["checks"],
        "train_s": state["train_s"],
        "env_steps": state["env_steps"],
    }


def _median_time(runs: list[dict[str, Any]], threshold: float, key: str, cap: float) -> tuple[float, bool]:
    """Median over seeds, a run that never reached counting as the cap; flagged True when it is
    only a lower bound (so many runs missed that the median falls on one of them)."""
    values = [r["reached"][threshold][key] if threshold in r["reached"] else None for r in runs]
    filled = [
        v if v is not None else (cap if key == "seconds" else r["env_steps"])
        for v, r in zip(values, runs, strict=True)
    ]
    med = statistics.median(filled)
    censored = sum(v is None for v in values) > (len(values) - 1) // 2
    return med, censored


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ours-seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--peer-seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--peers", nargs="+", default=list(PEERS), choices=PEERS)
    parser.add_argument(
        "--off-policy-seeds",
        nargs="+",
        type=int,
        help="seeds of SAC and DDPG, if not --peer-seeds (they run to the cap)",
    )
    parser.add_argument("--cap-seconds", type=float, default=600.0, help="training time cap a run")
    parser.add_argument("--check-every", type=int, default=500, help="episodes between checks")
    parser.add_argument("--check-episodes", type=int, default=300, help="held-out targets a check")
    parser.add_argument("--peer-config", choices=["sb3", "table1"], default="sb3")
    parser.add_argument("--ours-ppo", type=json.loads, default={}, help="overrides of our PPOConfig, as JSON")
    parser.add_argument("--fast", action="store_true", help="also run ours with PPOConfig.fast()")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", help="also write every run (with its checks) to this file")
    args = parser.parse_args()
    settings = {
        k: getattr(args, k)
        for k in ("cap_seconds", "check_every", "check_episodes", "peer_config", "ours_ppo")
    }

    ours = ["ppo", "ppo-fast"] if args.fast else ["ppo"]
    jobs = [(a, s) for s in args.ours_seeds for a in ours]
    for a in args.peers:
        seeds = args.off_policy_seeds if a in ("sac", "ddpg") and args.off_policy_seeds else args.peer_seeds
        jobs += [(a, s) for s in seeds]
    jobs.sort(key=lambda job: job[1])  # interleaved by seed
    print(
        f"machine: nproc {os.cpu_count()}, processor {platform.processor() or platform.machine()!r}, "
        f"python {platform.python_version()}; load average at start {os.getloadavg()}"
    )
    print(f"settings: {settings}, workers {args.workers}", flush=True)
    t0 = time.perf_counter()
    context = multiprocessing.get_context("spawn")
    results = []
    with ProcessPoolExecutor(min(args.workers, 2), mp_context=context) as pool:
        futures = [pool.submit(run, a, s, settings) for a, s in jobs]
        for future in as_completed(futures):
            r = future.result()
            results.append(r)
            print(
                f"done {r['algorithm']} seed {r['seed']}: "
                + ", ".join(
                    f"{t}: {r['reached'][t]['seconds']:.1f} s" if t in r["reached"] else f"{t}: > cap"
                    for t in THRESHOLDS
                ),
                flush=True,
            )
    print(
        f"wall time of the benchmark {time.perf_counter() - t0:.0f} s; load average at end "
        f"{os.getloadavg()}\n"
    )

    cap = args.cap_seconds
    print(
        "| algorithm | seed | s to 0.95 | steps to 0.95 | s to 0.99 | steps to 0.99 | "
        "confirm success (1000) | confirm median mm |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in sorted(results, key=lambda r: (r["algorithm"] not in OURS, r["algorithm"], r["seed"])):
        cells = []
        for t in THRESHOLDS:
            hit = r["reached"].get(t)
            cells += (
                [f"{hit['seconds']:.1f}", str(hit["env_steps"])]
                if hit
                else [f"> {cap:.0f}", f"> {r['env_steps']}"]
            )
        c = r["confirm"]
        cells += [f"{c['success_rate']:.3f}", f"{c['median_error_mm']:.2f}"] if c else ["-", "-"]
        print(f"| {r['algorithm']} | {r['seed']} | " + " | ".join(cells) + " |")

    print("\n| algorithm | seeds | median s to 0.95 | median s to 0.99 | median steps to 0.99 |")
    print("|---|---|---|---|---|")
    medians: dict[str, dict[float, tuple[float, bool]]] = {}
    for a in [*ours, *args.peers]:
        runs = [r for r in results if r["algorithm"] == a]
        medians[a] = {t: _median_time(runs, t, "seconds", cap) for t in THRESHOLDS}
        steps, steps_censored = _median_time(runs, 0.99, "env_steps", cap)
        fmt = lambda m: f"> {m[0]:.1f}" if m[1] else f"{m[0]:.1f}"  # noqa: E731
        print(
            f"| {a} | {len(runs)} | {fmt(medians[a][0.95])} | {fmt(medians[a][0.99])} | "
            f"{'> ' if steps_censored else ''}{steps:.0f} |"
        )

    print()
    for name in ours:
        for t in THRESHOLDS:
            mine, mine_censored = medians[name][t]
            best = min(args.peers, key=lambda a: medians[a][t][0])
            peer, peer_censored = medians[best][t]
            if mine_censored:
                print(f"{name} {t}: did not reach it within the cap; no ratio")
                continue
            bound = " (lower bound: the best peer never got there within the cap)" if peer_censored else ""
            print(
                f"{name} {t}: best peer {best}; {name} / best peer = {mine:.1f} / {peer:.1f} s = "
                f"{'< ' if peer_censored else ''}{mine / peer:.3f}; speed-up = "
                f"{'> ' if peer_censored else ''}{peer / mine:.1f}x{bound}"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"settings": settings, "runs": results}, f, indent=1)


if __name__ == "__main__":
    main()
