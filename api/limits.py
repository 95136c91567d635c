"""The request-body ceiling (``HANDEYE_MAX_BODY_BYTES``), as a pure ASGI middleware.

A body whose Content-Length is over the limit is refused before the app sees the request; a body
sent without one (chunked) is counted as it arrives and refused as soon as it crosses the limit,
so an endless upload never fills the API's memory. Either way the answer is a 413 whose detail
names the limit and its value.
"""

from __future__ import annotations

from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send


def too_large(max_bytes: int, got: str) -> str:
    return (
        f"the request body is {got}; this service accepts at most {max_bytes} bytes (HANDEYE_MAX_BODY_BYTES)"
    )


class BodySizeLimit:
    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(scope, receive, send, too_large(self.max_bytes, f"{int(declared)} bytes"))
            return

        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    # Starlette's HTTPException: FastAPI re-raises it from its body parsing (any
                    # other error there becomes a 400), and its handler turns it into the 413.
                    raise HTTPException(413, too_large(self.max_bytes, f"over {self.max_bytes} bytes"))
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
