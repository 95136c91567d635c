"""Error bodies. A 422 lists every bad field as its dotted path, the message and, when the field
has bounds or choices, the allowed range; raw inputs are never echoed (NaN is not even JSON).
A body that is not JSON text is a 422 too (also JSON that Python's parser refuses: an integer of
more than 4,300 digits, nesting past the recursion limit), one that is not text at all a 400.
A database that does not answer is a 503 with Retry-After; anything unforeseen a JSON 500 whose
traceback is in the log, never in the answer."""

from __future__ import annotations

import dataclasses
import logging
import re
import sys
import types
import typing
from collections.abc import Callable, Iterable, Sized
from typing import Any

import annotated_types
from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from api.schemas.common import ErrorOut, FieldError, ValidationErrorOut
from api.schemas.experiments import ExperimentIn
from api.schemas.predict import PredictBatchIn
from services.file_values import SHOWN_CHARS, shown
from services.spec import JobSpec

log = logging.getLogger("handeye.api")

Loc = tuple[str | int, ...]  # where a 422 entry points: ("body", "camera", "noise_mm"), ("query", "k")

_BOUNDS: tuple[tuple[type, str, str], ...] = (
    (annotated_types.Gt, "gt", "<"),
    (annotated_types.Ge, "ge", "<="),
)
_UPPER: tuple[tuple[type, str, str], ...] = (
    (annotated_types.Lt, "lt", "<"),
    (annotated_types.Le, "le", "<="),
)


def _fields(tp: Any) -> dict[str, FieldInfo] | None:
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return tp.model_fields
    if dataclasses.is_dataclass(tp):
        hints = typing.get_type_hints(tp, include_extras=True)
        return {f.name: FieldInfo.from_annotation(hints[f.name]) for f in dataclasses.fields(tp)}
    return None


def _unwrap_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def allowed(model: type, path: Iterable[str | int]) -> str | None:
    """The bounds or choices of the field at ``path`` in ``model`` (e.g. ``1 <= dimension <= 3``)."""
    path = list(path)
    tp: Any = model
    info, name = None, None
    for part in path:
        if isinstance(part, int):
            continue  # an element of a tuple or list: its bounds are the field's own
        fields = _fields(_unwrap_optional(tp))
        if fields is None or part not in fields:
            return None
        info, name = fields[part], part
        tp = info.annotation
    if info is None:
        return None
    inner = _unwrap_optional(info.annotation)
    if path and isinstance(path[-1], int) and typing.get_origin(inner) is list:
        # an element of a list field: its own bounds or choices (a grid's dimensions, seeds)
        info = FieldInfo.from_annotation(typing.get_args(inner)[0])
    if typing.get_origin(_unwrap_optional(info.annotation)) is typing.Literal:
        return f"{name} one of " + ", ".join(repr(c) for c in typing.get_args(info.annotation))
    lower = upper = ""
    for item in info.metadata:
        for kind, attr, op in _BOUNDS:
            if isinstance(item, kind):
                lower = f"{getattr(item, attr)} {op} "
        for kind, attr, op in _UPPER:
            if isinstance(item, kind):
                upper = f" {op} {getattr(item, attr)}"
    return f"{lower}{name}{upper}" if lower or upper else None


def field_errors(errors: Iterable[dict[str, Any]], model: type | None = JobSpec) -> list[FieldError]:
    out = []
    for err in errors:
        loc = list(err.get("loc", ()))
        path = loc[1:] if loc and loc[0] in ("body", "query", "header", "path") else loc
        out.append(
            FieldError(
                field=".".join(str(p) for p in path) or "body",
                msg=err.get("msg", "invalid"),
                type=err.get("type", "value_error"),
                loc=loc,
                # A service limit says its own (configured) bound; a spec field the model's.
                allowed=err.get("allowed")
                or (allowed(model, path) if model is not None and loc[:1] == ["body"] else None),
            )
        )
    return out


def validation_response(errors: list[FieldError]) -> JSONResponse:
    message = "; ".join(
        f"{e.field}: {e.msg}" + (f" (allowed: {e.allowed})" if e.allowed else "") for e in errors
    )
    body = ValidationErrorOut(message=message, detail=errors)
    return JSONResponse(status_code=422, content=body.model_dump(mode="json"))


# The most of a client's string a message quotes: an id is 32 characters; a 10 kB path segment is
# not worth sending back.
QUOTED_CHARS = SHOWN_CHARS


def quoted(value: str, limit: int = QUOTED_CHARS) -> str:
    """``value`` as a message quotes it: its repr, cut to ``limit`` characters with its length said
    (as the CLI's file readers quote a value they refuse: ``services.file_values.shown``)."""
    return shown(value, limit)


def field_error(loc: Loc, msg: str, kind: str = "value_error", bound: str | None = None) -> dict[str, Any]:
    """One entry of a 422's list, in FastAPI's own shape (``loc`` starts with "body", "query" or
    "path"), for a check that a schema cannot make (a service limit, a registry look-up, a refused
    arm); ``bound`` is its ``allowed``, for a bound the schema does not know (a configured limit).
    Only these keys: never the input that was refused."""
    return {"loc": loc, "type": kind, "msg": msg} | ({"allowed": bound} if bound else {})


def invalid(loc: Loc, msg: str, kind: str = "value_error") -> RequestValidationError:
    """A 422 on one field (see :func:`field_error`)."""
    return RequestValidationError([field_error(loc, msg, kind)])


def relocated(
    errors: Iterable[Any], at: Callable[[Loc], Loc], note: str = "", model: type | None = None
) -> RequestValidationError:
    """Another validation's errors (pydantic's or a check's) as this request's: each at ``at`` of
    its location, its message followed by ``note`` (which starts with its own space), with its
    field's bounds in ``model`` when given (else the ``allowed`` it came with)."""
    out = []
    for e in errors:
        path: Loc = tuple(e["loc"])
        bound = allowed(model, [p for p in path if isinstance(p, str | int)]) if model else e.get("allowed")
        out.append(field_error(at(path), e["msg"] + note, e["type"], bound))
    return RequestValidationError(out)


def check_count(field: str, items: Sized, limit: int, what: str, setting: str) -> None:
    """A body list longer than a service setting allows: a 422 on the field naming the setting."""
    if len(items) > limit:
        raise invalid(("body", field), f"at most {limit} {what} ({setting}); got {len(items)}", "too_long")


def unparseable_body(cause: BaseException | None) -> JSONResponse | None:
    """The answer to a body ``json.loads`` failed on with something else than a JSONDecodeError,
    which FastAPI answers with a bare 400 "There was an error parsing the body": bytes that are
    not text (400, as documented), or JSON text Python will not parse (422 like any invalid JSON,
    saying what is wrong and what is allowed). None for any other cause."""
    if isinstance(cause, UnicodeDecodeError):  # before ValueError: it is one
        body = ErrorOut(
            detail=f"the request body could not be decoded as text ({cause.encoding}: {cause.reason} "
            f"at byte {cause.start}); send JSON encoded as UTF-8"
        )
        return JSONResponse(body.model_dump(), status_code=400)
    if isinstance(cause, RecursionError):
        msg = (
            "the JSON nests arrays or objects too deeply to be parsed (Python's parser stops near "
            f"its recursion limit of {sys.getrecursionlimit()} levels); no body of this API nests "
            "more than a few levels"
        )
    elif isinstance(cause, ValueError) and "integer string conversion" in str(cause):
        limit = sys.get_int_max_str_digits()
        digits = re.search(r"value has (\d+) digits", str(cause))
        size = f"{digits[1]} digits" if digits else f"more than {limit} digits"
        msg = (
            f"the JSON holds an integer of {size}; integers may have at most {limit} digits "
            "(Python's limit on converting them), and every integer this API takes is far shorter"
        )
    else:
        return None
    return validation_response([FieldError(field="body", msg=msg, type="json_invalid", loc=["body"])])


def _methods_on(request: Request) -> str:
    methods: set[str] = set()
    for route in request.app.state.api_routes:
        match, _ = route.matches(request.scope)
        if match is not Match.NONE:
            methods |= getattr(route, "methods", None) or set()
    return ", ".join(sorted(methods))


def install(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        # The body's model, for the allowed values of a bad body field (a query's are in its msg).
        model = {"/jobs": JobSpec, "/predict": PredictBatchIn, "/experiments": ExperimentIn}.get(
            request.url.path
        )
        return validation_response(field_errors(exc.errors(), model))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 400 and (unparsed := unparseable_body(exc.__cause__)) is not None:
            return unparsed
        if exc.status_code == 405:
            # Starlette names the methods of the first route on the path only (POST /jobs, not
            # GET too): name every route's on this path.
            exc = StarletteHTTPException(
                405, exc.detail, headers={**(exc.headers or {}), "Allow": _methods_on(request)}
            )
        return await http_exception_handler(request, exc)

    @app.exception_handler(OperationalError)
    async def _database_down(request: Request, exc: OperationalError) -> JSONResponse:
        log.error("database error: %s", exc.orig, extra={"path": request.url.path})
        retry_after_s = request.app.state.settings.retry_after_s
        body = ErrorOut(
            detail=f"the registry database did not answer ({type(exc.orig).__name__}); "
            f"retry in {retry_after_s} s"
        )
        return JSONResponse(body.model_dump(), status_code=503, headers={"Retry-After": str(retry_after_s)})

    @app.exception_handler(Exception)
    async def _unforeseen(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error", extra={"path": request.url.path})
        body = ErrorOut(detail=f"internal error ({type(exc).__name__}); the API log has the traceback")
        return JSONResponse(body.model_dump(), status_code=500)
