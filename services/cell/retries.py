"""When :class:`~services.cell.client.HandEyeClient` asks again: the bound on its retries, and
how long a ``Retry-After`` says to wait.

What may be asked again. A 429 or 503 of this service means the request was not processed: the
rate limiter (api/rate_limits.py) refuses before the route runs and counts nothing; a calculation
past ``HANDEYE_REQUEST_WORK_S`` (api/bounded.py) is stopped inside the fit, before anything is
stored; a database that does not answer (api/errors.py) had its transaction rolled back. So every
call, ``POST /calibrations`` too, is retried on them, within the answer's ``Retry-After``.

A connection error is retried once the service has answered this client: before that it is a
wrong URL or a service not started, which waiting does not mend (the first call fails at once, as
it always did); later, a service restarting. A connection that could not be opened (refused or
timed out, no connection free in the pool) sent nothing: every call is retried on it. Any other
transport error (a read timeout, a connection reset while the answer was on its way) may come
after the service did the work: only the calls that store nothing are sent again (every GET, and
POST /act, /predict, /calibrations/plan and /calibrations/{id}/check), never ``POST
/calibrations``.

One case is not covered by the above: a PostgreSQL connection lost during the COMMIT itself
answers 503 although the row may have been written; a retried ``POST /calibrations`` then stores
a second record of the same samples, which nothing refers to (the session goes on with the id it
was answered).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC
from email.utils import parsedate_to_datetime

import httpx

# Transport errors raised before any byte of the request left this machine.
NEVER_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)
RETRIED_STATUSES = (429, 503)


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how long one call is tried: ``attempts`` in all (the first included; 1 never
    retries), sleeping at most ``max_wait_s`` in all between them. A 429 or 503 waits what its
    ``Retry-After`` says (one beyond what is left of ``max_wait_s``, or none at all, is not
    retried); a connection error waits ``backoff_s``, doubled at every retry."""

    attempts: int = 5
    max_wait_s: float = 120.0
    backoff_s: float = 2.0

    def __post_init__(self) -> None:
        if not (isinstance(self.attempts, int) and 1 <= self.attempts <= 100):
            raise ValueError(f"attempts must be an integer 1-100 (1: no retries), got {self.attempts!r}")
        for name, value in (("max_wait_s", self.max_wait_s), ("backoff_s", self.backoff_s)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number of seconds >= 0, got {value}")


def retry_after_s(value: str | None, now_s: float) -> float | None:
    """The seconds a ``Retry-After`` header asks to wait: delay-seconds, or an HTTP-date (RFC 9110
    10.2.3) less ``now_s`` (the wall clock, seconds since the epoch; a date past is 0). None when
    there is no header or it is neither."""
    if value is None:
        return None
    text = value.strip()
    try:
        seconds = float(text)
    except ValueError:
        pass
    else:
        return seconds if math.isfinite(seconds) and seconds >= 0 else None
    try:
        when = parsedate_to_datetime(text)
    except (TypeError, ValueError, IndexError):
        return None
    if when.tzinfo is None:  # "-0000": UTC, by RFC 5322
        when = when.replace(tzinfo=UTC)
    return max(0.0, when.timestamp() - now_s)
