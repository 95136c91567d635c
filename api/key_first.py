"""The API key checked from the request's headers before a byte of its body is read.

``require_api_key`` (api/deps.py) runs as a route dependency, and FastAPI reads and parses the body
before it solves a route's dependencies: without a key, invalid UTF-8 got a 400, malformed JSON a
422, and 10 MB were parsed before their 401. This pure ASGI middleware answers a missing or wrong
key with the same 401 at once, leaving the body unread (``Connection: close``), on every operation
the OpenAPI says needs the key (its ``security``): the schema clients read is the rule enforced,
router-level guards (``/predict`` and ``/act`` with HANDEYE_PREDICT_REQUIRES_KEY) included. The
dependency stays, for the schema and as the check of last resort.
"""

from __future__ import annotations

import re

from fastapi import FastAPI
from starlette.responses import JSONResponse
from starlette.routing import compile_path
from starlette.types import ASGIApp, Receive, Scope, Send

from api.deps import key_problem
from services.settings import Settings


def keyed_operations(api: FastAPI) -> list[tuple[str, re.Pattern[str]]]:
    """(method, path regex) of every operation whose OpenAPI declares the API key."""
    found = []
    for path, operations in api.openapi()["paths"].items():
        regex = compile_path(path)[0]
        found += [(method.upper(), regex) for method, op in operations.items() if op.get("security")]
    return found


class KeyBeforeBody:
    """401 before the body for every operation of ``api`` that declares the API key."""

    def __init__(self, app: ASGIApp, api: FastAPI, settings: Settings) -> None:
        self.app, self.api, self.settings = app, api, settings
        self._keyed: list[tuple[str, re.Pattern[str]]] | None = None

    def keyed(self, scope: Scope) -> bool:
        if self._keyed is None:  # the routers are all included by the first request
            self._keyed = keyed_operations(self.api)
        method, path = scope["method"], scope["path"]
        return any(method == m and regex.match(path) for m, regex in self._keyed)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self.settings.api_key is None or not self.keyed(scope):
            await self.app(scope, receive, send)
            return
        header = next((v for k, v in scope["headers"] if k == b"x-api-key"), None)
        problem = key_problem(self.settings, None if header is None else header.decode("latin-1"))
        if problem is None:
            await self.app(scope, receive, send)
            return
        response = JSONResponse({"detail": problem}, status_code=401, headers={"Connection": "close"})
        await response(scope, receive, send)
