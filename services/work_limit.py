"""How long one request's computation may run, and a way to stop it when its client has gone.

The calibration maths runs in a thread of the API, where nothing can stop it from outside: so its
long loops (the robust fit's hypotheses and refits, Gauss-Newton steps, the bootstrap's resamples,
the arm allowance's fits, the plan's candidates) call :func:`checkpoint`, which raises
:class:`WorkStopped` once the request's :class:`WorkLimit` has passed its deadline or been
abandoned. The limit is the calling context's (a ``ContextVar``, set by :func:`limited`), so the
maths keeps its signatures and runs unlimited anywhere else (the CLI, the worker, benchmarks).
A checkpoint costs a context lookup and a clock read: far below one loop iteration.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar


class WorkStopped(Exception):
    """The work was stopped: ``abandoned`` (its client went away) or past its deadline."""

    def __init__(self, limit_s: float, abandoned: bool) -> None:
        why = "its client went away" if abandoned else f"it ran past its limit of {limit_s:g} s"
        super().__init__(f"the computation was stopped: {why}")
        self.limit_s, self.abandoned = limit_s, abandoned


class WorkLimit:
    """A deadline ``limit_s`` seconds from now, and a flag another thread may set (``abandon``)."""

    def __init__(self, limit_s: float) -> None:
        self.limit_s = limit_s
        self.deadline = time.monotonic() + limit_s
        self._abandoned = threading.Event()

    def abandon(self) -> None:
        self._abandoned.set()

    def check(self) -> None:
        if self._abandoned.is_set():
            raise WorkStopped(self.limit_s, abandoned=True)
        if time.monotonic() > self.deadline:
            raise WorkStopped(self.limit_s, abandoned=False)


_current: ContextVar[WorkLimit | None] = ContextVar("work_limit", default=None)


@contextmanager
def limited(limit: WorkLimit) -> Iterator[WorkLimit]:
    """Run the block under ``limit``: every :func:`checkpoint` in it checks it."""
    token = _current.set(limit)
    try:
        yield limit
    finally:
        _current.reset(token)


def checkpoint() -> None:
    """Raise :class:`WorkStopped` if the calling context's limit has passed; nothing without one."""
    limit = _current.get()
    if limit is not None:
        limit.check()
