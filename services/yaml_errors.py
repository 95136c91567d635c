"""A YAML syntax error as one line: where it is (line and column, 1-based) and what is wrong.

PyYAML's own text is several lines (the context, the problem, each with its mark and a snippet
with a caret), which a command's one-line error cannot carry; the file's readers (intrinsics,
marker setup, tip offsets, an arm's kinematics) prefix it with the file's name."""

from __future__ import annotations

import yaml


def yaml_problem(exc: yaml.YAMLError) -> str:
    """``exc`` in one line, e.g. "line 3, column 5: expected ',' or '}', but got ':' (while parsing
    a flow mapping from line 2, column 9)"."""
    if not isinstance(exc, yaml.MarkedYAMLError):
        return " ".join(str(exc).split())
    where = _at(exc.problem_mark) or _at(exc.context_mark)
    problem = " ".join((exc.problem or "not YAML").split())
    context = ""
    if exc.context:
        since = _at(exc.context_mark)
        context = f" ({' '.join(exc.context.split())}" + (f" from {since}" if since else "") + ")"
    return f"{where + ': ' if where else ''}{problem}{context}"


def _at(mark: yaml.Mark | None) -> str:
    return "" if mark is None else f"line {mark.line + 1}, column {mark.column + 1}"
