"""Per-client limits of the serving endpoints (``/predict``, ``POST /models/{id}/act``): a request
rate (``HANDEYE_PREDICT_RATE_PER_S``, a token bucket) and a cap on requests in flight at once
(``HANDEYE_PREDICT_CONCURRENCY``). Each request there runs closed-loop episodes on the API's CPU, so
one client sending many could starve every other one; with these set it gets a 429 instead.

A client is the service's API key when the request carries it in ``X-API-Key``, else the address
the request came from (behind a reverse proxy, run uvicorn with ``--proxy-headers`` and
``--forwarded-allow-ips`` so that is the client's and not the proxy's). Any other ``X-API-Key``
counts as nothing: a client could send a fresh made-up key with every request and never be
limited.

Beyond a limit the answer is a 429 at once (no queue) with ``Retry-After`` (whole seconds, at least
1) and a detail naming the limit and its value. Memory is bounded: a client whose bucket has
refilled and who has nothing in flight is forgotten (its state is then the same as a new client's),
and past ``max_clients`` the least recently seen idle ones are forgotten first.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import threading
import time
from collections import OrderedDict
from collections.abc import AsyncIterator
from dataclasses import dataclass

from fastapi import HTTPException, Request, status

from services.settings import Settings

RATE_SETTING = "HANDEYE_PREDICT_RATE_PER_S"
CONCURRENCY_SETTING = "HANDEYE_PREDICT_CONCURRENCY"
_SWEEP = 16  # clients looked at for forgetting per request


@dataclass
class _Client:
    tokens: float
    updated: float  # monotonic time ``tokens`` was last brought up to date
    in_flight: int = 0


class Refused(Exception):
    """A request over one of the limits: the detail to answer and the seconds to wait."""

    def __init__(self, detail: str, retry_after_s: int) -> None:
        super().__init__(detail)
        self.detail, self.retry_after_s = detail, retry_after_s


class ClientLimits:
    """A token bucket (``rate_per_s`` tokens a second, holding ``max(1, rate_per_s)``) and an
    in-flight count for each client; either limit may be None (off). Thread-safe: one lock around
    a few arithmetic operations."""

    def __init__(
        self,
        rate_per_s: float | None,
        concurrency: int | None,
        api_key: str | None = None,
        max_clients: int = 10_000,
    ) -> None:
        self.rate_per_s = rate_per_s or None
        self.concurrency = concurrency or None
        self.burst = max(1.0, self.rate_per_s or 0.0)
        # A bucket left alone this long is full again: forgetting it changes nothing.
        self._idle_s = self.burst / self.rate_per_s if self.rate_per_s else 0.0
        self._key_digest = None if api_key is None else hashlib.sha256(api_key.encode()).digest()
        self._max_clients = max_clients
        self._clients: OrderedDict[str, _Client] = OrderedDict()
        self._lock = threading.Lock()

    @classmethod
    def from_settings(cls, settings: Settings) -> ClientLimits | None:
        """The limits the settings ask for, or None when both are off."""
        if not settings.predict_rate_per_s and not settings.predict_concurrency:
            return None
        return cls(settings.predict_rate_per_s, settings.predict_concurrency, settings.api_key)

    def client_of(self, request: Request) -> tuple[str, str]:
        """The client's key in the table and how the answer names it."""
        given = request.headers.get("x-api-key")
        if given and self._key_digest is not None:
            if hmac.compare_digest(hashlib.sha256(given.encode()).digest(), self._key_digest):
                return "api-key", "the service's API key"
        host = request.client.host if request.client else "unknown"
        return f"ip:{host}", f"address {host}"

    def acquire(self, client: str, name: str = "this client") -> None:
        """Count one request of ``client`` in, or raise :class:`Refused` (nothing counted)."""
        now = time.monotonic()
        with self._lock:
            self._forget_idle(now)
            state = self._clients.get(client)
            if state is None:
                state = self._clients[client] = _Client(self.burst, now)
            else:
                self._clients.move_to_end(client)
            if self.rate_per_s is not None:
                state.tokens = min(self.burst, state.tokens + (now - state.updated) * self.rate_per_s)
                state.updated = now
            if self.concurrency is not None and state.in_flight >= self.concurrency:
                raise Refused(
                    f"{name} already has {state.in_flight} requests in flight on /predict and /act, "
                    f"the most this service runs at once for one client ({CONCURRENCY_SETTING} = "
                    f"{self.concurrency}); retry when one has been answered",
                    1,
                )
            if self.rate_per_s is not None:
                if state.tokens < 1.0:
                    wait_s = max(1, math.ceil((1.0 - state.tokens) / self.rate_per_s))
                    raise Refused(
                        f"{name} is over the request rate of /predict and /act this service allows "
                        f"one client ({RATE_SETTING} = {self.rate_per_s:g} a second); retry in "
                        f"{wait_s} s",
                        wait_s,
                    )
                state.tokens -= 1.0
            state.in_flight += 1

    def release(self, client: str) -> None:
        """Count one request of ``client`` out (it was answered, or failed)."""
        with self._lock:
            state = self._clients.get(client)
            if state is not None and state.in_flight > 0:
                state.in_flight -= 1

    def in_flight(self, client: str) -> int:
        with self._lock:
            state = self._clients.get(client)
            return 0 if state is None else state.in_flight

    def clients(self) -> int:
        """How many clients are remembered now."""
        with self._lock:
            return len(self._clients)

    def _forget_idle(self, now: float) -> None:
        """Drop, least recently seen first, the clients whose state is a new client's; then, while
        over ``max_clients``, the least recently seen with nothing in flight (hold the lock)."""
        for _ in range(min(_SWEEP, len(self._clients))):  # a few a call: each call adds at most one
            client, state = next(iter(self._clients.items()))
            if state.in_flight:
                self._clients.move_to_end(client)  # busy, so not to forget: look past it
                continue
            if now - state.updated < self._idle_s:
                break  # the rest were seen later still
            del self._clients[client]
        excess = len(self._clients) - self._max_clients + 1  # room for one more
        if excess > 0:
            victims: list[str] = []
            for client, state in self._clients.items():
                if not state.in_flight:
                    victims.append(client)
                    if len(victims) == excess:
                        break
            for client in victims:
                del self._clients[client]

    async def guard(self, request: Request) -> AsyncIterator[None]:
        """The FastAPI dependency: a 429 over a limit, else the request counted in flight until
        it is answered. Async (it runs on the event loop, not in the thread pool), so a refusal
        costs no thread even when every thread is busy."""
        client, name = self.client_of(request)
        try:
            self.acquire(client, name)
        except Refused as exc:
            raise HTTPException(
                status.HTTP_429_TOO_MANY_REQUESTS,
                exc.detail,
                headers={"Retry-After": str(exc.retry_after_s)},
            ) from None
        try:
            yield
        finally:
            self.release(client)
