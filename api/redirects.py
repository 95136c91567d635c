"""Trailing-slash redirects that stay on this server.

Starlette answers ``GET /jobs/`` with a 307 to ``/jobs``, building an absolute ``Location`` from the
request's ``Host`` header, which the client sets: a forged Host would send a client (or a cache in
front of the service) elsewhere. The path and query alone, a relative reference (RFC 9110 allows
one), reach the same resource on the server the client asked.
"""

from __future__ import annotations

from urllib.parse import urlsplit, urlunsplit

from starlette.types import ASGIApp, Message, Receive, Scope, Send


class RelativeRedirects:
    """Rewrites the ``Location`` of every 307 and 308 to its path and query."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_relative(message: Message) -> None:
            if message["type"] == "http.response.start" and message["status"] in (307, 308):
                message = {
                    **message,
                    "headers": [(k, _relative(v) if k == b"location" else v) for k, v in message["headers"]],
                }
            await send(message)

        await self.app(scope, receive, send_relative)


def _relative(location: bytes) -> bytes:
    parts = urlsplit(location.decode("latin-1"))
    return urlunsplit(("", "", parts.path or "/", parts.query, "")).encode("latin-1")
