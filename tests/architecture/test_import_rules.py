"""What may import what (docs/architecture.md), checked on the source: every ``import`` and
``from ... import`` of a project module, at the top of a file or inside a function, must be one
its package is allowed. A new dependency that points the wrong way fails here, not in review."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("services", "api", "worker", "handeye")

# package -> the project modules (and their submodules) it may import. Lower layers know nothing
# of higher ones; the domain (services) knows nothing of its processes (api, worker, handeye).
ALLOWED: dict[str, set[str]] = {
    "services": set(),  # the package itself; a module no rule below covers may import nothing
    "services.robot": {"services.robot", "services.yaml_errors"},
    "services.task.camera": set(),
    "services.learning.configs": set(),
    "services.spec": {"services.task.camera", "services.learning.configs", "services.robot"},
    "services.settings": set(),
    "services.task": {"services.task", "services.robot", "services.spec"},
    "services.learning": {"services.learning", "services.task", "services.robot", "services.spec"},
    "services.calibration": {
        "services.calibration",
        "services.work_limit",
        "services.yaml_errors",  # a camera driver's transform file (camera_root.py)
        "services.file_values",
        "services.learning",
        "services.task",
        "services.robot",
        "services.spec",
    },
    "services.outputs": {"services.outputs", "services.task", "services.robot", "services.spec"},
    "services.serving": {
        "services.serving",
        "services.lru",
        "services.calibration",
        "services.learning",
        "services.task",
        "services.robot",
        "services.spec",
    },
    "services.lru": set(),
    "services.yaml_errors": set(),
    "services.file_values": set(),
    "services.work_limit": set(),
    "services.registry": {"services.registry", "services.spec", "services.lru"},
    # Alembic's environment is an entry point of its own (the `alembic` command): it reads the URL
    # from the settings, as the command line does.
    "services.registry.migrations": {"services.registry", "services.spec", "services.settings"},
    "services.recipes": {"services.spec"},
    # A trained job's registration: the steps between train(spec) and the registry's succeed.
    "services.registration": {
        "services.calibration",
        "services.learning",
        "services.outputs",
        "services.registry",
        "services.settings",
        "services.spec",
        "services.task",
    },
    # The grid through the queue: the registry's runs, aggregated by the in-process grid's report.
    "services.experiments": {
        "services.experiments",
        "services.registry",
        "services.learning.experiment",
        "services.spec",
    },  # named job specs: data, validated by the spec
    # The robot side talks to the service over HTTP only: no registry, serving or learning.
    # Images in, points out: OpenCV and numpy only, nothing of the robot or the service.
    "services.vision": {"services.vision", "services.yaml_errors", "services.file_values"},
    "services.cell": {
        "services.cell",
        "services.vision",
        "services.outputs.recording",
        "services.outputs.foxglove_messages",  # a session's recording (handeye drive --record)
        "services.outputs.foxglove_schemas",
        "services.calibration.fit",
        "services.calibration.camera_root",  # a RealSense's own frames, for the export's
        "services.task.camera",
        "services.robot",
        "services.spec",  # the arm's own kinematics, read as the service reads them (ArmKinematics)
    },
    "worker": {"worker", "services"},
    "api": {"api", "services", "worker.queue", "worker.reaper"},
    "handeye": {"handeye", "services", "api", "worker"},
}


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _rule_for(module: str) -> tuple[str, set[str]]:
    """The most specific package rule that covers ``module``."""
    owners = [p for p in ALLOWED if module == p or module.startswith(p + ".")]
    assert owners, f"{module} is in no package of ALLOWED: add its rule (and docs/architecture.md)"
    owner = max(owners, key=len)
    return owner, ALLOWED[owner]


def _imports(path: Path) -> list[tuple[int, str]]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # "from services.serving import predict" imports services.serving.predict
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] in PACKAGES]


def _allowed(target: str, allowed: set[str]) -> bool:
    return any(target == a or target.startswith(a + ".") or a.startswith(target + ".") for a in allowed)


def test_every_import_points_the_allowed_way():
    violations = []
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            module = _module_of(path)
            owner, allowed = _rule_for(module)
            for line, target in _imports(path):
                # "from services.task import env" names the package too: judge the module it names.
                if not _allowed(target, allowed):
                    violations.append(
                        f"{path.relative_to(REPO)}:{line}: {module} imports {target} ({owner} may not)"
                    )
    assert not violations, "\n".join(violations)


def test_the_rules_cover_every_package_and_only_real_ones():
    modules = {_module_of(p) for package in PACKAGES for p in (REPO / package).rglob("*.py")}
    for rule in ALLOWED:
        assert any(m == rule or m.startswith(rule + ".") for m in modules), f"no module under {rule}"


def _module_graph() -> dict[str, set[str]]:
    """Project module -> the project modules it imports (anywhere in the file, a function's lazy
    import too: it is a dependency all the same)."""
    paths = {_module_of(p): p for package in PACKAGES for p in (REPO / package).rglob("*.py")}
    graph = {}
    for module, path in paths.items():
        targets = set()
        for _, name in _imports(path):
            while name and name not in paths:  # "from services.learning import ppo" -> ...ppo
                name = name.rpartition(".")[0]
            if name and name != module and not module.startswith(name + "."):  # not its own package
                targets.add(name)
        graph[module] = targets
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every group of modules that import one another, directly or around a circle (the strongly
    connected components of more than one module, by Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while (w := stack.pop()) != v:
                group.append(w)
            if group:
                cycles.append(sorted([v, *group]))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_no_module_imports_itself_around_a_circle():
    """Inside a package too: an interface that imports its implementations (policy -> ppo ->
    policy, once) makes every change to either a change to both."""
    assert import_cycles(_module_graph()) == []


def test_the_cycle_check_finds_a_circle():
    circle = {
        "a.policy": {"a.ppo"},
        "a.ppo": {"a.evaluation"},
        "a.evaluation": {"a.policy"},
        "a.x": {"a.ppo"},
    }
    assert import_cycles(circle) == [["a.evaluation", "a.policy", "a.ppo"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []
