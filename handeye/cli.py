r"""``handeye``: train, evaluate, calibrate and run the service from the command line.

    handeye train --spec job.json --out runs/3d      # same JSON as POST /jobs
    handeye train --dimension 1 --max-episodes 3000 --out runs/1d
    handeye evaluate --model runs/3d --episodes 1000 --seed 7
    handeye experiment --quick --out runs/grid               # the paper's comparison, small budget
    handeye calibrate --model runs/3d --noise-mm 0.5         # explicit T_base_cam from a policy
    handeye compare-calibration --model runs/3d --out runs/cal   # ours beside OpenCV's solvers
    handeye drive --api http://127.0.0.1:8000 --model ID --targets 50 --camera-offset-deg 20 \
        --camera-offset-m 0.1 --noise-mm 0.5 --seed 0        # a hidden-camera cell over HTTP
    handeye drive --model ID --camera rendered --targets 20 --camera-offset-deg 15 \
        --camera-offset-m 0.08 --seed 0                     # the same, seen through markers
    handeye vision intrinsics --images calib/ --board squares=7x5,square=0.04,marker=0.03 --out cam.yaml
    handeye serve --host 0.0.0.0 --port 8000                 # the HTTP API
    handeye worker                                           # one training worker
    handeye db upgrade                                       # apply the database migrations
"""

from __future__ import annotations

import argparse
import gc
import io
import json
import os
import sys
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Annotated, Any, get_args

from pydantic import Field, TypeAdapter, ValidationError

# CLI-only bounds of numbers that are not spec fields (a spec field's flag checks the field's own).
_COUNT = Annotated[int, Field(ge=1)]
_AT_LEAST_0 = Annotated[int, Field(ge=0)]
_POSITIVE = Annotated[float, Field(gt=0)]
_PORT = Annotated[int, Field(ge=0, le=65535)]
# What an argparse type says of a bad value, by pydantic's error type (else pydantic's message).
_BAD_VALUE = {
    "int_parsing": "must be an integer",
    "float_parsing": "must be a number",
    "greater_than_equal": "must be >= {ge}",
    "greater_than": "must be > {gt}",
    "less_than_equal": "must be <= {le}",
    "less_than": "must be < {lt}",
}


class UserError(Exception):
    """Something the user gave is wrong (a path, a file, a setting): :func:`main` prints the message
    as one ``handeye: ...`` line and exits 2, with no traceback."""


def _checked(annotation: Any) -> Callable[[str], Any]:
    """An argparse ``type``: the text validated as ``annotation`` (a type with pydantic bounds), so a
    bad value is argparse's usage and error line (exit 2) before anything runs."""
    adapter: TypeAdapter[Any] = TypeAdapter(annotation)

    def parse(text: str) -> Any:
        try:
            return adapter.validate_strings(text)
        except ValidationError as exc:
            err = exc.errors()[0]
            template = _BAD_VALUE.get(err["type"])
            why = template.format(**err.get("ctx", {})) if template else err["msg"]
            raise argparse.ArgumentTypeError(f"{why}, got {text}") from None

    return parse


def _field(model: Any, name: str) -> Callable[[str], Any]:
    """The argparse ``type`` of a flag that sets the spec field ``model.name``: its type and bounds."""
    info = model.model_fields[name]
    annotation: Any = Annotated[info.annotation, info]
    return _checked(annotation)


def _read_spec_file(name: str) -> dict[str, Any]:
    """The JSON object in the ``--spec`` file (validated later, with the flags merged in)."""
    try:
        raw = json.loads(Path(name).read_bytes())
    except OSError as exc:
        raise UserError(f"cannot read --spec {name}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise UserError(
            f"--spec {name} is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    except UnicodeDecodeError:
        raise UserError(f"--spec {name} is not valid JSON: not UTF-8 text") from None
    if not isinstance(raw, dict):
        raise UserError(
            f"--spec {name} holds a JSON {type(raw).__name__}; a job spec is a JSON object, {{...}}"
        )
    return raw


def _out_dir(name: str) -> Path:
    """The ``--out`` directory, made if missing; call it once everything else has been checked."""
    out = Path(name)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; expected a directory (made if missing)")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _settings():
    """The HANDEYE_* settings; a bad one is a user error naming its variable."""
    from services.settings import get_settings

    try:
        return get_settings()
    except ValidationError as exc:
        raise UserError(
            "; ".join(
                f"invalid setting HANDEYE_{'_'.join(map(str, e['loc'])).upper()}: {e['msg']}"
                for e in exc.errors()
            )
        ) from None


def _store_errors() -> tuple[type[Exception], ...]:
    """What a wrong database URL or revision, or an unreachable database or Redis, raises."""
    from alembic.util import CommandError
    from redis.exceptions import ConnectionError as RedisConnectionError
    from sqlalchemy.exc import ArgumentError, OperationalError

    return CommandError, RedisConnectionError, ArgumentError, OperationalError


def _first_line(exc: Exception) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def _spec_from_args(args: argparse.Namespace):
    from services.recipes import RECIPES, merged
    from services.spec import JobSpec

    raw = _read_spec_file(args.spec) if args.spec else {}
    if getattr(args, "recipe", None):
        raw = merged(RECIPES[args.recipe], raw)
    for flag, key in (
        ("dimension", "dimension"),
        ("seed", "seed"),
        ("sim", "sim"),
        ("tolerance_m", "tolerance_m"),
        ("algorithm", "algorithm"),
    ):
        if getattr(args, flag) is not None:
            raw[key] = getattr(args, flag)
    for section, flags in (
        ("shaping", ("reward", "action")),
        ("budget", ("max_episodes", "max_seconds", "stop_at_success")),
    ):
        for flag in flags:
            # a section that is not an object is left for the spec's check to name
            if getattr(args, flag) is not None and isinstance(raw.setdefault(section, {}), dict):
                raw[section][flag] = getattr(args, flag)
    return JobSpec.model_validate(raw)


def cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.learning.training import train
    from services.outputs.plots import curve_title, plot_learning_curve
    from services.runtime import freeze_start_up_heap

    spec = _spec_from_args(args)
    init = None
    if args.warm_start:  # checked before anything is made or drawn
        from services.learning.warm_start import warm_start_problem

        init, init_spec = _load_model(args.warm_start, "--warm-start")
        problem = warm_start_problem(init_spec, spec)
        if problem:
            raise UserError(f"cannot warm-start: {problem}")
    out = _out_dir(args.out)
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
        postfix = {
            # strings: tqdm would print 20000 as 2e+4
            "episodes": str(p["episodes"]),
            "steps": str(p["env_steps"]),
            "success": f"{p['rolling_success']:.3f}",
            "return": f"{p['mean_return']:.2f}",
        }
        if p.get("validation_success") is not None:  # the stop rule's latest check
            postfix["checked"] = f"{p['validation_success']:.2f}@{p['validation_median_error_mm']:.1f}mm"
        bar.set_postfix(postfix)

    freeze_start_up_heap()
    try:
        result = train(spec, progress=progress, init=init)
    finally:
        gc.unfreeze()  # collectable again: the command may run inside a longer process (the tests)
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
    from services.spec import JobSpec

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
        overrides["base_spec"] = _read_spec_file(args.spec)
        JobSpec.model_validate(overrides["base_spec"])  # a valid spec by itself, as Grid.spec needs
    grid = replace(grid, **overrides)
    for cell in grid.cells():  # every run's spec is valid before out/ is made or a run starts
        grid.spec(cell)
    rows = run_grid(grid, _out_dir(args.out), args.workers, not args.quiet)
    print(f"{len(rows)} runs in {Path(args.out) / 'results.jsonl'}; tables.md and figures/ beside it")
    return 0


def _load_model(model: str, flag: str = "--model"):
    """The policy and its spec from a ``train --out`` directory or a policy file. Anything else is
    a user error saying what was expected: no torch traceback for a file torch did not write."""
    from services.learning.policy import POLICY_FORMAT, load_policy, policy_file_problem
    from services.spec import JobSpec

    path = Path(model)
    expected = "a model directory with policy.pt (a train --out directory) or a policy.pt file"
    if not path.exists():
        raise UserError(f"{flag} {path} does not exist: expected {expected}")
    file = path / "policy.pt" if path.is_dir() else path
    if not file.is_file():
        raise UserError(f"{flag} {path} has no policy.pt: expected {expected}")
    data = file.read_bytes()

    def not_ours(why: str) -> UserError:
        return UserError(
            f"{file} is not a handeye-rl policy file: {why}; expected the policy.pt that handeye "
            f"train writes, a torch file holding a {POLICY_FORMAT!r} dict"
        )

    problem = policy_file_problem(data)
    if problem is not None:
        raise not_ours(problem)
    try:
        policy = load_policy(io.BytesIO(data))
        spec = JobSpec.model_validate(policy.spec)
    except ValidationError as exc:
        fields = ", ".join(".".join(map(str, e["loc"])) for e in exc.errors())
        raise UserError(
            f"{file} was trained with a spec this version cannot read ({fields}); "
            "re-train it with this version"
        ) from None
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise UserError(f"{file} is a damaged handeye-rl policy file: {type(exc).__name__}: {exc}") from None
    return policy, spec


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
    out = _out_dir(args.out)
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
    from handeye.vision_commands import vision_options
    from services.cell.client import ServiceError
    from services.cell.drive import drive
    from services.cell.planned import CalibrationGoal
    from services.cell.simulated import CellError
    from services.vision.frames import FrameError
    from services.vision.sighting import NotSeen

    try:
        # The key is read here, not as the option's default, so --help never prints it.
        api_key = args.api_key or os.environ.get("HANDEYE_API_KEY") or None
        vision = vision_options(args, args.tip_offset)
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
            camera=args.camera,
            robot=args.robot,
            vision=vision,
            record=args.record,
            mode=args.mode,
            calibration_id=args.calibration_id,
            kinematics=_read_kinematics(args.kinematics),
            sim_arm_error=args.sim_arm_error,
            goal=CalibrationGoal(
                **{
                    name: value
                    for name, value in (
                        ("sigma_deg", args.sigma_deg),
                        ("sigma_mm", args.sigma_mm),
                        ("max_moves", args.max_moves),
                    )
                    if value is not None
                }
            ),  # fmt: skip
        )
    except (ServiceError, CellError, ValueError, NotSeen, FrameError, RuntimeError, ImportError) as exc:
        print(f"handeye drive: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report))
    return 0


def _read_kinematics(path: Path | None) -> dict | None:
    from services.robot.arm_calibration import read_kinematics_file

    if path is None:
        return None
    try:
        return read_kinematics_file(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"--kinematics {path}: {exc}") from None


def cmd_kinematics(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from services.robot.arm_calibration import departure_m
    from services.robot.arms import ROBOT_NAMES, arm
    from services.spec import ArmKinematics

    if args.robot not in ROBOT_NAMES:
        raise UserError(f"--robot must be one of {', '.join(ROBOT_NAMES)}, got {args.robot!r}")
    document = _read_kinematics(args.file)
    try:
        calibrated = ArmKinematics.model_validate({**(document or {}), "source": args.file.name}).arm(
            args.robot
        )
    except (ValidationError, ValueError) as exc:
        raise UserError(f"{args.file}: {exc}") from None
    assert calibrated.calibration is not None
    moved_mm = departure_m(arm(args.robot), calibrated.calibration) * 1e3
    print(
        f"{args.file}: the {calibrated.label}'s flange within {moved_mm:.2f} mm of its nominal DH's",
        file=sys.stderr,
    )
    print(json.dumps({**(document or {}), "source": args.file.name}))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from services.settings import configure_logging

    configure_logging(_settings())
    uvicorn.run("api.main:create_app", factory=True, host=args.host, port=args.port, log_config=None)
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from worker.__main__ import main as worker_main

    _settings()  # a bad HANDEYE_* setting is named here, before the worker starts
    try:
        return worker_main(["--burst"] if args.burst else [])
    except _store_errors() as exc:
        raise UserError(f"worker: {_first_line(exc)}") from None


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    from services.registry.db import make_engine, redacted
    from services.registry.migrate import current_revision, upgrade

    settings = _settings()
    try:
        engine = make_engine(settings.database_url, settings.sqlite_busy_timeout_s)
        upgrade(engine, args.revision)
    except _store_errors() as exc:
        raise UserError(f"db upgrade: {_first_line(exc)}") from None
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


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in its help, except where there is none to show (unset, or off)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def _version() -> str:
    try:
        return metadata.version("handeye-rl")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    from handeye.vision_commands import add_camera_arguments, add_vision_command
    from services.learning.experiment import QUICK, Grid
    from services.recipes import RECIPES
    from services.spec import ALGORITHMS, Budget, CameraRange, CameraSpec, JobSpec, ShapingKind

    # The choices, bounds and defaults the spec defines, so the CLI cannot drift from POST /jobs.
    shaping_kinds = get_args(ShapingKind)
    sims = get_args(JobSpec.model_fields["sim"].annotation)
    defaults = JobSpec()
    grid = Grid()
    seed = _field(JobSpec, "seed")
    noise_mm = _field(CameraSpec, "noise_mm")

    summary, _, examples = (__doc__ or "").partition("\n\n")
    # No abbreviated flags: `drive --mode calibrate` must not be read as `--model calibrate`.
    parser = argparse.ArgumentParser(
        prog="handeye",
        allow_abbrev=False,
        description=summary.replace("``", ""),
        epilog=f"examples:\n{examples}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, help: str, **kwargs: Any) -> argparse.ArgumentParser:
        kwargs.setdefault("description", help)
        return sub.add_parser(name, help=help, formatter_class=_HelpFormatter, allow_abbrev=False, **kwargs)

    def from_spec(value: Any) -> str:
        return f"(default: --spec's, else {value})"

    def from_grid(name: str) -> str:  # the full grid's setting and the --quick preset's
        full, quick = (getattr(g, name) for g in (grid, QUICK))
        shown = (" ".join(map(str, v)) if isinstance(v, tuple) else str(v) for v in (full, quick))
        return "(default: {}; --quick: {})".format(*shown)

    t = command("train", "train a policy for one job spec")
    t.add_argument(
        "--recipe",
        choices=list(RECIPES),
        help="start from this named spec (GET /recipes); --spec and the flags below override it",
    )
    t.add_argument("--spec", help="job spec JSON file (the body of POST /jobs); the flags below override it")
    t.add_argument("--out", required=True, help="directory for policy.pt, metrics.json, curve.png")
    t.add_argument(
        "--dimension",
        type=_field(JobSpec, "dimension"),
        help=f"target-space dimension {from_spec(defaults.dimension)}",
    )
    t.add_argument("--algorithm", choices=ALGORITHMS, help=f"learner {from_spec(defaults.algorithm)}")
    t.add_argument("--seed", type=seed, help=f"training seed {from_spec(defaults.seed)}")
    t.add_argument("--sim", choices=sims, help=f"simulator {from_spec(defaults.sim)}")
    t.add_argument(
        "--reward", choices=shaping_kinds, help=f"reward shaping {from_spec(defaults.shaping.reward)}"
    )
    t.add_argument(
        "--action", choices=shaping_kinds, help=f"action shaping {from_spec(defaults.shaping.action)}"
    )
    t.add_argument(
        "--tolerance-m",
        dest="tolerance_m",
        type=_field(JobSpec, "tolerance_m"),
        help=f"success distance, metres {from_spec(defaults.tolerance_m)}",
    )
    t.add_argument(
        "--max-episodes",
        type=_field(Budget, "max_episodes"),
        help=f"episode budget {from_spec(defaults.budget.max_episodes)}",
    )
    t.add_argument(
        "--max-seconds",
        type=_field(Budget, "max_seconds"),
        help=f"wall-time budget {from_spec(defaults.budget.max_seconds)}",
    )
    t.add_argument(
        "--stop-at-success",
        type=_field(Budget, "stop_at_success"),
        help=f"stop once held-out success reaches this {from_spec(defaults.budget.stop_at_success)}",
    )
    t.add_argument("--warm-start", help="start from this trained model (a train --out directory)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)

    e = command("evaluate", "evaluate a trained policy on held-out targets")
    e.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    e.add_argument("--episodes", type=_checked(_COUNT), default=1000, help="held-out episodes")
    e.add_argument(
        "--seed", type=_field(JobSpec, "eval_seed"), default=defaults.eval_seed, help="targets' seed"
    )
    e.add_argument(
        "--placements",
        type=_checked(_AT_LEAST_0),
        default=0,
        help="evaluate on this many random camera placements instead (unseen ones); 0: the model's camera",
    )
    e.add_argument("--targets", type=_checked(_COUNT), default=20, help="targets per placement")
    e.add_argument(
        "--range-deg",
        type=_field(CameraRange, "rotation_deg"),
        default=20.0,
        help="placements: +- deg per camera axis",
    )
    e.add_argument(
        "--range-m",
        type=_field(CameraRange, "position_m"),
        default=0.1,
        help="placements: +- m per base axis",
    )
    e.set_defaults(func=cmd_evaluate)

    x = command("experiment", "the paper's comparison: a grid of runs, tables, figures")
    x.add_argument("--out", required=True, help="directory for results.jsonl, tables.md, figures/")
    x.add_argument("--quick", action="store_true", help="small preset: 1 seed, 30 s a run, kinematic")
    x.add_argument("--algorithms", nargs="+", choices=ALGORITHMS, help="learners (default: all)")
    x.add_argument("--shapings", nargs="+", choices=shaping_kinds, help="shapings (default: all)")
    x.add_argument("--dimensions", nargs="+", type=int, choices=[1, 2, 3], help="dimensions (default: all)")
    x.add_argument("--seeds", nargs="+", type=seed, help=f"training seeds {from_grid('seeds')}")
    x.add_argument(
        "--max-episodes",
        type=_field(Budget, "max_episodes"),
        help="episode budget of each run (default: the spec's)",
    )
    x.add_argument(
        "--max-seconds",
        type=_field(Budget, "max_seconds"),
        help=f"wall-time budget of each run {from_grid('max_seconds')}",
    )
    x.add_argument("--sim", choices=sims, help=f"simulator {from_grid('sim')}")
    x.add_argument(
        "--eval-episodes",
        type=_field(JobSpec, "eval_episodes"),
        help=f"held-out episodes after each run {from_grid('eval_episodes')}",
    )
    x.add_argument("--spec", help="job spec JSON file with any other settings, shared by every run")
    x.add_argument("--workers", type=_checked(_COUNT), default=2, help="parallel runs, at most 2 (the cores)")
    x.add_argument("--quiet", action="store_true", help="no progress bar")
    x.set_defaults(func=cmd_experiment)

    c = command("calibrate", "fit T_base_cam from a trained policy's episodes (JSON)")
    c.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    c.add_argument("--targets", type=_checked(_COUNT), default=200, help="episodes, one point pair each")
    c.add_argument("--seed", type=seed, default=0, help="seed of the episodes and touches")
    c.add_argument(
        "--noise-mm", dest="noise_mm", type=noise_mm, help="camera noise per axis (default: the model's spec)"
    )
    c.add_argument("--touches", type=_checked(_COUNT), default=100, help="new targets of the touch test")
    c.set_defaults(func=cmd_calibrate)

    cc = command("compare-calibration", "ours against OpenCV's hand-eye solvers, by noise")
    cc.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    cc.add_argument("--out", required=True, help="directory for calibration.md, .png, _rows.json")
    cc.add_argument(
        "--noise-mm",
        dest="noise_mm",
        type=noise_mm,
        nargs="+",
        default=[0.0, 0.5, 1.0, 2.0],
        help="camera noise levels, std per axis",
    )
    cc.add_argument(
        "--seeds", type=_checked(_COUNT), default=5, help="runs per noise level, medians reported"
    )
    cc.add_argument(
        "--targets", type=_checked(_COUNT), default=200, help="pairs (ours) or poses (classical) a run"
    )
    cc.add_argument("--touches", type=_checked(_COUNT), default=50, help="touch-test targets per run")
    cc.add_argument(
        "--plate-radius-m",
        dest="plate_radius_m",
        type=_checked(_POSITIVE),
        default=0.1,
        help="marker plate radius, m: its rotation noise is noise / radius, rad",
    )
    cc.set_defaults(func=cmd_compare_calibration)

    dr = command(
        "drive",
        "drive a simulated cell with a hidden camera over the HTTP API, calibrate it (JSON)",
        description="The robot-side reference client: per target, movej home, then see, POST "
        "/models/{id}/act, movej until done or the model's max_steps; then POST /calibrations with "
        "the sightings and a touch test through /predict?mode=transform. The cell is a simulated UR10 "
        "in its own process whose camera is the model's moved by a random turn and shift drawn from "
        "--seed, never sent to the service; its truth scores every number. The last stdout line is "
        "one JSON object; progress and per-target lines go to stderr.",
    )
    dr.add_argument("--api", default="http://127.0.0.1:8000", help="the service's base URL")
    dr.add_argument("--model", required=True, help="model id (GET /models)")
    dr.add_argument(
        "--targets",
        type=int,
        default=50,
        help="episodes, one target each, uniform in the model's box",
    )
    dr.add_argument(
        "--camera-offset-deg",
        dest="camera_offset_deg",
        type=float,
        default=0.0,
        help="hidden camera: uniform +- this turn about each camera axis",
    )
    dr.add_argument(
        "--camera-offset-m",
        dest="camera_offset_m",
        type=float,
        default=0.0,
        help="hidden camera: uniform +- this shift along each base axis",
    )
    dr.add_argument(
        "--noise-mm",
        dest="noise_mm",
        type=float,
        default=0.0,
        help="camera noise, std per axis of each seen point; also sent to /act, which allows for it in done",
    )
    dr.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seeds the placement, targets, touches and camera noise",
    )
    dr.add_argument(
        "--touches",
        type=int,
        default=20,
        help="new targets of the touch test after calibrating",
    )
    dr.add_argument(
        "--samples",
        choices=["all", "final"],
        default="all",
        help="calibration pairs: every settled pose's sighting, or each episode's last",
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
    dr.add_argument(
        "--mode",
        choices=["episodes", "calibrate", "reach"],
        default="episodes",
        help="episodes: the targets' episodes, the calibration from their sightings, the touches; "
        "calibrate: the poses POST /calibrations/plan chooses until --sigma-deg and --sigma-mm, then "
        "the touches; reach: a calibration (--calibration-id if a check finds the camera unmoved, "
        "else a planned one), then each target through it in one move, the closed loop only where "
        "that misses",
    )
    dr.add_argument(
        "--calibration-id",
        dest="calibration_id",
        help="--mode reach: a stored calibration to check (3 moves) and reach through if the camera "
        "has not moved",
    )
    dr.add_argument(
        "--sigma-deg", dest="sigma_deg", type=float, default=None,
        help="--mode calibrate: the rotation sigma to reach (RMS, degrees; default 0.06)",
    )  # fmt: skip
    dr.add_argument(
        "--sigma-mm", dest="sigma_mm", type=float, default=None,
        help="--mode calibrate: the camera-position sigma to reach (RMS, mm; default 0.6)",
    )  # fmt: skip
    dr.add_argument(
        "--max-moves", dest="max_moves", type=int, default=None,
        help="--mode calibrate: stop planning after this many moves, the goal met or not (default 60)",
    )  # fmt: skip
    dr.add_argument("--quiet", action="store_true", help="no progress bar or per-target lines")
    add_camera_arguments(dr)
    dr.add_argument(
        "--tip-offset",
        dest="tip_offset",
        type=Path,
        help="the needle tip on the tool's markers (handeye vision tip-offset); without it, a marker "
        "camera's session starts with a pivot calibration",
    )
    dr.add_argument(
        "--record", type=Path, help="write every sighting (annotated frame, joints, points) as MCAP"
    )
    dr.add_argument(
        "--kinematics",
        type=Path,
        help="the arm's own kinematics, sent with every request: its controller's calibration.conf "
        "or ur_calibration's kinematics YAML (handeye kinematics FILE shows what is read)",
    )
    dr.add_argument(
        "--sim-arm-error",
        dest="sim_arm_error",
        type=int,
        help="--robot sim: the simulated arm off its nominal DH by this seed's made-up factory "
        "calibration (each a and d by up to 2 mm, each joint zero by up to 0.05 deg), hidden from "
        "the service",
    )
    dr.set_defaults(func=cmd_drive)

    k = command("kinematics", "read a UR's calibration.conf or kinematics YAML; print the JSON the API takes")
    k.add_argument("file", type=Path, help="calibration.conf (the controller's) or ur_calibration's YAML")
    k.add_argument("--robot", default="ur10", help="the arm, to check the file against its nominal DH")
    k.set_defaults(func=cmd_kinematics)

    add_vision_command(command)

    s = command("serve", "run the HTTP API (settings from HANDEYE_* variables)")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on")
    s.add_argument("--port", type=_checked(_PORT), default=8000, help="port to listen on")
    s.set_defaults(func=cmd_serve)

    w = command("worker", "run one training worker on the Redis queue")
    w.add_argument("--burst", action="store_true", help="exit once the queue is empty")
    w.set_defaults(func=cmd_worker)

    db = command("db", "database maintenance")
    db_sub = db.add_subparsers(dest="db_command", required=True, metavar="COMMAND")
    up = db_sub.add_parser(
        "upgrade",
        allow_abbrev=False,
        help="apply the Alembic migrations",
        description="apply the Alembic migrations (settings from HANDEYE_* variables)",
        formatter_class=_HelpFormatter,
    )
    up.add_argument("revision", nargs="?", default="head", help="the revision to upgrade to")
    up.set_defaults(func=cmd_db_upgrade)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UserError as exc:
        print(f"handeye: {exc}", file=sys.stderr)
        return 2
    except ValidationError as exc:  # the job spec: --spec's JSON with the flags merged in
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            print(
                f"handeye: invalid spec: {loc}: {err['msg'].removeprefix('Value error, ')}", file=sys.stderr
            )
        return 2
    except (OSError, json.JSONDecodeError) as exc:
        print(f"handeye: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # e.g. training.WarmStartMismatch: a message written for the user
        print(f"handeye: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
