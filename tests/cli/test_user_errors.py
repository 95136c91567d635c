"""The CLI's user errors (issue 13): a wrong path, file, flag value or setting is one ``handeye: ...``
line on stderr (a bad flag value: argparse's usage and error line) and exit status 2, never a
traceback, and nothing is made or started before it. Also: ``--help`` is plain text with every
option's default, and ``--version``.

The models are real policy files of untrained networks (what was learnt does not matter here);
the foreign ones are real files of the kinds a user might pass by mistake."""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path

import pytest
import torch

from handeye.cli import build_parser, main
from services.learning.policy import read_policy_file
from services.spec import ALGORITHMS, JobSpec
from tests.conftest import REPO, TINY_JOB, free_port, untrained_policy

EXPECTED_POLICY = (
    "expected the policy.pt that handeye train writes, a torch file holding a 'handeye-policy/1' dict"
)
EXPECTED_MODEL = "expected a model directory with policy.pt (a train --out directory) or a policy.pt file"


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Path:
    """Two model directories (1-D, 2-D), foreign 'policy files', a job spec, bad specs."""
    d = tmp_path_factory.mktemp("cli")
    for dimension in (1, 2):
        (d / f"{dimension}d").mkdir()
        spec = JobSpec.model_validate({**TINY_JOB, "dimension": dimension})
        untrained_policy(spec).save(d / f"{dimension}d" / "policy.pt")
    ours = (d / "1d" / "policy.pt").read_bytes()
    (d / "random.pt").write_bytes(bytes(range(256)) * 3)
    (d / "empty.pt").write_bytes(b"")
    (d / "truncated.pt").write_bytes(ours[: len(ours) // 2])
    (d / "pickle.pkl").write_bytes(pickle.dumps({"weights": [1.0, 2.0]}))
    torch.save({"state_dict": {"w": torch.zeros(2)}}, d / "checkpoint.pt")  # someone else's torch file
    torch.save([1, 2], d / "list.pt")
    (d / "foreign-dir").mkdir()
    (d / "foreign-dir" / "policy.pt").write_bytes(bytes(range(256)))
    (d / "no-policy").mkdir()
    (d / "tiny.json").write_text(json.dumps(TINY_JOB))
    (d / "bad.json").write_text('{"dimension": 1,\n')
    (d / "list.json").write_text("[1, 2]")
    (d / "binary.json").write_bytes(b'{"seed": "\x80\x81"}')
    (d / "invalid.json").write_text(
        json.dumps({"dimension": 7, "bogus": 1, "shaping": {"thresholds_m": [0.1, 0.2, 0.05]}})
    )
    (d / "budget-not-object.json").write_text(json.dumps({"budget": 3}))
    return d


def run(argv: list[str], capsys) -> tuple[int, list[str]]:
    """``main(argv)``'s exit status and stderr lines (argparse exits through SystemExit)."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, capsys.readouterr().err.strip().splitlines()


def one_line(argv: list[str], capsys) -> str:
    """The one stderr line of a command that must exit 2 with one."""
    code, lines = run(argv, capsys)
    assert (code, len(lines)) == (2, 1), lines
    return lines[0]


def usage_error(argv: list[str], capsys) -> str:
    """argparse's error line of a command that must exit 2 with its usage and error."""
    code, lines = run(argv, capsys)
    assert code == 2 and lines[0].startswith("usage: handeye "), lines
    return lines[-1]


# -- model files --------------------------------------------------------------------------------


def model_commands(model: str, tmp: Path) -> dict[str, list[str]]:
    """Every command that reads a model, reading ``model``."""
    return {
        "evaluate": ["evaluate", "--model", model, "--episodes", "2"],
        "calibrate": ["calibrate", "--model", model, "--targets", "3", "--touches", "1"],
        "compare-calibration": ["compare-calibration", "--model", model, "--out", str(tmp / "out")],
        "train --warm-start": [
            "train",
            "--out",
            str(tmp / "out"),
            "--warm-start",
            model,
            "--max-episodes",
            "1",
        ],
    }


FOREIGN = {
    "random.pt": "torch cannot read it (corrupt, truncated or another kind of file)",
    "empty.pt": "torch cannot read it (corrupt, truncated or another kind of file)",
    "truncated.pt": "torch cannot read it (corrupt, truncated or another kind of file)",
    "pickle.pkl": "torch cannot read it (corrupt, truncated or another kind of file)",
    "checkpoint.pt": "it holds a dict of format None, algorithm None",
    "list.pt": "it holds a list",
}


@pytest.mark.parametrize("command", list(model_commands("m", Path())))
@pytest.mark.parametrize("name", list(FOREIGN))
def test_a_foreign_or_corrupt_policy_file_is_named_not_unpickled(files, tmp_path, capsys, command, name):
    file = files / name
    line = one_line(model_commands(str(file), tmp_path)[command], capsys)
    assert line == f"handeye: {file} is not a handeye-rl policy file: {FOREIGN[name]}; {EXPECTED_POLICY}"
    assert not (tmp_path / "out").exists()


def test_a_model_directory_with_a_foreign_policy_pt_names_the_file(files, capsys):
    line = one_line(["evaluate", "--model", str(files / "foreign-dir")], capsys)
    assert line.startswith(f"handeye: {files / 'foreign-dir' / 'policy.pt'} is not a handeye-rl policy file")


def test_a_policy_file_of_a_spec_this_version_cannot_read_says_re_train(files, tmp_path, capsys):
    saved = read_policy_file(files / "1d" / "policy.pt")
    torch.save({**saved, "spec": {**saved["spec"], "bogus": 1}}, tmp_path / "policy.pt")
    line = one_line(["evaluate", "--model", str(tmp_path)], capsys)
    assert line == (
        f"handeye: {tmp_path / 'policy.pt'} was trained with a spec this version cannot read (bogus); "
        "re-train it with this version"
    )


def test_a_policy_file_missing_its_network_is_called_damaged(files, tmp_path, capsys):
    saved = read_policy_file(files / "1d" / "policy.pt")
    header = {k: saved[k] for k in ("format", "algorithm", "spec")}
    torch.save(header, tmp_path / "policy.pt")
    line = one_line(["evaluate", "--model", str(tmp_path)], capsys)
    assert line.startswith(f"handeye: {tmp_path / 'policy.pt'} is a damaged handeye-rl policy file: KeyError")


@pytest.mark.slow
def test_python_m_handeye_on_a_foreign_policy_file_prints_one_line_no_traceback(files):
    proc = subprocess.run(
        [sys.executable, "-m", "handeye", "evaluate", "--model", str(files / "pickle.pkl")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [
        f"handeye: {files / 'pickle.pkl'} is not a handeye-rl policy file: {FOREIGN['pickle.pkl']}; "
        f"{EXPECTED_POLICY}"
    ]


@pytest.mark.parametrize("command", list(model_commands("m", Path())))
def test_a_missing_model_says_a_directory_with_policy_pt_was_expected(files, tmp_path, capsys, command):
    flag = "--warm-start" if command.startswith("train") else "--model"
    missing = files / "no-such-model"
    line = one_line(model_commands(str(missing), tmp_path)[command], capsys)
    assert line == f"handeye: {flag} {missing} does not exist: {EXPECTED_MODEL}"
    line = one_line(model_commands(str(files / "no-policy"), tmp_path)[command], capsys)
    assert line == f"handeye: {flag} {files / 'no-policy'} has no policy.pt: {EXPECTED_MODEL}"
    assert not (tmp_path / "out").exists()


# -- train: everything is checked before the output directory or the progress bar -------------


def test_train_with_a_missing_warm_start_makes_nothing_and_draws_no_bar(files, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [
        "train",
        "--spec",
        str(files / "tiny.json"),
        "--out",
        str(out),
        "--warm-start",
        str(tmp_path / "x"),
    ]
    line = one_line(argv, capsys)  # no --quiet: a bar drawn before the error would be a second line
    assert line == f"handeye: --warm-start {tmp_path / 'x'} does not exist: {EXPECTED_MODEL}"
    assert not out.exists()


def test_train_warm_starting_from_an_incompatible_model_makes_nothing(files, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["train", "--spec", str(files / "tiny.json"), "--out", str(out), "--warm-start", str(files / "2d")]
    line = one_line(argv, capsys)
    assert line.startswith("handeye: cannot warm-start: the model was trained for dimension 2")
    assert not out.exists()


def test_an_out_that_is_a_file_is_named(files, capsys):
    spec = str(files / "tiny.json")
    line = one_line(["train", "--spec", spec, "--out", spec, "--quiet"], capsys)
    assert line == f"handeye: --out {spec} is a file; expected a directory (made if missing)"


def test_an_out_that_cannot_be_made_is_named(files, capsys):
    spec = str(files / "tiny.json")
    out = f"{spec}/runs"  # under a file: no directory can be made there
    line = one_line(["train", "--spec", spec, "--out", out, "--quiet"], capsys)
    assert line == f"handeye: --out {out}: cannot make this directory (Not a directory: {out})"


# -- --spec FILE (train and experiment) ---------------------------------------------------------


def spec_commands(spec: Path, out: Path) -> list[list[str]]:
    return [
        ["train", "--spec", str(spec), "--out", str(out), "--quiet"],
        ["experiment", "--quick", "--spec", str(spec), "--out", str(out), "--quiet"],
    ]


@pytest.mark.parametrize("which", [0, 1], ids=["train", "experiment"])
@pytest.mark.parametrize(
    ("name", "message"),
    [
        (
            "bad.json",
            "is not valid JSON: Expecting property name enclosed in double quotes at line 2 column 1",
        ),
        ("binary.json", "is not valid JSON: not UTF-8 text"),
        ("list.json", "holds a JSON list; a job spec is a JSON object, {...}"),
    ],
)
def test_a_spec_file_that_is_not_a_json_object_is_named_with_the_position(
    files, tmp_path, capsys, which, name, message
):
    out = tmp_path / "out"
    line = one_line(spec_commands(files / name, out)[which], capsys)
    assert line == f"handeye: --spec {files / name} {message}"
    assert not out.exists()


@pytest.mark.parametrize("which", [0, 1], ids=["train", "experiment"])
def test_a_missing_spec_file_is_named(tmp_path, capsys, which):
    out = tmp_path / "out"
    line = one_line(spec_commands(tmp_path / "nope.json", out)[which], capsys)
    assert line == f"handeye: cannot read --spec {tmp_path / 'nope.json'}: No such file or directory"
    assert not out.exists()


@pytest.mark.parametrize("which", [0, 1], ids=["train", "experiment"])
def test_an_invalid_spec_is_one_line_per_field_naming_it_and_makes_nothing(files, tmp_path, capsys, which):
    out = tmp_path / "out"
    code, lines = run(spec_commands(files / "invalid.json", out)[which], capsys)
    assert code == 2
    assert lines == [
        "handeye: invalid spec: dimension: Input should be less than or equal to 3",
        "handeye: invalid spec: shaping.thresholds_m: thresholds_m[1]=0.2 must be smaller than "
        "thresholds_m[0]=0.1 (DASS tiers are strictly decreasing)",
        "handeye: invalid spec: bogus: Extra inputs are not permitted",
    ]
    assert not out.exists()


@pytest.mark.parametrize("which", [0, 1], ids=["train", "experiment"])
def test_a_spec_section_that_is_not_an_object_is_named_even_with_flags_for_it(files, tmp_path, capsys, which):
    argv = spec_commands(files / "budget-not-object.json", tmp_path / "out")[which] + ["--max-episodes", "5"]
    line = one_line(argv, capsys)
    assert line == "handeye: invalid spec: budget: Input should be a valid dictionary or instance of Budget"


def test_an_experiment_spec_that_sets_a_knob_of_the_grid_is_refused(tmp_path, capsys):
    """Issue 35: the grid set it in every cell, silently; POST /experiments refuses it too, on
    each field, and as there only a value that differs from the grid's in some cell."""
    spec, out = tmp_path / "base.json", tmp_path / "out"
    spec.write_text(json.dumps({"dimension": 3, "tolerance_m": 0.004}))
    line = one_line(spec_commands(spec, out)[1], capsys)
    assert line == (
        f"handeye: --spec {spec}: the grid sets dimension from --dimensions (1 2 3 here) in every "
        "cell, so the file's value would be ignored where it differs; leave it out of the file and "
        "use --dimensions"
    )
    assert not out.exists()

    # Each field with where the grid sets it from (budget.stop_at_success: no flag), plural.
    spec.write_text(
        json.dumps({"seed": 4, "shaping": {"reward": "dass"}, "budget": {"stop_at_success": 0.9}})
    )
    line = one_line([*spec_commands(spec, out)[1], "--seeds", "0", "1"], capsys)
    assert line == (
        f"handeye: --spec {spec}: the grid sets seed from --seeds (0 1 here), shaping.reward from "
        "--shapings (static adaptive dass here) and budget.stop_at_success to null (no flag changes "
        "it: every run has its whole budget) in every cell, so the file's values would be ignored "
        "where they differ; leave them out of the file and use --seeds and --shapings"
    )
    assert not out.exists()

    # A value every cell has anyway is no knob overridden: the command goes on (to its --out, a
    # file here, the first thing it checks once the grid is checked).
    spec.write_text(
        json.dumps(
            {
                "dimension": 3,
                "sim": "kinematic",
                "eval_episodes": 200,
                "budget": {"max_seconds": 30, "stop_at_success": None},
                "shaping": {"reward": "dass", "action": "dass"},
            }
        )
    )
    out.write_text("")
    argv = [*spec_commands(spec, out)[1], "--dimensions", "3", "--shapings", "dass"]
    assert one_line(argv, capsys) == f"handeye: --out {out} is a file; expected a directory (made if missing)"


# -- flag values: argparse's usage and error, before anything runs -------------------------------

BAD_VALUES = [  # (command, argparse's error after "argument ")
    ("evaluate --model {1d} --episodes 0", "--episodes: must be >= 1, got 0"),
    ("evaluate --model {1d} --episodes -5", "--episodes: must be >= 1, got -5"),
    ("evaluate --model {1d} --episodes x", "--episodes: must be an integer, got x"),
    ("evaluate --model {1d} --seed -1", "--seed: must be >= 0, got -1"),
    ("evaluate --model {1d} --placements -3", "--placements: must be >= 0, got -3"),
    ("evaluate --model {1d} --placements 2 --targets 0", "--targets: must be >= 1, got 0"),
    ("evaluate --model {1d} --placements 2 --range-deg 90", "--range-deg: must be <= 45.0, got 90"),
    ("evaluate --model {1d} --placements 2 --range-m -0.1", "--range-m: must be >= 0.0, got -0.1"),
    ("calibrate --model {2d} --touches 0", "--touches: must be >= 1, got 0"),
    ("calibrate --model {2d} --noise-mm -1", "--noise-mm: must be >= 0.0, got -1"),
    ("calibrate --model {2d} --seed -1", "--seed: must be >= 0, got -1"),
    ("compare-calibration --model {2d} --out {out} --seeds 0", "--seeds: must be >= 1, got 0"),
    (
        "compare-calibration --model {2d} --out {out} --plate-radius-m 0",
        "--plate-radius-m: must be > 0.0, got 0",
    ),
    ("compare-calibration --model {2d} --out {out} --noise-mm 0 -1", "--noise-mm: must be >= 0.0, got -1"),
    ("train --out {out} --dimension 7", "--dimension: must be <= 3, got 7"),
    ("train --out {out} --max-seconds 0", "--max-seconds: must be > 0.0, got 0"),
    ("train --out {out} --stop-at-success 2", "--stop-at-success: must be <= 1.0, got 2"),
    (
        "train --out {out} --algorithm foo",
        "--algorithm: invalid choice: 'foo' (choose from 'ppo', 'sac', 'ddpg', 'sb3-ppo')",
    ),
    ("experiment --quick --out {out} --max-episodes 0", "--max-episodes: must be >= 1, got 0"),
    ("experiment --quick --out {out} --seeds 0 -1", "--seeds: must be >= 0, got -1"),
    ("experiment --quick --out {out} --eval-episodes 0", "--eval-episodes: must be >= 1, got 0"),
    ("experiment --quick --out {out} --workers 0", "--workers: must be >= 1, got 0"),
    # the help says at most the cores: more is refused, not silently run on fewer (issue 23)
    ("experiment --quick --out {out} --workers 999", f"--workers: must be <= {os.cpu_count()}, got 999"),
    ("serve --port 99999", "--port: must be <= 65535, got 99999"),
]


@pytest.mark.parametrize(("command", "error"), BAD_VALUES, ids=[c for c, _ in BAD_VALUES])
def test_a_bad_flag_value_is_argparses_usage_error_before_anything_runs(
    files, tmp_path, capsys, command, error
):
    out = tmp_path / "out"
    argv = [a.format(out=out, **{"1d": files / "1d", "2d": files / "2d"}) for a in command.split()]
    assert usage_error(argv, capsys) == f"handeye {argv[0]}: error: argument {error}"
    assert not out.exists()


# -- settings, database, Redis ------------------------------------------------------------------


def run_cli(argv: list[str], tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    """``python -m handeye argv`` with a service of its own under tmp_path (no other HANDEYE_*)."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("HANDEYE_")}
    env = {
        "HANDEYE_DATA_DIR": str(tmp_path / "data"),
        "HANDEYE_DATABASE_URL": f"sqlite:///{tmp_path / 'handeye.sqlite3'}",
        **env,
    }
    return subprocess.run(
        [sys.executable, "-m", "handeye", *argv],
        cwd=REPO,
        env=base | env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.slow
def test_db_upgrade_to_an_unknown_revision_is_one_line(tmp_path):
    proc = run_cli(["db", "upgrade", "nosuchrev"], tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [
        "handeye: db upgrade: Can't locate revision identified by 'nosuchrev'"
    ]


@pytest.mark.slow
def test_a_bad_setting_is_named_by_its_variable_not_called_a_spec(tmp_path):
    proc = run_cli(["db", "upgrade"], tmp_path, HANDEYE_SQLITE_BUSY_TIMEOUT_S="abc")
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [
        "handeye: invalid setting HANDEYE_SQLITE_BUSY_TIMEOUT_S: Input should be a valid number, "
        "unable to parse string as a number"
    ]


@pytest.mark.slow
def test_a_malformed_redis_url_is_named_at_start_up_without_its_password(tmp_path):
    """Issue 24, 9: it was accepted, and /healthz then answered 500."""
    proc = run_cli(["serve", "--port", "1"], tmp_path, HANDEYE_REDIS_URL="redis://:s3cret@localhost:bad/0")
    assert proc.returncode == 2 and "s3cret" not in proc.stderr
    assert proc.stderr.splitlines() == [
        "handeye: invalid setting HANDEYE_REDIS_URL: Value error, not a Redis URL (Port could not be "
        "cast to integer value as 'bad'), e.g. redis://127.0.0.1:6379/0"
    ]


@pytest.mark.slow
def test_a_worker_that_cannot_reach_redis_ends_with_one_line(tmp_path):
    port = free_port()  # nothing listens there
    proc = run_cli(["worker", "--burst"], tmp_path, HANDEYE_REDIS_URL=f"redis://127.0.0.1:{port}/0")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    last = proc.stderr.splitlines()[-1]  # after the worker's own JSON log lines
    assert last.startswith("handeye: worker: Error 111 connecting to 127.0.0.1") and str(port) in last


# -- the cell's files: one line naming the file and the field (issue 35, 7) ----------------------

OPENCV_INTRINSICS = """%YAML:1.0
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 600., 0., 320., 0., {fy}, 240., 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
"""
NO_API = "http://127.0.0.1:9"  # nothing listens: a file's error must come before the service is asked


def cell_commands(flag: str, file: Path, tmp: Path) -> dict[str, list[str]]:
    """The commands that read ``file`` as ``flag`` (--intrinsics, --markers) before their work."""
    camera = ["--camera", "opencv:0", flag, str(file)]
    return {
        "vision check": ["vision", "check", *camera, "--out", str(tmp / "x.png")],
        "drive": ["drive", "--api", NO_API, "--model", "m", *camera, "--quiet"],
    }


def with_markers(argv: list[str], files: Path) -> list[str]:
    """``argv`` with a good --markers file (a real camera needs one), unless it names its own."""
    return argv if "--markers" in argv else [*argv, "--markers", str(files / "markers.yaml")]


@pytest.fixture(scope="module")
def cell_files(files) -> Path:
    (files / "markers.yaml").write_text("target: {id: 0, side_m: 0.06}\ntool: {id: 1, side_m: 0.06}\n")
    (files / "markers-syntax.yaml").write_text(
        "target: {id: 0, side_m: 0.06\ntool: {id: 1, side_m: 0.06}\n"  # the flow mapping is not closed
    )
    (files / "markers-types.yaml").write_text(
        "target: [{id: 0, side_m: 0.06}, {id: 2, side_m: 0.06, offset_m: [0, a, 0]}]\n"
        "tool: {id: 1, side_m: a}\n"
    )
    (files / "intrinsics-letter.yaml").write_text(OPENCV_INTRINSICS.format(fy="a"))
    (files / "intrinsics-nan.yaml").write_text(OPENCV_INTRINSICS.format(fy=".Nan"))
    (files / "kinematics-types.yaml").write_text(
        "kinematics:\n  shoulder: {x: a, y: 0, z: 0.1273, roll: 0, pitch: 0, yaw: 0}\n  upper_arm: [1, 2]\n"
    )
    (files / "calibration.conf").write_text(
        "[mounting]\ndelta_theta = [0, 0, 0, 0, 0, 0]\ndelta_a = [0, a, 0, 0, 0, 0]\n"
        "delta_d = [0, 0, 0, 0, 0, 0]\ndelta_alpha = [0, 0, 0, 0, 0, 0]\n"
    )
    return files


INTRINSICS = {  # what each file's line says after its name
    "intrinsics-letter.yaml": "camera_matrix.data[4] must be a number, got 'a'",
    # OpenCV writes a NaN as .Nan (YAML reads a string): read as the NaN it is, refused as one
    "intrinsics-nan.yaml": "camera_matrix must be 3x3 finite numbers, got [[600.0, 0.0, 320.0], [0.0, nan,",
}


@pytest.mark.parametrize("command", ["vision check", "drive"])
@pytest.mark.parametrize("name", list(INTRINSICS))
def test_an_intrinsics_file_with_a_non_number_names_the_file_and_the_entry(
    cell_files, tmp_path, capsys, command, name
):
    """It was "could not convert string to float: 'a'", naming neither the file nor the field."""
    file = cell_files / name
    line = one_line(with_markers(cell_commands("--intrinsics", file, tmp_path)[command], cell_files), capsys)
    assert f"{file}: {INTRINSICS[name]}" in line and line.startswith("handeye"), line
    assert not (tmp_path / "x.png").exists()


MARKERS = {
    # It was PyYAML's 5 lines: the context and the problem, each with its mark and a caret.
    "markers-syntax.yaml": " is not YAML: line 2, column 5: expected ',' or '}', but got ':' "
    "(while parsing a flow mapping from line 1, column 9)",
    "markers-types.yaml": ": target[1]: offset_m is a point (3 numbers, m, within 1 m of the marker), "
    "got [0, 'a', 0]",
}


@pytest.mark.parametrize("command", ["vision check", "drive"])
@pytest.mark.parametrize("name", list(MARKERS))
def test_a_bad_markers_file_is_one_line_with_its_line_or_field(cell_files, tmp_path, capsys, command, name):
    file = cell_files / name
    line = one_line(cell_commands("--markers", file, tmp_path)[command], capsys)
    assert f"{file}{MARKERS[name]}" in line, line


KINEMATICS = {
    # It was pydantic's dump: 19 lines, each field's input repeated and a link.
    "kinematics-types.yaml": "kinematics.shoulder.x: Input should be a valid number; kinematics.upper_arm: "
    "Input should be a valid dictionary or instance of YamlJoint; kinematics.forearm: Field required; "
    "kinematics.wrist_1: Field required (and 2 more)",
    "calibration.conf": "calibration.conf's [mounting] delta_a must be a list of numbers, [v1, ..., v6], "
    "got '[0, a, 0, 0, 0, 0]'",
}


@pytest.mark.parametrize("name", list(KINEMATICS))
def test_a_kinematics_file_of_wrong_types_is_one_line_naming_the_fields(cell_files, capsys, name):
    file = cell_files / name
    assert one_line(["kinematics", str(file)], capsys) == f"handeye: {file}: {KINEMATICS[name]}"
    line = one_line(["drive", "--api", NO_API, "--model", "m", "--kinematics", str(file), "--quiet"], capsys)
    assert line == f"handeye: --kinematics {file}: {KINEMATICS[name]}"


def out_commands(out: Path) -> dict[str, list[str]]:
    """Every command that writes a file at the end of its work (a sighting, a pivot, a fit)."""
    return {
        "vision check": ["vision", "check", "--camera", "rendered", "--out", str(out)],
        "vision tip-offset": ["vision", "tip-offset", "--camera", "rendered", "--out", str(out)],
        "vision intrinsics": ["vision", "intrinsics", "--images", str(REPO / "tests"),
                              "--board", "squares=7x5,square=0.04,marker=0.03", "--out", str(out)],
        "drive --record": ["drive", "--api", NO_API, "--model", "m", "--record", str(out), "--quiet"],
    }  # fmt: skip


def _no_work_expected(*args, **kwargs):
    raise AssertionError("the command started its work before it checked its --out")


@pytest.mark.parametrize("command", list(out_commands(Path())))
def test_an_out_file_in_a_missing_folder_is_named_before_any_work(tmp_path, capsys, monkeypatch, command):
    """It was found after the work: 10 s of sighting for vision check."""
    out = tmp_path / "no-such-folder" / "out.png"
    flag = "--record" if command.startswith("drive") else "--out"
    for work in (
        "handeye.vision_commands._opened_cell",  # a camera's frames: vision check, tip-offset
        "services.vision.charuco.calibrate_intrinsics",
        "services.cell.drive.drive",
    ):
        monkeypatch.setattr(work, _no_work_expected)
    line = one_line(out_commands(out)[command], capsys)
    folder = f"its folder {out.parent} does not exist; expected a file in a folder that exists"
    assert line == f"handeye: {flag} {out}: {folder}"
    assert not out.parent.exists()


def test_a_check_image_opencv_cannot_write_is_named_before_the_sighting(tmp_path, capsys):
    out = tmp_path / "check.txt"
    line = one_line(["vision", "check", "--camera", "rendered", "--out", str(out)], capsys)
    assert line == f"handeye: --out {out}: OpenCV writes no image of this kind; give a .png or .jpg file"


# -- help and version ---------------------------------------------------------------------------


def parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """The parser and every subcommand's, depth first."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from parsers(sub)


def test_help_is_plain_text_and_every_option_has_help_and_its_default():
    all_parsers = list(parsers(build_parser()))
    assert {p.prog for p in all_parsers} >= {"handeye train", "handeye evaluate", "handeye db upgrade"}
    for parser in all_parsers:
        text = " ".join(parser.format_help().split())  # unwrapped
        assert "``" not in text, parser.prog
        for action in parser._actions:
            if isinstance(
                action, argparse._SubParsersAction | argparse._HelpAction | argparse._VersionAction
            ):
                continue
            name = action.option_strings[0] if action.option_strings else action.dest
            assert action.help, f"{parser.prog} {name} has no help"
            if action.default is not None and action.default is not False:
                assert f"(default: {action.default})" in text, f"{parser.prog} {name} shows no default"


def test_train_algorithm_choices_are_the_specs():
    train = next(p for p in parsers(build_parser()) if p.prog == "handeye train")
    (algorithm,) = [a for a in train._actions if "--algorithm" in a.option_strings]
    assert tuple(algorithm.choices or ()) == ALGORITHMS


def test_version_is_the_installed_distributions(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"handeye {metadata.version('handeye-rl')}"


def test_abbreviated_flags_are_not_read_as_others(capsys):
    """argparse would read `--mod x` as `--model x`; a flag is its whole name or refused."""
    with pytest.raises(SystemExit) as exited:
        main(["drive", "--api", "http://127.0.0.1:9", "--mod", "m", "--quiet"])
    assert exited.value.code == 2
    assert "the following arguments are required: --model" in capsys.readouterr().err


def test_kinematics_reads_a_calibration_conf_and_refuses_another_arms(tmp_path):
    conf = tmp_path / "calibration.conf"
    # A real UR10's [mounting] section, as quoted on UR's forum ("Calibrated kinamatics info").
    conf.write_text(
        "[mounting]\n"
        "delta_theta = [ -8.2064240661e-05, -0.103609197138685979, 0.673631891251821102, "
        "-0.57016974724960845, -4.59636351675856217e-05, 9.74999561134540574e-07]\n"
        "delta_a = [ -0.000161187342296687116, 0.00304003843792177708, 0.0916468555721788314, "
        "-9.62964975953143595e-05, -2.97595340762196176e-05, 0]\n"
        "delta_d = [ 0.000505390894843998906, 11.1984514757821039, -92.5270326908668181, "
        "81.3282683520703529, -0.000212852818740727479, -0.000126145560998547346]\n"
        "delta_alpha = [ -0.00032142399895862539, -0.00565024518540147101, -0.00378922621833689211, "
        "-0.00106533274011644252, 0.000999586303470856308, 0]\n"
        "calibration_status = 2 # 0 == notInitialized / 1 == notLinearised / 2 == Linearised\n"
    )
    proc = run_cli(["kinematics", str(conf), "--robot", "ur10"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    assert printed["source"] == "calibration.conf" and printed["deltas"]["delta_d"][1] == 11.1984514757821039
    assert "the UR10's flange within 5.06 mm of its nominal DH's" in proc.stderr
    proc = run_cli(["kinematics", str(conf), "--robot", "ur5"], tmp_path)
    assert proc.returncode == 2 and "from the nominal UR5's" in proc.stderr and "Traceback" not in proc.stderr
