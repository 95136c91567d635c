"""The wheel, installed in a fresh venv outside the repository, migrates, serves and runs a job.

The wheel is built from this tree (``pip wheel --no-deps --no-build-isolation``: no network) and
installed with ``--no-deps`` into a new venv; the dependencies come from this test's own
environment through a ``.pth`` line (a path, so the editable install's hook there is not run and
the repository stays out of ``sys.path``). Every command runs from a directory outside the tree.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import REPO, free_port, service_env, wait_for_status

pytestmark = pytest.mark.slow
_NOT_SHIPPED = (".venv", ".git", "build", "*.egg-info", "__pycache__", ".*_cache", "data", "runs")


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The fresh venv's python, with the wheel installed."""
    root = tmp_path_factory.mktemp("wheel")
    # Built from a copy: setuptools writes build/ and egg-info beside the sources it builds.
    source = root / "source"
    shutil.copytree(REPO, source, symlinks=True, ignore=shutil.ignore_patterns(*_NOT_SHIPPED))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(root),
            str(source),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = root.glob("handeye_rl-*.whl")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    (Path(site) / "test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(python),
            "install",
            "--no-deps",
            "--no-index",
            "-q",
            str(wheel),
        ],
        check=True,
        capture_output=True,
    )
    return python


def run(python: Path, cwd: Path, env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(python), *args], cwd=cwd, env={**os.environ, **env}, capture_output=True, text=True, timeout=300
    )


def test_the_installed_package_is_the_wheels_not_the_trees(installed, tmp_path):
    code = "import services.registry.migrate as m; print(m.__file__); print(m.MIGRATIONS_DIR)"
    where = run(installed, tmp_path, {}, "-c", code)
    assert where.returncode == 0, where.stderr
    module, migrations = where.stdout.split()
    for path in (module, migrations):
        assert not path.startswith(str(REPO)) and "site-packages" in path, where.stdout
    assert (Path(migrations) / "versions" / "0003_calibrations.py").is_file()


def test_the_wheel_migrates_serves_and_runs_a_job(installed, tmp_path, queue_name):
    env = service_env(tmp_path / "data", "", queue_name)
    handeye = installed.parent / "handeye"
    upgrade = subprocess.run([str(handeye), "db", "upgrade"], cwd=tmp_path, env={**os.environ, **env},
                             capture_output=True, text=True, timeout=300)  # fmt: skip
    assert upgrade.returncode == 0, upgrade.stdout + upgrade.stderr
    port = free_port()
    logs = tmp_path / "logs"
    logs.mkdir()
    api = subprocess.Popen([str(handeye), "serve", "--port", str(port)], cwd=tmp_path,
                           env={**os.environ, **env}, stdout=open(logs / "api.log", "w"),
                           stderr=subprocess.STDOUT)  # fmt: skip
    worker = subprocess.Popen([str(installed), "-m", "worker"], cwd=tmp_path, env={**os.environ, **env},
                              stdout=open(logs / "worker.log", "w"), stderr=subprocess.STDOUT)  # fmt: skip
    base_url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert api.poll() is None, (logs / "api.log").read_text()
            try:
                health = httpx.get(f"{base_url}/healthz", timeout=2).json()
                if "1 workers" in health["redis"]["detail"]:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, (logs / "api.log").read_text() + (
                logs / "worker.log"
            ).read_text()
            time.sleep(0.3)
        assert "schema revision 0006" in health["database"]["detail"], health
        spec = {"dimension": 1, "sim": "kinematic", "budget": {"max_seconds": 30, "max_episodes": 20000}}
        posted = httpx.post(f"{base_url}/jobs", json=spec, timeout=10)
        assert posted.status_code == 202, posted.text
        job = posted.json()
        done = wait_for_status(base_url, job["id"], {"succeeded", "failed"}, timeout_s=180)
        assert done["status"] == "succeeded", done
        assert httpx.get(f"{base_url}/models/{done['model_id']}", timeout=10).status_code == 200
    finally:
        for proc in (worker, api):
            proc.terminate()
        for proc in (worker, api):
            proc.wait(timeout=30)


def test_the_wheel_says_what_it_is(installed, tmp_path):
    """Its metadata: the license (the file shipped with it), the Python it needs, classifiers."""
    out = run(
        installed,
        tmp_path,
        {},
        "-c",
        "from importlib.metadata import metadata, files; m = metadata('handeye-rl'); "
        "print(m['License-Expression'], m['Requires-Python'], len(m.get_all('Classifier')), "
        "any(f.name == 'LICENSE' for f in files('handeye-rl')))",
    )
    assert out.stdout.split() == ["MIT", ">=3.11", "10", "True"], out.stderr
