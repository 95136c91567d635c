"""``handeye``: train and evaluate from the command line.

    handeye train --spec job.json --out runs/3d      # same JSON as POST /jobs
    handeye train --dimension 1 --max-episodes 3000 --out runs/1d
    handeye evaluate --model runs/3d --episodes 1000 --seed 7
    handeye serve --host 0.0.0.0 --port 8000                 # the HTTP API
    handeye worker                                           # one training worker
    handeye db upgrade                                       # apply the database migrations
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError


def _spec_from_args(args: argparse.Namespace):
    from services.spec import JobSpec

    raw: dict[str, Any] = json.loads(Path(args.spec).read_text()) if args.spec else {}
    for flag, key in (("dimension", "dimension"), ("seed", "seed"), ("sim", "sim"),
                      ("tolerance_m", "tolerance_m"), ("algorithm", "algorithm")):  # fmt: skip
        if getattr(args, flag) is not None:
            raw[key] = getattr(args, flag)
    for flag in ("reward", "action"):
        if getattr(args, flag) is not None:
            raw.setdefault("shaping", {})[flag] = getattr(args, flag)
    for flag in ("max_episodes", "max_seconds", "stop_at_success"):
        if getattr(args, flag) is not None:
            raw.setdefault("budget", {})[flag] = getattr(args, flag)
    return JobSpec.model_validate(raw)


def cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.plots import plot_learning_curve
    from services.training import train

    spec = _spec_from_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # The bar fills with the wall-time budget; training usually stops earlier, at the success goal.
    bar = tqdm(total=round(spec.budget.max_seconds), unit="s", dynamic_ncols=True,
               disable=args.quiet, bar_format="{l_bar}{bar}| {n:.0f}/{total}s budget {postfix}")  # fmt: skip

    def progress(p: dict[str, Any]) -> None:
        bar.n = min(p["elapsed_s"], bar.total)
        bar.set_postfix(
            episodes=p["episodes"], steps=p["env_steps"], success=f"{p['rolling_success']:.3f}",
            ret=f"{p['mean_return']:.2f}",
        )  # fmt: skip

    result = train(spec, progress=progress)
    bar.close()
    result.policy.save(out / "policy.pt")
    (out / "spec.json").write_text(spec.model_dump_json(indent=2))
    (out / "metrics.json").write_text(json.dumps(result.metrics, indent=2))
    (out / "curve.json").write_text(json.dumps(result.curve))
    plot_learning_curve(result.curve, out / "curve.png", _title(spec))
    print(json.dumps({k: result.metrics[k] for k in _HEADLINE}))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from services.agents import load_policy
    from services.evaluation import evaluate
    from services.spec import JobSpec

    path = Path(args.model)
    policy = load_policy(path / "policy.pt" if path.is_dir() else path)
    spec = JobSpec.model_validate(policy.spec)
    print(json.dumps(evaluate(policy, spec, args.episodes, args.seed)))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from services.settings import configure_logging, get_settings

    configure_logging(get_settings())
    uvicorn.run("api.main:create_app", factory=True, host=args.host, port=args.port, log_config=None)
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from worker.__main__ import main as worker_main

    return worker_main(["--burst"] if args.burst else [])


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    from services.registry.db import make_engine, redacted
    from services.registry.migrate import current_revision, upgrade
    from services.settings import get_settings

    settings = get_settings()
    engine = make_engine(settings.database_url, settings.sqlite_busy_timeout_s)
    upgrade(engine, args.revision)
    print(f"{redacted(settings.database_url)} at revision {current_revision(engine)}")
    return 0


_HEADLINE = ("success_rate", "median_error_mm", "p95_error_mm", "train_seconds", "episodes",
             "env_steps", "mean_return", "return_variance", "stopped_by")  # fmt: skip


def _title(spec) -> str:
    s = spec.shaping
    return f"{spec.dimension}-D, {spec.algorithm}, reward {s.reward}, action {s.action}, seed {spec.seed}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="handeye", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a policy for one job spec")
    t.add_argument("--spec", help="job spec JSON (the body of POST /jobs)")
    t.add_argument("--out", required=True, help="directory for policy.pt, metrics.json, curve.png")
    t.add_argument("--dimension", type=int)
    t.add_argument("--algorithm")
    t.add_argument("--seed", type=int)
    t.add_argument("--sim", choices=["physics", "kinematic"])
    t.add_argument("--reward", choices=["static", "adaptive", "dass"])
    t.add_argument("--action", choices=["static", "adaptive", "dass"])
    t.add_argument("--tolerance-m", dest="tolerance_m", type=float)
    t.add_argument("--max-episodes", type=int)
    t.add_argument("--max-seconds", type=float)
    t.add_argument("--stop-at-success", type=float)
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="evaluate a trained policy on held-out targets")
    e.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    e.add_argument("--episodes", type=int, default=1000)
    e.add_argument("--seed", type=int, default=1_000_003)
    e.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("serve", help="run the HTTP API (settings from HANDEYE_* variables)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.set_defaults(func=cmd_serve)

    w = sub.add_parser("worker", help="run one training worker on the Redis queue")
    w.add_argument("--burst", action="store_true", help="exit once the queue is empty")
    w.set_defaults(func=cmd_worker)

    db = sub.add_parser("db", help="database maintenance")
    db_sub = db.add_subparsers(dest="db_command", required=True)
    up = db_sub.add_parser("upgrade", help="apply the Alembic migrations")
    up.add_argument("revision", nargs="?", default="head")
    up.set_defaults(func=cmd_db_upgrade)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValidationError as exc:
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            print(f"handeye: invalid spec: {loc}: {err['msg']}", file=sys.stderr)
        return 2
    except (OSError, json.JSONDecodeError) as exc:
        print(f"handeye: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
