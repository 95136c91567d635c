"""A clock for the retry tests: no real waiting, no timed assertions."""

from __future__ import annotations


class FakeTime:
    """The clock of a test: ``sleep`` passes time at once, for the client and (``monotonic``)
    for the service's rate limiter, which it stands in for."""

    def __init__(self) -> None:
        self.now_s = 1000.0
        self.slept_s: list[float] = []

    def monotonic(self) -> float:
        return self.now_s

    def time(self) -> float:
        return 1.7e9 + self.now_s

    def sleep(self, seconds: float) -> None:
        self.slept_s.append(seconds)
        self.now_s += seconds
