"""The deploy files: compose.yaml parses, has what `up --scale worker=4` and the `postgres` profile
need, every setting can reach the containers from .env and no secret reaches the image, the
Dockerfile installs the dependencies before it copies the code, and every command the stack (and
the Dockerfile, CI and scripts) names exists in this code base. `docker compose config` checks the
file as compose itself reads it, where a Docker Compose v2 binary is installed."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml
from sqlalchemy.engine import make_url

from handeye.cli import build_parser
from services.settings import Settings
from services.spec import JobSpec
from tests.conftest import REPO

# Settings another change is adding to services/settings.py: .env.example may list them (commented,
# with their "off" values) before Settings has them. Once Settings has them this allows nothing.
PENDING_SETTINGS = {
    "HANDEYE_PREDICT_REQUIRES_KEY",
    "HANDEYE_PREDICT_RATE_PER_S",
    "HANDEYE_PREDICT_CONCURRENCY",
}
# Variables compose.yaml interpolates that are not settings of the service.
COMPOSE_ONLY = {"POSTGRES_PASSWORD"}
PG_URL = "postgresql+psycopg2://handeye:${POSTGRES_PASSWORD}@postgres:5432/handeye"


def _compose() -> dict[str, Any]:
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
        assert argv[0] in ("redis-server", "redis-cli", "pg_isready"), f"unknown command {argv}"


def _env_example() -> dict[str, tuple[str, bool]]:
    """NAME -> (value, commented) for each `NAME=value` or `# NAME=value` line of .env.example."""
    found: dict[str, tuple[str, bool]] = {}
    for line in (REPO / ".env.example").read_text().splitlines():
        m = re.fullmatch(r"(#\s*)?([A-Z][A-Z0-9_]*)=(.*)", line.strip())
        if m:
            assert m[2] not in found, f".env.example names {m[2]} twice"
            found[m[2]] = (m[3], m[1] is not None)
    return found


def _setting_names() -> set[str]:
    prefix = Settings.model_config.get("env_prefix", "")
    return {f"{prefix}{name}".upper() for name in Settings.model_fields}


def _setting(field: str, value: Any) -> Any:
    """The setting ``field`` as Settings reads it from ``value`` (and no .env file)."""
    values: dict[str, Any] = {field: value}
    return getattr(Settings(_env_file=None, **values), field)


def _dockerfile() -> list[tuple[str, str]]:
    """The Dockerfile's instructions in order, as (INSTRUCTION, arguments), continuations joined."""
    logical, pending = [], ""
    for line in (REPO / "Dockerfile").read_text().splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        logical.append(pending + line)
        pending = ""
    assert not pending, "the Dockerfile ends inside a continuation"
    out = []
    for line in logical:
        instruction, _, args = line.strip().partition(" ")
        out.append((instruction.upper(), args.strip()))
    return out


def _duration_s(value: str) -> float:
    """A compose duration (`90s`, `12m`, `1h30m`) in seconds."""
    parts = re.findall(r"(\d+(?:\.\d+)?)(ms|us|h|m|s)", value)
    assert parts and "".join(n + u for n, u in parts) == value, f"not a compose duration: {value!r}"
    scale = {"h": 3600.0, "m": 60.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
    return sum(float(n) * scale[u] for n, u in parts)


def test_compose_parses_and_scales():
    compose = _compose()
    services = compose["services"]
    assert set(services) == {"redis", "postgres", "api", "worker"}
    worker = services["worker"]
    # --scale needs no fixed container name and no host port on the scaled service.
    assert "container_name" not in worker and "ports" not in worker
    volume_of = lambda s: {v.split(":")[0] for v in services[s].get("volumes", [])}  # noqa: E731
    assert volume_of("api") == volume_of("worker") == {"data"}
    for name, service in services.items():
        assert "healthcheck" in service, name
        for volume in volume_of(name):
            assert volume in compose["volumes"], (name, volume)  # named volumes, kept by `down`
    assert services["worker"]["depends_on"]["redis"]["condition"] == "service_healthy"
    env = services["api"]["environment"]
    assert env["HANDEYE_REDIS_URL"] == "redis://redis:6379/0" and env["HANDEYE_DATA_DIR"] == "/data"
    assert services["worker"]["environment"] == env
    for key in env:
        assert key in _setting_names(), key


def test_every_command_compose_names_exists():
    for service in _compose()["services"].values():
        if "command" in service:  # postgres runs its image's own
            _check_command(service["command"])
        test = service["healthcheck"]["test"]
        assert test[0] == "CMD"
        _check_command(test[1:])


def test_every_setting_can_be_set_from_dotenv():
    """compose hands .env to the API and the workers (optional: the stack starts without one), and
    .env.example names every setting Settings has (the new ones commented, off)."""
    services = _compose()["services"]
    for name in ("api", "worker"):
        assert services[name]["env_file"] == [{"path": ".env", "required": False}], name

    example = _env_example()
    settings = _setting_names()
    missing = settings - set(example)
    assert not missing, f".env.example lacks {sorted(missing)}"
    listed = {name for name in example if name.startswith("HANDEYE_")}
    unknown = listed - settings - PENDING_SETTINGS
    assert not unknown, f".env.example names {sorted(unknown)}, which services/settings.py does not read"
    for name in PENDING_SETTINGS & listed:
        assert example[name][1], f"{name} is listed before Settings has it: it must stay commented"

    # "each line here is its default": an uncommented line changes nothing when copied to .env.
    prefix = str(Settings.model_config.get("env_prefix", ""))
    for name, (value, commented) in example.items():
        if commented or not name.startswith(prefix):
            continue
        field = name.removeprefix(prefix).lower()
        assert _setting(field, value) == _setting(field, Settings.model_fields[field].default), name


def test_compose_variables_are_documented_in_env_example():
    variables = set(re.findall(r"\$\{([A-Za-z_][A-Za-z0-9_]*)", (REPO / "compose.yaml").read_text()))
    assert variables, "compose.yaml interpolates nothing?"
    example = _env_example()
    for name in variables:
        assert name in example, f"compose.yaml reads ${{{name}}}: say what it is in .env.example"
        assert name in _setting_names() | COMPOSE_ONLY, name
    assert example["COMPOSE_PROFILES"] == ("postgres", True)


def test_secrets_stay_out_of_the_image():
    ignored = {line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()}
    assert ".env" in ignored and ".env.*" in ignored
    for instruction, args in _dockerfile():
        if instruction in ("ENV", "ARG"):
            assert not re.search(r"KEY|PASSWORD|SECRET|TOKEN|DATABASE_URL", args), args
    compose = _compose()
    assert compose["services"]["postgres"]["environment"]["POSTGRES_PASSWORD"] == "${POSTGRES_PASSWORD:-}"
    assert compose["services"]["api"]["environment"]["HANDEYE_API_KEY"] == "${HANDEYE_API_KEY:-}"


def test_dockerfile_installs_cpu_torch_then_the_project():
    text = (REPO / "Dockerfile").read_text()
    steps = _dockerfile()
    # The base and torch's index are build arguments (CI builds from a local Debian, with its own
    # torch wheel: scripts/ci_docker.sh); their defaults are what a user's build uses.
    assert text.startswith("#")
    assert steps[:2] == [("ARG", "BASE_IMAGE=python:3.11-slim"), ("FROM", "${BASE_IMAGE}")]
    assert ("ARG", "TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu") in steps
    torch_at = text.index('pip install torch==2.13.0 --index-url "$TORCH_INDEX_URL"')
    assert torch_at < text.index("pip install --no-deps --no-build-isolation -e .")
    # Whatever python3 the base has, `python`, `pip` and `handeye` are a venv's, first on PATH.
    assert ("RUN", "python3 -m venv /opt/venv") in steps
    env = next(args for ins, args in steps if ins == "ENV")
    assert "PATH=/opt/venv/bin:$PATH" in env.split()
    cmd = text[text.index("CMD [") + 4 :].strip()
    _check_command(yaml.safe_load(cmd))


def test_dockerfile_installs_the_dependencies_before_it_copies_the_code():
    """A code change rebuilds only the layers after `COPY . .`: the dependencies are installed from
    pyproject.toml alone before it, and the install after it adds no dependency."""
    steps = _dockerfile()
    copies = [i for i, (ins, _) in enumerate(steps) if ins in ("COPY", "ADD")]
    code_at = next(i for i in copies if steps[i][1].split()[0] == ".")
    assert steps[code_at] == ("COPY", ". ."), "one COPY of the whole context"
    early = [steps[i][1] for i in copies if i < code_at]
    assert early == ["pyproject.toml ./"], f"only pyproject.toml before the code: {early}"
    installs = [i for i, (ins, args) in enumerate(steps) if ins == "RUN" and "pip install" in args]
    deps_at = [i for i in installs if copies[0] < i < code_at]
    assert len(deps_at) == 1, "one RUN installs the dependencies, between the two COPYs"
    deps_run = steps[deps_at[0]][1]
    assert "pyproject.toml" in deps_run and "pip install -r" in deps_run
    after = [steps[i][1] for i in installs if i > code_at]
    assert len(after) == 1 and "--no-deps" in after[0], after

    # The RUN's own Python, run on the real pyproject.toml, lists exactly what the project needs.
    words = shlex.split(deps_run)
    code = words[words.index("-c") + 1]
    printed = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split("\n")
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    wanted = pyproject["build-system"]["requires"] + pyproject["project"]["dependencies"]
    assert [line for line in printed if line] == wanted


def test_worker_grace_period_covers_a_job_of_the_default_budget():
    """docs/operations.md, "Stopping": on SIGTERM a worker finishes its job (RQ's warm shutdown),
    then its process exits up to 60 s later. The grace period before compose's SIGKILL holds a job
    of the default budget, its evaluation, recording and calibration (measured about 10 s; 60 allowed)
    and that exit."""
    worker = _compose()["services"]["worker"]
    grace = _duration_s(worker["stop_grace_period"])
    assert grace >= JobSpec().budget.max_seconds + 60 + 60, grace
    # Exec form: SIGTERM goes to the worker itself, not to a shell that would not pass it on.
    assert isinstance(worker["command"], list)


def test_postgres_profile():
    compose = _compose()
    services = compose["services"]
    pg = services["postgres"]
    assert pg["image"].startswith("postgres:") and pg["profiles"] == ["postgres"]
    assert "ports" not in pg  # reached on the compose network only
    assert pg["healthcheck"]["test"][:2] == ["CMD", "pg_isready"]
    (volume,) = pg["volumes"]
    assert volume.split(":") == ["postgres", "/var/lib/postgresql/data"] and "postgres" in compose["volumes"]
    assert pg["environment"]["POSTGRES_USER"] == "handeye" == pg["environment"]["POSTGRES_DB"]
    for name in ("api", "worker"):
        # Waited for when the profile is on, ignored when it is off.
        assert services[name]["depends_on"]["postgres"] == {"condition": "service_healthy", "required": False}
    url = services["api"]["environment"]["HANDEYE_DATABASE_URL"]
    assert url == "${HANDEYE_DATABASE_URL:-${POSTGRES_PASSWORD:+" + PG_URL + "}}"
    # The URL names a driver the image installs.
    dialect = make_url(PG_URL.replace("${POSTGRES_PASSWORD}", "pw")).get_dialect()
    assert dialect.driver == "psycopg2" and importlib.util.find_spec("psycopg2") is not None
    dependencies = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(d.startswith("psycopg2") for d in dependencies)


def _compose_binary() -> list[str] | None:
    """`docker compose` (the plugin) or a v2 `docker-compose`; None if neither is installed."""
    candidates = [["docker", "compose"], ["docker-compose"]]
    for argv in candidates:
        if shutil.which(argv[0]) is None:
            continue
        r = subprocess.run([*argv, "version", "--short"], capture_output=True, text=True)
        if r.returncode == 0 and r.stdout.strip().lstrip("v").startswith("2."):
            return argv
    return None


def test_docker_compose_config_accepts_it_with_and_without_the_profile(tmp_path: Path):
    compose = _compose_binary()
    if compose is None:
        pytest.skip("no Docker Compose v2 binary (docker compose / docker-compose) installed")
    version = subprocess.run([*compose, "version", "--short"], capture_output=True, text=True).stdout
    major_minor = tuple(int(n) for n in version.strip().lstrip("v").split(".")[:2])
    assert major_minor >= (2, 24), f"Docker Compose 2.24+ needed (env_file's required), not {version}"
    # A project directory of its own: a developer's .env and shell variables change nothing here.
    for name in ("compose.yaml", "Dockerfile"):
        shutil.copy(REPO / name, tmp_path / name)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HANDEYE_", "POSTGRES_", "COMPOSE_"))}

    def config(*args: str) -> dict[str, Any]:
        run = [*compose, "--file", str(tmp_path / "compose.yaml"), *args, "config"]
        quiet = subprocess.run([*run, "-q"], cwd=tmp_path, env=env, capture_output=True, text=True)
        assert quiet.returncode == 0, quiet.stderr
        out = subprocess.run([*run, "--format=json"], cwd=tmp_path, env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    # No .env, no profile: the SQLite stack.
    plain = config()
    assert set(plain["services"]) == {"redis", "api", "worker"}
    assert plain["services"]["api"]["environment"]["HANDEYE_DATABASE_URL"] == ""

    # A .env: its settings reach both, compose.yaml's own paths win, the profile brings PostgreSQL.
    (tmp_path / ".env").write_text(
        "POSTGRES_PASSWORD=pw123\nHANDEYE_MAX_QUEUED_JOBS=7\nHANDEYE_DATA_DIR=./elsewhere\n"
    )
    profiled = config("--profile", "postgres")
    assert set(profiled["services"]) == {"redis", "postgres", "api", "worker"}
    for name in ("api", "worker"):
        env_of = profiled["services"][name]["environment"]
        assert env_of["HANDEYE_MAX_QUEUED_JOBS"] == "7" and env_of["HANDEYE_DATA_DIR"] == "/data"
        assert env_of["HANDEYE_DATABASE_URL"] == PG_URL.replace("${POSTGRES_PASSWORD}", "pw123")
    assert profiled["services"]["postgres"]["environment"]["POSTGRES_PASSWORD"] == "pw123"

    # The profile through .env (COMPOSE_PROFILES), as docs/operations.md recommends.
    (tmp_path / ".env").write_text("COMPOSE_PROFILES=postgres\nPOSTGRES_PASSWORD=pw123\n")
    assert "postgres" in config()["services"]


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


def _ci_compose() -> dict[str, Any]:
    """.ci/compose.yaml with .ci/compose.postgres.yaml merged in, as docker-compose 1.29 merges
    an override: mappings (environment, depends_on) key by key, anything else replaced."""
    merged = yaml.safe_load((REPO / ".ci/compose.yaml").read_text())
    override = yaml.safe_load((REPO / ".ci/compose.postgres.yaml").read_text())
    for name, service in override["services"].items():
        base = merged["services"].setdefault(name, {})
        for key, value in service.items():
            base[key] = {**base.get(key, {}), **value} if isinstance(value, dict) else value
    merged["volumes"].update(override["volumes"])
    return merged


def test_ci_compose_files_are_compose_yaml():
    """CI runs the stack with docker-compose 1.29 from .ci/ (scripts/ci_docker.sh): the same
    services, commands, health checks, volumes, dependencies, grace periods and settings as
    compose.yaml. What may differ is what 1.29 cannot read, and where the images come from."""
    user, ci = _compose(), _ci_compose()
    assert set(ci["services"]) == set(user["services"]) and set(ci["volumes"]) == set(user["volumes"])
    allowed = {"build", "image", "ports", "env_file", "environment", "depends_on"}
    for name, theirs in user["services"].items():
        ours = ci["services"][name]
        for key in set(theirs) | set(ours):
            if key not in allowed:
                assert ours.get(key) == theirs.get(key), (name, key)
        # The conditions without 1.29's unknown `required: false`: in CI postgres is in the stack
        # only with the postgres profile's file.
        strip = lambda deps: {d: {"condition": c["condition"]} for d, c in deps.items()}  # noqa: E731
        assert strip(ours.get("depends_on", {})) == strip(theirs.get("depends_on", {})), name
        assert set(ours.get("environment", {})) == set(theirs.get("environment", {})), name
        for variable, value in theirs.get("environment", {}).items():
            if variable != "HANDEYE_DATABASE_URL":  # 1.29 has no ${A:-${B:+...}}: spelled out
                assert ours["environment"][variable] == value, (name, variable)
        assert ("ports" in ours) == ("ports" in theirs), name
        assert [p.rsplit(":", 1)[1] for p in ours.get("ports", [])] == [
            p.rsplit(":", 1)[1] for p in theirs.get("ports", [])
        ], name
    for name in ("api", "worker"):
        # With the profile's file, the URL compose.yaml builds from POSTGRES_PASSWORD.
        assert ci["services"][name]["environment"]["HANDEYE_DATABASE_URL"] == PG_URL
    assert ci["services"]["api"]["image"] == ci["services"]["worker"]["image"]
    # An init as PID 1 passes a SIGTERM on even while Python starts (docs/operations.md, "Stopping").
    assert user["services"]["api"]["init"] is True and user["services"]["worker"]["init"] is True


def test_ci_docker_scripts_are_executable_and_parse():
    for script in (
        "scripts/ci_docker.sh",
        "scripts/make_base_image.sh",
        ".ci/docker/redis-entrypoint.sh",
        ".ci/docker/postgres-entrypoint.sh",
    ):
        path = REPO / script
        assert os.access(path, os.X_OK), script
        subprocess.run(["bash", "-n", str(path)], check=True)
    # CI runs the Docker step after the service walkthrough.
    run = (REPO / ".ci/run").read_text().split()
    assert run.index("scripts/ci_docker.sh") > run.index("scripts/ci_walkthrough.sh")


def test_scripts_are_executable_and_parse():
    for script in ("scripts/walkthrough.sh", "scripts/serve.sh"):
        path = REPO / script
        assert os.access(path, os.X_OK), script
        subprocess.run(["bash", "-n", str(path)], check=True)
