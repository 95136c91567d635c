"""The request-body ceiling (``HANDEYE_MAX_BODY_BYTES``; a path may have a larger one of its own),
as a pure ASGI middleware.

A body whose Content-Length is over the limit is refused before the app sees the request; a body
sent without one (chunked) is counted as it arrives and refused as soon as it crosses the limit,
so an endless upload never fills the API's memory. Either way the answer is a 413 whose detail
names the limit and its value.
"""

from __future__ import annotations

from dataclasses import dataclass

from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send


@dataclass(frozen=True)
class Limit:
    max_bytes: int
    setting: str  # what sets it, as the 413 names it


def too_large(limit: Limit, got: str) -> str:
    return (
        f"the request body is {got}; this service accepts at most {limit.max_bytes:,} bytes ({limit.setting})"
    )


class BodySizeLimit:
    """``default`` everywhere but under the path prefixes of ``by_prefix``."""

    def __init__(self, app: ASGIApp, default: Limit, by_prefix: dict[str, Limit] | None = None):
        self.app = app
        self.default = default
        self.by_prefix = by_prefix or {}

    def limit(self, path: str) -> Limit:
        return next((v for k, v in self.by_prefix.items() if path.startswith(k)), self.default)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit(scope["path"])
        declared = dict(scope["headers"]).get(b"content-length", b"")
        if declared.isdigit() and int(declared) > limit.max_bytes:
            await self._refuse(scope, receive, send, too_large(limit, f"{int(declared):,} bytes"))
            return

        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit.max_bytes:
                    # Starlette's HTTPException: FastAPI re-raises it from its body parsing (any
                    # other error there becomes a 400), and its handler turns it into the 413.
                    raise HTTPException(413, too_large(limit, f"over {limit.max_bytes:,} bytes"))
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except HTTPException as exc:  # raised where no exception handler was around to answer it
            if started or exc.status_code != 413:
                raise
            await self._refuse(scope, receive, send, exc.detail)

    @staticmethod
    async def _refuse(scope: Scope, receive: Receive, send: Send, detail: str) -> None:
        # Connection: close, since the rest of the body is left unread on the socket.
        response = JSONResponse({"detail": detail}, status_code=413, headers={"Connection": "close"})
        await response(scope, receive, send)
