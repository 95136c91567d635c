"""The ``handeye`` commands, one function each (``cmd_<name>``), as :func:`handeye.cli.build_parser`
wires them: they import what they run when they run, so ``handeye --help`` loads no torch."""

from __future__ import annotations

import argparse
import gc
import io
import json
import os
import sys
from pathlib import Path

from pydantic import ValidationError

from handeye.arguments import (
    UserError,
    first_line,
    out_dir,
    out_file,
    read_spec_file,
    spec_from_args,
    store_errors,
    user_settings,
    validation_line,
)


def cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.learning.records import Progress
    from services.learning.training import train
    from services.outputs.plots import curve_title, plot_learning_curve
    from services.runtime import freeze_start_up_heap

    spec = spec_from_args(args)
    init = None
    if args.warm_start:  # checked before anything is made or drawn
        from services.learning.warm_start import warm_start_problem

        init, init_spec = load_model(args.warm_start, "--warm-start")
        problem = warm_start_problem(init_spec, spec)
        if problem:
            raise UserError(f"cannot warm-start: {problem}")
    out = out_dir(args.out)
    # The bar fills with the wall-time budget; training usually stops earlier, at the success goal.
    bar = tqdm(
        total=round(spec.budget.max_seconds),
        unit="s",
        dynamic_ncols=True,
        disable=args.quiet,
        bar_format="{l_bar}{bar}| {n:.0f}/{total}s budget{postfix}",
    )

    def progress(p: Progress) -> None:
        bar.n = min(p.elapsed_s, float(bar.total or 0))
        postfix = {
            # strings: tqdm would print 20000 as 2e+4
            "episodes": str(p.episodes),
            "steps": str(p.env_steps),
            "success": f"{p.rolling_success:.3f}",
            "return": f"{p.mean_return:.2f}",
        }
        if p.validation_success is not None:  # the stop rule's latest check
            postfix["checked"] = f"{p.validation_success:.2f}@{p.validation_median_error_mm or 0:.1f}mm"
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
    print(json.dumps({k: v for k, v in result.metrics.items() if k in _HEADLINE}))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.learning.evaluation import evaluate, evaluate_placements
    from services.spec import CameraRange

    policy, spec = load_model(args.model)
    total = args.placements * args.targets if args.placements else args.episodes
    with tqdm(total=total, unit="episode", dynamic_ncols=True, disable=args.quiet) as bar:

        def tick(_episode: object) -> None:
            bar.update()

        if args.placements:
            span = CameraRange(rotation_deg=args.range_deg, position_m=args.range_m)
            report = evaluate_placements(policy, spec, span, args.placements, args.targets, args.seed, tick)
        else:
            report = evaluate(policy, spec, args.episodes, args.seed, tick)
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
        overrides["base_spec"] = read_spec_file(args.spec)
        JobSpec.model_validate(overrides["base_spec"])  # a valid spec by itself, as Grid.spec needs
    grid = replace(grid, **overrides)
    overridden = grid.overridden()
    if overridden:  # the service's POST /experiments refuses the same (a 422 on each base_spec field)
        raise UserError(f"--spec {args.spec}: {_knobs_in_spec(grid, overridden)}")
    for cell in grid.cells():  # every run's spec is valid before out/ is made or a run starts
        grid.spec(cell)
    if args.queue:
        return _experiment_on_service(args, grid)
    rows = run_grid(grid, out_dir(args.out), args.workers, not args.quiet)
    print(f"{len(rows)} runs in {Path(args.out) / 'results.jsonl'}; tables.md and figures/ beside it")
    return 0


def _knobs_in_spec(grid, overridden: dict[tuple[str, ...], str | None]) -> str:
    """The fields of an experiment's ``--spec`` that the grid sets to another value in some cell
    (``Grid.overridden``), in one line: each with the flag it comes from, as POST /experiments
    names each with the body's field."""
    fields: list[str] = []
    flags: list[str] = []
    for path, source in overridden.items():
        field = ".".join(path)
        if source is None:
            fields.append(f"{field} to null (no flag changes it: every run has its whole budget)")
            continue
        flag = "--" + source.replace("_", "-")
        value = getattr(grid, source)
        given = list(value) if isinstance(value, tuple) else [value]
        shown = " ".join(map(str, given[:5])) + (f" ... ({len(given):,} values)" if len(given) > 5 else "")
        fields.append(f"{field} from {flag} ({shown} here)")
        flags += [flag] if flag not in flags else []
    one = len(fields) == 1
    values, they, them = ("value", "it differs", "it") if one else ("values", "they differ", "them")
    use = f" and use {_listed(flags)}" if flags else ""
    return (
        f"the grid sets {_listed(fields)} in every cell, so the file's {values} would be ignored "
        f"where {they}; leave {them} out of the file{use}"
    )


def _listed(items: list[str]) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _experiment_on_service(args: argparse.Namespace, grid) -> int:
    """``experiment --queue``: the grid's cells as jobs of the service at ``--api``."""
    from handeye.experiment_queue import run_on_service
    from services.cell.client import ServiceError

    # The key is read here, not as the option's default, so --help never prints it.
    api_key = args.api_key or os.environ.get("HANDEYE_API_KEY") or None
    out = out_dir(args.out)
    try:
        report = run_on_service(grid, args.api, api_key, out, not args.quiet)
    except ServiceError as exc:
        raise UserError(f"experiment --queue: {exc}") from None
    counts = report["progress"]
    print(
        f"experiment {report['id']}: {counts['succeeded']} of {counts['total']} runs succeeded "
        f"({counts['failed']} failed); {out / 'tables.md'} and figures/ written"
    )
    return 0


def load_model(model: str, flag: str = "--model"):
    """The policy and its spec from a ``train --out`` directory or a policy file. Anything else is
    a user error saying what was expected: no torch traceback for a file torch did not write."""
    from services.learning.learners import load_policy
    from services.learning.policy import POLICY_FORMAT, policy_file_problem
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

    policy, spec = load_model(args.model)
    try:
        report = calibrate(policy, spec, args.targets, args.seed, args.noise_mm, args.touches)
    except DegeneratePoints as exc:
        print(f"handeye: cannot calibrate from this model: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report))
    return 0


def cmd_compare_calibration(args: argparse.Namespace) -> int:
    from services.calibration.classical import compare, markdown_table, plot

    policy, spec = load_model(args.model)
    out = out_dir(args.out)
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
        if args.record is not None:
            out_file("--record", args.record)
        if args.session is not None:
            out_file("--session", args.session)
        kinematics = _read_kinematics(args.kinematics)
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
            kinematics=kinematics,
            sim_arm_error=args.sim_arm_error,
            session=args.session,
            resume=args.resume,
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
    except KeyboardInterrupt as exc:
        # A real robot's move under way was stopped (stopJ) before this was raised to here; the
        # cell was closed on the way out (its control script stopped, the camera released).
        line = "interrupted (Ctrl-C); any move under way was stopped"
        print(f"handeye drive: {_with_notes(line, exc)}", file=sys.stderr)
        return 130
    except (ServiceError, CellError, ValueError, NotSeen, FrameError, RuntimeError, ImportError) as exc:
        print(f"handeye drive: {_with_notes(str(exc), exc)}", file=sys.stderr)
        return 2
    print(json.dumps(report))
    return 0


def _with_notes(line: str, exc: BaseException) -> str:
    """``line`` and the notes added to ``exc`` on the way (a robot's stopJ that failed, say), as
    one line: what the person must still do is never left out."""
    return "; ".join([line, *getattr(exc, "__notes__", [])])


def _read_kinematics(path: Path | None, flag: str | None = "--kinematics") -> dict | None:
    """The JSON form of a calibration.conf or kinematics YAML (given with ``flag``, or as an
    argument), checked as the service checks it before anything else is done: a wrong type in the
    file is one line naming the file and the field, not pydantic's dump, nor an error once a
    session has started."""
    from services.robot.arm_calibration import read_kinematics_file
    from services.spec import ArmKinematics

    if path is None:
        return None
    given = f"{flag} {path}" if flag else str(path)
    try:
        document = read_kinematics_file(path.read_text())
        ArmKinematics.model_validate(document)
    except ValidationError as exc:  # before ValueError: it is one
        raise UserError(f"{given}: {validation_line(exc)}") from None
    except OSError as exc:
        raise UserError(f"{given}: cannot read it ({exc.strerror or exc})") from None
    except ValueError as exc:  # not the text of either file, or not UTF-8
        raise UserError(f"{given}: {exc}") from None
    return document


def cmd_kinematics(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from services.robot.arm_calibration import departure_m
    from services.robot.arms import ROBOT_NAMES, arm
    from services.spec import ArmKinematics

    if args.robot not in ROBOT_NAMES:
        raise UserError(f"--robot must be one of {', '.join(ROBOT_NAMES)}, got {args.robot!r}")
    document = _read_kinematics(args.file, None)
    try:
        calibrated = ArmKinematics.model_validate({**(document or {}), "source": args.file.name}).arm(
            args.robot
        )
    except ValidationError as exc:  # the file's own fields were checked: its name (source)
        raise UserError(f"{args.file}: {validation_line(exc)}") from None
    except ValueError as exc:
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

    configure_logging(user_settings())
    uvicorn.run("api.main:create_app", factory=True, host=args.host, port=args.port, log_config=None)
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from worker.__main__ import main as worker_main

    user_settings()  # a bad HANDEYE_* setting is named here, before the worker starts
    try:
        return worker_main(["--burst"] if args.burst else [])
    except store_errors() as exc:
        raise UserError(f"worker: {first_line(exc)}") from None


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    from services.registry.db import make_engine, redacted
    from services.registry.migrate import current_revision, upgrade

    settings = user_settings()
    try:
        engine = make_engine(settings.database_url, settings.sqlite_busy_timeout_s)
        upgrade(engine, args.revision)
    except store_errors() as exc:
        raise UserError(f"db upgrade: {first_line(exc)}") from None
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
