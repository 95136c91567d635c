r"""``handeye``: train, evaluate, calibrate and run the service from the command line.

    handeye train --spec job.json --out runs/3d      # same JSON as POST /jobs
    handeye train --dimension 1 --max-episodes 3000 --out runs/1d
    handeye evaluate --model runs/3d --episodes 1000 --seed 7
    handeye experiment --quick --out runs/grid               # the paper's comparison, small budget
    handeye experiment --quick --queue --api http://127.0.0.1:8000 --out runs/grid   # ... as jobs
    handeye calibrate --model runs/3d --noise-mm 0.5         # explicit T_base_cam from a policy
    handeye compare-calibration --model runs/3d --out runs/cal   # ours beside OpenCV's solvers
    handeye drive --api http://127.0.0.1:8000 --model ID --targets 50 --camera-offset-deg 20 \
        --camera-offset-m 0.1 --noise-mm 0.5 --seed 0        # a hidden-camera cell over HTTP
    handeye drive --model ID --camera rendered --targets 20 --camera-offset-deg 15 \
        --camera-offset-m 0.08 --seed 0                     # the same, seen through markers
    handeye vision intrinsics --images calib/ --board squares=7x5,square=0.04,marker=0.03 --out cam.yaml
    handeye export --calibration ID --realsense              # base -> camera_link, for realsense-ros
    handeye serve --host 0.0.0.0 --port 8000                 # the HTTP API
    handeye worker                                           # one training worker
    handeye db upgrade                                       # apply the database migrations
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, get_args

from pydantic import Field, ValidationError

from handeye import verbosity
from handeye.arguments import AT_LEAST_0, COUNT, PORT, POSITIVE, Command, UserError, checked, spec_field
from handeye.commands import (
    cmd_calibrate,
    cmd_compare_calibration,
    cmd_db_upgrade,
    cmd_evaluate,
    cmd_experiment,
    cmd_kinematics,
    cmd_serve,
    cmd_train,
    cmd_worker,
)

if TYPE_CHECKING:
    from services.spec import JobSpec

log = logging.getLogger("handeye.cli")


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


@dataclass(frozen=True)
class SpecChoices:
    """The choices, bounds and defaults the job spec defines, so the CLI cannot drift from POST /jobs."""

    defaults: JobSpec
    shaping_kinds: tuple[str, ...]
    sims: tuple[str, ...]
    seed: Callable[[str], Any]  # argparse types that check a value as the spec's field would
    noise_mm: Callable[[str], Any]


@functools.cache
def _spec_choices() -> SpecChoices:
    from services.spec import CameraSpec, JobSpec, ShapingKind

    sims = get_args(JobSpec.model_fields["sim"].annotation)
    seed, noise_mm = spec_field(JobSpec, "seed"), spec_field(CameraSpec, "noise_mm")
    return SpecChoices(JobSpec(), get_args(ShapingKind), sims, seed, noise_mm)


def _from_spec(value: Any) -> str:
    return f"(default: --spec's, else {value})"


def _from_grid(name: str) -> str:
    """The full grid's setting and the --quick preset's."""
    from services.learning.experiment import QUICK, Grid

    full, quick = (getattr(g, name) for g in (Grid(), QUICK))
    shown = (" ".join(map(str, v)) if isinstance(v, tuple) else str(v) for v in (full, quick))
    return "(default: {}; --quick: {})".format(*shown)


# Every command in the order --help lists them: its one-line help and what adds its flags.
def _commands() -> dict[str, tuple[str, Callable[[Command], None]]]:
    return {
        "train": ("train a policy for one job spec", lambda c: _add_train(c, _spec_choices())),
        "evaluate": (
            "evaluate a trained policy on held-out targets",
            lambda c: _add_evaluate(c, _spec_choices()),
        ),
        "experiment": (
            "the paper's comparison: a grid of runs, tables, figures",
            lambda c: _add_experiment(c, _spec_choices()),
        ),
        "calibrate": (
            "fit T_base_cam from a trained policy's episodes (JSON)",
            lambda c: _add_calibrate(c, _spec_choices()),
        ),
        "compare-calibration": (
            "ours against OpenCV's hand-eye solvers, by noise",
            lambda c: _add_compare_calibration(c, _spec_choices()),
        ),
        "drive": (
            "drive a simulated cell with a hidden camera over the HTTP API, calibrate it (JSON)",
            _add_drive,
        ),
        "kinematics": (
            "read a UR's calibration.conf or kinematics YAML; print the JSON the API takes",
            _add_kinematics,
        ),
        "vision": (
            "the camera side of a cell: intrinsics, the tip offset, a look at one sighting",
            _add_vision,
        ),
        "export": (
            "a stored calibration for ROS: base -> the camera, or -> its driver's root frame",
            _add_export,
        ),
        "serve": ("run the HTTP API (settings from HANDEYE_* variables)", _add_serve),
        "worker": ("run one training worker on the Redis queue", _add_worker),
        "db": ("database maintenance", _add_db),
    }


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``handeye`` parser; for ``argv``, with the flags of the command it runs alone (the others
    listed, without theirs): :func:`main` builds it so, and ``handeye --help`` (no command) then
    imports neither the job spec nor the cell that the commands' flags are checked against."""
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
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        help="log what the library does to stderr: -v its steps (INFO), -vv everything (DEBUG); "
        "before the command",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    commands = _commands()

    def command(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        help = commands[name][0]
        kwargs.setdefault("description", help)
        return sub.add_parser(name, help=help, formatter_class=_HelpFormatter, allow_abbrev=False, **kwargs)

    # The command argv runs: its first word that is no flag (the top-level flags take no value).
    only = None if argv is None else next((word for word in argv if not word.startswith("-")), "")
    for name, (help, add) in commands.items():
        if only is None or only == name:
            add(command)
        else:  # listed by name and help; its flags are added when it is the command run
            sub.add_parser(name, help=help)
    return parser


def _add_drive(command: Command) -> None:
    from handeye.drive_arguments import add_drive_command

    add_drive_command(command)


def _add_vision(command: Command) -> None:
    from handeye.vision_commands import add_vision_command

    add_vision_command(command)


def _add_export(command: Command) -> None:
    from handeye.export_command import add_export_command

    add_export_command(command)


def _add_train(command: Command, choices: SpecChoices) -> None:
    from services.recipes import RECIPES
    from services.spec import ALGORITHMS, Budget, JobSpec

    defaults = choices.defaults
    t = command("train")
    t.add_argument(
        "--recipe",
        choices=list(RECIPES),
        help="start from this named spec (GET /recipes); --spec and the flags below override it",
    )
    t.add_argument("--spec", help="job spec JSON file (the body of POST /jobs); the flags below override it")
    t.add_argument("--out", required=True, help="directory for policy.pt, metrics.json, curve.png")
    t.add_argument(
        "--dimension",
        type=spec_field(JobSpec, "dimension"),
        help=f"target-space dimension {_from_spec(defaults.dimension)}",
    )
    t.add_argument("--algorithm", choices=ALGORITHMS, help=f"learner {_from_spec(defaults.algorithm)}")
    t.add_argument("--seed", type=choices.seed, help=f"training seed {_from_spec(defaults.seed)}")
    t.add_argument("--sim", choices=choices.sims, help=f"simulator {_from_spec(defaults.sim)}")
    t.add_argument(
        "--reward",
        choices=choices.shaping_kinds,
        help=f"reward shaping {_from_spec(defaults.shaping.reward)}",
    )
    t.add_argument(
        "--action",
        choices=choices.shaping_kinds,
        help=f"action shaping {_from_spec(defaults.shaping.action)}",
    )
    t.add_argument(
        "--tolerance-m",
        dest="tolerance_m",
        type=spec_field(JobSpec, "tolerance_m"),
        help=f"success distance, metres {_from_spec(defaults.tolerance_m)}",
    )
    t.add_argument(
        "--max-episodes",
        type=spec_field(Budget, "max_episodes"),
        help=f"episode budget {_from_spec(defaults.budget.max_episodes)}",
    )
    t.add_argument(
        "--max-seconds",
        type=spec_field(Budget, "max_seconds"),
        help=f"wall-time budget {_from_spec(defaults.budget.max_seconds)}",
    )
    t.add_argument(
        "--stop-at-success",
        type=spec_field(Budget, "stop_at_success"),
        help=f"stop once held-out success reaches this {_from_spec(defaults.budget.stop_at_success)}",
    )
    t.add_argument("--warm-start", help="start from this trained model (a train --out directory)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)


def _add_evaluate(command: Command, choices: SpecChoices) -> None:
    from services.spec import CameraRange, JobSpec

    defaults = choices.defaults
    e = command("evaluate")
    e.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    e.add_argument("--episodes", type=checked(COUNT), default=1000, help="held-out episodes")
    e.add_argument(
        "--seed",
        type=spec_field(JobSpec, "eval_seed"),
        default=defaults.eval_seed,
        help="targets' seed",
    )
    e.add_argument(
        "--placements",
        type=checked(AT_LEAST_0),
        default=0,
        help="evaluate on this many random camera placements instead (unseen ones); 0: the model's camera",
    )
    e.add_argument("--targets", type=checked(COUNT), default=20, help="targets per placement")
    e.add_argument(
        "--range-deg",
        type=spec_field(CameraRange, "rotation_deg"),
        default=20.0,
        help="placements: +- deg per camera axis",
    )
    e.add_argument(
        "--range-m",
        type=spec_field(CameraRange, "position_m"),
        default=0.1,
        help="placements: +- m per base axis",
    )
    e.add_argument("--quiet", action="store_true", help="no progress bar (stderr)")
    e.set_defaults(func=cmd_evaluate)


def _add_experiment(command: Command, choices: SpecChoices) -> None:
    from services.learning.experiment import KNOBS
    from services.spec import ALGORITHMS, Budget, JobSpec

    x = command("experiment")
    x.add_argument("--out", required=True, help="directory for results.jsonl, tables.md, figures/")
    x.add_argument("--quick", action="store_true", help="small preset: 1 seed, 30 s a run, kinematic")
    x.add_argument("--algorithms", nargs="+", choices=ALGORITHMS, help="learners (default: all)")
    x.add_argument("--shapings", nargs="+", choices=choices.shaping_kinds, help="shapings (default: all)")
    x.add_argument("--dimensions", nargs="+", type=int, choices=[1, 2, 3], help="dimensions (default: all)")
    x.add_argument("--seeds", nargs="+", type=choices.seed, help=f"training seeds {_from_grid('seeds')}")
    x.add_argument(
        "--max-episodes",
        type=spec_field(Budget, "max_episodes"),
        help="episode budget of each run (default: the spec's)",
    )
    x.add_argument(
        "--max-seconds",
        type=spec_field(Budget, "max_seconds"),
        help=f"wall-time budget of each run {_from_grid('max_seconds')}",
    )
    x.add_argument("--sim", choices=choices.sims, help=f"simulator {_from_grid('sim')}")
    x.add_argument(
        "--eval-episodes",
        type=spec_field(JobSpec, "eval_episodes"),
        help=f"held-out episodes after each run {_from_grid('eval_episodes')}",
    )
    x.add_argument(
        "--spec",
        help="job spec JSON file with any other settings, shared by every run. The grid sets "
        f"{', '.join('.'.join(path) for path in KNOBS)} in every cell (a budget only when the grid "
        "has one): the file may hold those only at the value every cell has, else it is refused; "
        "set them with the flags above (budget.stop_at_success is always null: no flag sets it)",
    )
    cores = os.cpu_count() or 1  # one torch thread a run: more runs than cores only queue for them
    x.add_argument(
        "--workers",
        type=checked(Annotated[int, Field(ge=1, le=cores)]),
        default=min(2, cores),
        help=f"parallel runs, at most the cores ({cores} here)",
    )
    x.add_argument(
        "--queue",
        action="store_true",
        help="run the cells as jobs of the service at --api (POST /experiments; its workers, on any "
        "host), show its progress, then write tables.md and figures/ here; --workers is theirs then",
    )
    x.add_argument("--api", default="http://127.0.0.1:8000", help="--queue: the service's base URL")
    x.add_argument(
        "--api-key",
        dest="api_key",
        help="--queue: X-API-Key for POST /experiments (default: $HANDEYE_API_KEY)",
    )
    x.add_argument("--quiet", action="store_true", help="no progress bar")
    x.set_defaults(func=cmd_experiment)


def _add_calibrate(command: Command, choices: SpecChoices) -> None:
    c = command("calibrate")
    c.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    c.add_argument("--targets", type=checked(COUNT), default=200, help="episodes, one point pair each")
    c.add_argument("--seed", type=choices.seed, default=0, help="seed of the episodes and touches")
    c.add_argument(
        "--noise-mm",
        dest="noise_mm",
        type=choices.noise_mm,
        help="camera noise per axis (default: the model's spec)",
    )
    c.add_argument("--touches", type=checked(COUNT), default=100, help="new targets of the touch test")
    c.set_defaults(func=cmd_calibrate)


def _add_compare_calibration(command: Command, choices: SpecChoices) -> None:
    cc = command("compare-calibration")
    cc.add_argument("--model", required=True, help="a train --out directory or a policy.pt")
    cc.add_argument("--out", required=True, help="directory for calibration.md, .png, _rows.json")
    cc.add_argument(
        "--noise-mm",
        dest="noise_mm",
        type=choices.noise_mm,
        nargs="+",
        default=[0.0, 0.5, 1.0, 2.0],
        help="camera noise levels, std per axis",
    )
    cc.add_argument("--seeds", type=checked(COUNT), default=5, help="runs per noise level, medians reported")
    cc.add_argument(
        "--targets", type=checked(COUNT), default=200, help="pairs (ours) or poses (classical) a run"
    )
    cc.add_argument("--touches", type=checked(COUNT), default=50, help="touch-test targets per run")
    cc.add_argument(
        "--plate-radius-m",
        dest="plate_radius_m",
        type=checked(POSITIVE),
        default=0.1,
        help="marker plate radius, m: its rotation noise is noise / radius, rad",
    )
    cc.set_defaults(func=cmd_compare_calibration)


def _add_kinematics(command: Command) -> None:
    k = command("kinematics")
    k.add_argument("file", type=Path, help="calibration.conf (the controller's) or ur_calibration's YAML")
    k.add_argument("--robot", default="ur10", help="the arm, to check the file against its nominal DH")
    k.set_defaults(func=cmd_kinematics)


def _add_serve(command: Command) -> None:
    s = command("serve")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on")
    s.add_argument("--port", type=checked(PORT), default=8000, help="port to listen on")
    s.set_defaults(func=cmd_serve)


def _add_worker(command: Command) -> None:
    w = command("worker")
    w.add_argument("--burst", action="store_true", help="exit once the queue is empty")
    w.set_defaults(func=cmd_worker)


def _add_db(command: Command) -> None:
    db = command("db")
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


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    if not args.verbose:  # serve and worker log as their settings say; this run's lines are -v's
        return _run(args)
    verbosity.configure(args.verbose)
    log.debug("handeye %s: %s", args.command, {k: v for k, v in vars(args).items() if k != "func"})
    started = time.perf_counter()
    code = _run(args)
    log.info("handeye %s: exit %d after %.2f s", args.command, code, time.perf_counter() - started)
    return code


def _run(args: argparse.Namespace) -> int:
    """The command's exit code; what it raises that a user caused is its one line and exit 2."""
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
