"""``handeye``: train, evaluate, calibrate and run the service from the command line.

    handeye train --spec job.json --out runs/3d      # same JSON as POST /jobs
    handeye train --dimension 1 --max-episodes 3000 --out runs/1d
    handeye evaluate --model runs/3d --episodes 1000 --seed 7
    handeye experiment --quick --out runs/grid               # the paper's comparison, small budget
    handeye calibrate --model runs/3d --noise-mm 0.5         # explicit T_base_cam from a policy
    handeye compare-calibration --model runs/3d --out runs/cal   # ours beside OpenCV's solvers
    handeye drive --api http://127.0.0.1:8000 --model ID --targets 50 --camera-offset-deg 20 \
        --camera-offset-m 0.1 --noise-mm 0.5 --seed 0        # a hidden-camera cell over HTTP
    handeye serve --host 0.0.0.0 --port 8000                 # the HTTP API
    handeye worker                                           # one training worker
    handeye db upgrade                                       # apply the database migrations
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, get_args

from pydantic import ValidationError


def _spec_from_args(args: argparse.Namespace):
    from services.spec import JobSpec

    raw: dict[str, Any] = json.loads(Path(args.spec).read_text()) if args.spec else {}
    for flag, key in (
        ("dimension", "dimension"),
        ("seed", "seed"),
        ("sim", "sim"),
        ("tolerance_m", "tolerance_m"),
        ("algorithm", "algorithm"),
    ):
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

    from services.learning.training import train
    from services.outputs.plots import curve_title, plot_learning_curve

    spec = _spec_from_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # The bar fills with the wall-time budget; training usually stops earlier, at the success goal.
    bar = tqdm(
        total=round(spec.budget.max_seconds),
        unit="s",
        dynamic_ncols=True,
        disable=args.quiet,
        bar_format="{l_bar}{bar}| {n:.0f}/{total}s budget{postfix}",
    )

    def progress(p: dict[str, Any]) -> None:
        bar.n = min(p["elapsed_s"], bar.total)
        bar.set_postfix(
            {
                "episodes": p["episodes"],
                "steps": p["env_steps"],
                "success": f"{p['rolling_success']:.3f}",
                "return": f"{p['mean_return']:.2f}",
            }
        )

    init = _load_model(args.warm_start)[0] if args.warm_start else None
    result = train(spec, progress=progress, init=init)
    bar.close()
    result.policy.save(out / "policy.pt")
    (out / "spec.json").write_text(spec.model_dump_json(indent=2))
    (out / "metrics.json").write_text(json.dumps(result.metrics, indent=2))
    (out / "curve.json").write_text(json.dumps(result.curve))
    plot_learning_curve(result.curve, out / "curve.png", curve_title(spec))
    print(json.dumps({k: result.metrics[k] for k in _HEADLINE}))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from services.learning.evaluation import evaluate, evaluate_placements
    from services.spec import CameraRange

    policy, spec = _load_model(args.model)
    if args.placements:
        span = CameraRange(rotation_deg=args.range_deg, position_m=args.range_m)
        report = evaluate_placements(policy, spec, span, args.placements, args.targets, args.seed)
    else:
        report = evaluate(policy, spec, args.episodes, args.seed)
    print(json.dumps(report))
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from services.learning.experiment import QUICK, Grid, run_grid

    grid = QUICK if args.quick else Grid()
    overrides = {
        name: getattr(args, name)
        for name in ("max_episodes", "max_seconds", "sim", "eval_episodes")
        if getattr(args, name) is not None
    }
    for name in ("algorithms", "shapings", "dimensions", "seeds"):
        if getattr(args, name) is not None:
            overrides[name] = tuple(getattr(args, name))
    if args.spec:
        overrides["base_spec"] = json.loads(Path(args.spec).read_text())
    rows = run_grid(replace(grid, **overrides), Path(args.out), args.workers, not args.quiet)
    print(f"{len(rows)} runs in {Path(args.out) / 'results.jsonl'}; tables.md and figures/ beside it")
    return 0


def _load_model(model: str):
    from services.learning.policy import load_policy
    from services.spec import JobSpec

    path = Path(model)
    policy = load_policy(path / "policy.pt" if path.is_dir() else path)
    return policy, JobSpec.model_validate(policy.spec)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from services.calibration.fit import DegeneratePoints
    from services.calibration.from_policy import calibrate

    policy, spec = _load_model(args.model)
    try:
        report = calibrate(policy, spec, args.targets, args.seed, args.noise_mm, args.touches)
    except DegeneratePoints as exc:
        print(f"handeye: cannot calibrate from this model: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report))
    return 0


def cmd_compare_calibration(args: argparse.Namespace) -> int:
    from services.calibration.classical import compare, markdown_table, plot

    policy, spec = _load_model(args.model)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = compare(
        policy, spec, tuple(args.noise_mm), args.seeds, args.targets, args.touches, args.plate_radius_m
    )
    (out / "calibration_rows.json").write_text(json.dumps(rows, indent=1))
    command = (
        f"handeye compare-calibration --model {args.model} --out {args.out} --noise-mm "
        f"{' '.join(f'{n:g}' for n in args.noise_mm)} --seeds {args.seeds} "
        f"--targets {args.targets} --touches {args.touches} "
        f"--plate-radius-m {args.plate_radius_m:g}"
    )
    table = markdown_table(rows)
    (out / "calibration.md").write_text(f"Made by `{command}`.\n\n{table}")
    plot(
        rows,
        out / "calibration.png",
        f"Eye-to-hand calibration, simulated UR10: {args.targets} pairs or "
        f"poses a run, plate rotation noise = noise / {args.plate_radius_m:g} m, "
        f"medians of {args.seeds} seeds",
    )
    print(table + f"\n{out / 'calibration.md'}, calibration.png and calibration_rows.json written")
    return 0


def cmd_drive(args: argparse.Namespace) -> int:
    from services.cell.client import ServiceError
    from services.cell.drive import drive
    from services.cell.simulated import CellError

    try:
        # The key is read here, not as the option's default, so --help never prints it.
        api_key = args.api_key or os.environ.get("HANDEYE_API_KEY") or None
        report = drive(
            args.api,
            args.model,
            args.targets,
            args.camera_offset_deg,
            args.camera_offset_m,
            args.noise_mm,
            args.seed,
            args.touches,
            args.samples,
            api_key,
            args.dry_run,
            progress=not args.quiet,
        )
    except (ServiceError, CellError, ValueError) as exc:
        print(f"handeye drive: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report))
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


_HEADLINE = (
    "success_rate",
    "median_error_mm",
    "p95_error_mm",
    "train_seconds",
    "episodes",
    "env_steps",
    "mean_return",
    "return_variance",
    "stopped_by",
)


def build_parser() -> argparse.ArgumentParser:
    from services.spec import ALGORITHMS, JobSpec, ShapingKind

    # The choices and defaults the spec defines, so the CLI cannot drift from POST /jobs.
    shaping_kinds = get_args(ShapingKind)
    sims = get_args(JobSpec.model_fields["sim"].annotation)
    eval_seed = JobSpec.model_fields["eval_seed"].default

    parser = argparse.ArgumentParser(prog="handeye", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a policy for one job spec")
    t.add_argument("--spec", help="job spec JSON (the body of POST /jobs)")
    t.add_argument("--out", required=True, help="directory for policy.pt, metrics.json, curve.png")
    t.add_argument("--dimension", type=int)
    t.add_argument("--algorithm")
    t.add_argument("--seed", type=int)
    t.add_argument("--sim", choices=sims)
    t.add_argument("--reward", choices=shaping_kinds)
    t.add_argument("--action", choices=shaping_kinds)
    t.add_argument("--tolerance-m", dest="tolerance_m", type=float)
    t.add_argument("--max-episodes", type=int)
    t.add_argument("--max-seconds", type=float)
    t.add_argument("--stop-at-success", type=float)
    t.add_argument("--warm-start", help="start from this trained model (a train --out directory)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="evaluate a trained policy on held-out targets")
    e.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    e.add_argument("--episodes", type=int, default=1000)
    e.add_argument("--seed", type=int, default=eval_seed)
    e.add_argument(
        "--placements",
        type=int,
        default=0,
        help="evaluate on this many random camera placements instead (unseen ones)",
    )
    e.add_argument("--targets", type=int, default=20, help="targets per placement")
    e.add_argument("--range-deg", type=float, default=20.0, help="placements: +- deg per camera axis")
    e.add_argument("--range-m", type=float, default=0.1, help="placements: +- m per base axis")
    e.set_defaults(func=cmd_evaluate)

    x = sub.add_parser("experiment", help="the paper's comparison: a grid of runs, tables, figures")
    x.add_argument("--out", required=True, help="directory for results.jsonl, tables.md, figures/")
    x.add_argument("--quick", action="store_true", help="small preset: 1 seed, 30 s a run, kinematic")
    x.add_argument("--algorithms", nargs="+", choices=ALGORITHMS)
    x.add_argument("--shapings", nargs="+", choices=shaping_kinds)
    x.add_argument("--dimensions", nargs="+", type=int, choices=[1, 2, 3])
    x.add_argument("--seeds", nargs="+", type=int)
    x.add_argument("--max-episodes", type=int, help="episode budget of each run")
    x.add_argument("--max-seconds", type=float, help="wall-time budget of each run")
    x.add_argument("--sim", choices=sims)
    x.add_argument("--eval-episodes", type=int, help="held-out episodes after each run")
    x.add_argument("--spec", help="job spec JSON with any other settings, shared by every run")
    x.add_argument("--workers", type=int, default=2, help="parallel runs (at most 2, the cores)")
    x.add_argument("--quiet", action="store_true", help="no progress bar")
    x.set_defaults(func=cmd_experiment)

    c = sub.add_parser("calibrate", help="fit T_base_cam from a trained policy's episodes (JSON)")
    c.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    c.add_argument("--targets", type=int, default=200, help="episodes, one point pair each")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--noise-mm", dest="noise_mm", type=float, help="camera noise per axis (default: the model's spec)"
    )
    c.add_argument("--touches", type=int, default=100, help="new targets of the touch test")
    c.set_defaults(func=cmd_calibrate)

    cc = sub.add_parser("compare-calibration", help="ours against OpenCV's hand-eye solvers, by noise")
    cc.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    cc.add_argument("--out", required=True, help="directory for calibration.md, .png, _rows.json")
    cc.add_argument("--noise-mm", dest="noise_mm", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0])
    cc.add_argument("--seeds", type=int, default=5, help="runs per noise level (medians reported)")
    cc.add_argument("--targets", type=int, default=200, help="pairs (ours) or poses (classical) a run")
    cc.add_argument("--touches", type=int, default=50, help="touch-test targets per run")
    cc.add_argument(
        "--plate-radius-m",
        dest="plate_radius_m",
        type=float,
        default=0.1,
        help="marker plate radius: its rotation noise is noise / radius (rad)",
    )
    cc.set_defaults(func=cmd_compare_calibration)

    dr = sub.add_parser(
        "drive",
        help="drive a simulated cell with a hidden camera over the HTTP API, calibrate it (JSON)",
        description="The robot-side reference client: per target, movej home, then see, POST "
        "/models/{id}/act, movej until done or the model's max_steps; then POST /calibrations with "
        "the sightings and a touch test through /predict?mode=transform. The cell is a simulated UR10 "
        "in its own process whose camera is the model's moved by a random turn and shift drawn from "
        "--seed, never sent to the service; its truth scores every number. The last stdout line is "
        "one JSON object; progress and per-target lines go to stderr.",
    )
    dr.add_argument(
        "--api", default="http://127.0.0.1:8000", help="the service's base URL (default: %(default)s)"
    )
    dr.add_argument("--model", required=True, help="model id (GET /models)")
    dr.add_argument(
        "--targets",
        type=int,
        default=50,
        help="episodes, one target each, uniform in the model's box (default: %(default)s)",
    )
    dr.add_argument(
        "--camera-offset-deg",
        dest="camera_offset_deg",
        type=float,
        default=0.0,
        help="hidden camera: uniform +- this turn about each camera axis (default: %(default)s)",
    )
    dr.add_argument(
        "--camera-offset-m",
        dest="camera_offset_m",
        type=float,
        default=0.0,
        help="hidden camera: uniform +- this shift along each base axis (default: %(default)s)",
    )
    dr.add_argument(
        "--noise-mm",
        dest="noise_mm",
        type=float,
        default=0.0,
        help="camera noise, std per axis of each seen point; also sent to /act, which "
        "allows for it in done (default: %(default)s)",
    )
    dr.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seeds the placement, targets, touches and camera noise (default: %(default)s)",
    )
    dr.add_argument(
        "--touches",
        type=int,
        default=20,
        help="new targets of the touch test after calibrating (default: %(default)s)",
    )
    dr.add_argument(
        "--samples",
        choices=["all", "final"],
        default="all",
        help="calibration pairs: every settled pose's sighting, or each episode's last "
        "(default: %(default)s)",
    )
    dr.add_argument(
        "--api-key", dest="api_key", help="X-API-Key for POST /calibrations (default: $HANDEYE_API_KEY)"
    )
    dr.add_argument(
        "--dry-run",
        dest="dry_run",
        action="store_true",
        help="print each joint goal instead of moving (what to run first on a real cell); "
        "the arm stays home, so calibration and touch test are skipped",
    )
    dr.add_argument("--quiet", action="store_true", help="no progress bar or per-target lines")
    dr.set_defaults(func=cmd_drive)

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
    except ValueError as exc:  # e.g. training.WarmStartMismatch: a message written for the user
        print(f"handeye: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
