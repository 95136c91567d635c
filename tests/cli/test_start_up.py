"""What ``handeye`` does before a command runs: ``--help`` loads none of the heavy libraries (the
parser builds only the flags of the command it runs, from modules that import nothing heavy), that
laziness changes no command's help, and ``-v``/``-vv`` turn on the library's logging. How long
``--help`` takes is measured in docs/operations.md, not here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from handeye.cli import build_parser
from tests.cli.test_user_errors import parsers

REPO = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "mujoco", "scipy", "cv2")


def _run(*argv: str, code: str | None = None) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-c", code] if code else [sys.executable, "-m", "handeye", *argv]
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("argv", [["--help"], ["export", "--help"], ["kinematics", "--help"]])
def test_help_loads_no_heavy_library(argv):
    loaded = _run(
        code="import json, runpy, sys\n"
        f"sys.argv = ['handeye', *{argv!r}]\n"
        "try:\n"
        "    runpy.run_module('handeye', run_name='__main__')\n"
        "except SystemExit:\n"
        "    pass\n"
        f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})))\n"
    )
    assert loaded.returncode == 0, loaded.stderr
    assert "usage: handeye" in loaded.stdout  # the help was printed, then the list
    assert json.loads(loaded.stdout.splitlines()[-1]) == []


def test_every_commands_help_is_the_same_built_alone_as_in_the_full_parser():
    for full in parsers(build_parser()):
        words = full.prog.split()[1:]
        if not words:
            continue
        (alone,) = [p for p in parsers(build_parser([*words, "--help"])) if p.prog == full.prog]
        assert alone.format_help() == full.format_help(), full.prog


def test_verbose_turns_on_the_librarys_logging(tmp_path):
    record = tmp_path / "calibration.json"
    record.write_text(
        json.dumps(
            {
                "id": "c1",
                "position_m": [-2.1, -0.9, 0.8],
                "quaternion_wxyz": [0.213582, 0.477468, 0.732373, 0.435932],
                "n_inliers": 10,
                "n_samples": 12,
                "residual_rms_mm": 0.5,
                "rotation_sigma_deg": None,
                "translation_sigma_mm": None,
            }
        )
    )
    export = ["export", "--record", str(record)]
    quiet, info, debug = _run(*export), _run("-v", *export), _run("-vv", *export)
    assert quiet.returncode == info.returncode == debug.returncode == 0, debug.stderr
    assert quiet.stdout == info.stdout == debug.stdout  # the output is the same; stderr tells more
    assert quiet.stderr == ""
    assert "INFO handeye.export: calibration c1: base -> camera_color_optical_frame (ros2)" in info.stderr
    assert "INFO handeye.cli: handeye export: exit 0 after" in info.stderr and "DEBUG" not in info.stderr
    assert "DEBUG handeye.cli: handeye export: {'verbose': 2, 'command': 'export'" in debug.stderr
    after = _run("export", "-v", "--record", str(record))
    assert after.returncode == 2 and "unrecognized arguments: -v" in after.stderr  # a flag of handeye's
