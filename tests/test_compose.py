"""The deploy files: compose.yaml parses, has what `up --scale worker=4` needs, and every command
it (and the Dockerfile, CI and scripts) names exists in this code base."""

from __future__ import annotations

import importlib.util
import os
import shlex
import subprocess

import yaml

from handeye.cli import build_parser
from services.settings import Settings
from tests.conftest import REPO


def _compose() -> dict:
    return yaml.safe_load((REPO / "compose.yaml").read_text())


def _check_command(argv: list[str]) -> None:
    """A command the stack runs: a `handeye` subcommand the CLI parses, or an importable module."""
    if argv[0] == "handeye":
        build_parser().parse_args(argv[1:])
    elif argv[:2] == ["python", "-m"]:
        assert importlib.util.find_spec(argv[2]) is not None, argv
        if argv[2] == "worker":
            assert importlib.util.find_spec("worker.__main__") is not None
    elif argv[0] == "python" and argv[1] == "-c":
        compile(argv[2], "<healthcheck>", "exec")
    else:
        assert argv[0] in ("redis-server", "redis-cli"), f"unknown command {argv}"


def test_compose_parses_and_scales():
    compose = _compose()
    services = compose["services"]
    assert set(services) == {"redis", "api", "worker"}
    worker = services["worker"]
    # --scale needs no fixed container name and no host port on the scaled service.
    assert "container_name" not in worker and "ports" not in worker
    volume_of = lambda s: {v.split(":")[0] for v in services[s].get("volumes", [])}  # noqa: E731
    assert volume_of("api") == volume_of("worker") == {"data"}
    assert "data" in compose["volumes"]
    for name, service in services.items():
        assert "healthcheck" in service, name
    assert services["worker"]["depends_on"]["redis"]["condition"] == "service_healthy"
    env = services["api"]["environment"]
    assert env["HANDEYE_REDIS_URL"] == "redis://redis:6379/0" and env["HANDEYE_DATA_DIR"] == "/data"
    for key in env:
        field = key.removeprefix("HANDEYE_").lower()
        assert field in Settings.model_fields, key


def test_every_command_compose_names_exists():
    for service in _compose()["services"].values():
        _check_command(service["command"])
        test = service["healthcheck"]["test"]
        assert test[0] == "CMD"
        _check_command(test[1:])


def test_dockerfile_installs_cpu_torch_then_the_project():
    text = (REPO / "Dockerfile").read_text()
    assert text.startswith("#") and "FROM python:3.11-slim" in text
    torch_at = text.index("pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu")
    assert torch_at < text.index("pip install -e .")
    cmd = text[text.index("CMD [") + 4 :].strip()
    _check_command(yaml.safe_load(cmd))


def test_ci_builds_brings_up_walks_through_and_tests():
    ci = yaml.safe_load((REPO / ".github/workflows/ci.yml").read_text())
    runs = [step.get("run", "") for job in ci["jobs"].values() for step in job["steps"]]
    joined = "\n".join(runs)
    for needle in ("docker compose build", "docker compose up", "scripts/walkthrough.sh", "pytest"):
        assert needle in joined, needle
    for line in joined.splitlines():
        words = shlex.split(line) if line.strip().startswith("docker compose exec") else []
        if words:
            _check_command(words[words.index("api") + 1 :])


def test_scripts_are_executable_and_parse():
    for script in ("scripts/walkthrough.sh", "scripts/serve.sh"):
        path = REPO / script
        assert os.access(path, os.X_OK), script
        subprocess.run(["bash", "-n", str(path)], check=True)
