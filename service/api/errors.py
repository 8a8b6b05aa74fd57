"""One JSON error shape for every 4xx/5xx answer of the API.

Every error leaves the service as::

    {"status": 404, "code": "not_found", "message": "unknown area 'x'; ...", "details": {...}}

:func:`install_error_handlers` maps the project's exception tree
(:class:`ingest.errors.DeciError` and its subclasses, each carrying its HTTP
status and code), FastAPI's request validation errors and Starlette's HTTP
errors onto that shape. Anything else becomes a bare 500 ``internal_error``
whose traceback goes to the log, never to the client.

Errors the API adds to the tree live here: :class:`PayloadTooLarge`,
:class:`Unauthorized`, :class:`Forbidden`, :class:`NotReady`,
:class:`InvalidParameter`.
"""

from __future__ import annotations

import difflib
import json
import logging
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import JSONResponse, Response

from ingest.errors import DeciError, InputError

log = logging.getLogger(__name__)

_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "invalid_parameter",
    429: "too_many_requests",
    500: "internal_error",
    503: "unavailable",
}


class Unauthorized(DeciError):
    """No API key, or one that is not configured."""

    status = 401
    code = "unauthorized"


class Forbidden(DeciError):
    """Open access (no key configured) is granted to loopback clients only."""

    status = 403
    code = "forbidden"


class PayloadTooLarge(DeciError):
    """A request body over ``api.max_request_bytes``."""

    status = 413
    code = "payload_too_large"


class NotReady(DeciError):
    """The store is unreachable or the live feed is stale (``/readyz``)."""

    status = 503
    code = "not_ready"


class InvalidParameter(InputError):
    """A query, path or header parameter is invalid (422); ``details.parameter`` names it."""

    code = "invalid_parameter"


def invalid_parameter(name: str, message: str, **details: Any) -> InvalidParameter:
    """An :class:`InvalidParameter` naming the query or path parameter ``name``."""
    return InvalidParameter(f"{name}: {message}", details={"parameter": name, **details})


def did_you_mean(word: str, known: Sequence[str]) -> str:
    """``"did you mean 'x'? "`` for the closest of ``known`` (:mod:`difflib`, as the settings' hints), or ``""``."""
    close = difflib.get_close_matches(word, list(known), n=1)
    return f"did you mean {close[0]!r}? " if close else ""


def unknown_parameters(unknown: Sequence[str], known: Sequence[str]) -> InvalidParameter:
    """422 for query parameters a route does not take: names the first, hints the closest, lists the known."""
    first = unknown[0]
    listed = ", ".join(known) if known else "none"
    more = f" (also unknown: {', '.join(unknown[1:])})" if len(unknown) > 1 else ""
    return invalid_parameter(
        first,
        f"unknown query parameter{more}; {did_you_mean(first, known)}this route takes: {listed}",
        unknown=list(unknown),
        known=list(known),
    )


def error_body(status: int, code: str, message: str, details: dict[str, Any] | None = None) -> dict[str, Any]:
    """The one error shape: ``{"status", "code", "message", "details"}``."""
    return {"status": int(status), "code": code, "message": message, "details": details or {}}


def error_bytes(status: int, code: str, message: str, details: dict[str, Any] | None = None) -> bytes:
    """:func:`error_body` encoded, for the ASGI middlewares that answer before routing."""
    return json.dumps(error_body(status, code, message, details), default=str).encode()


def error_response(
    status: int,
    code: str,
    message: str,
    details: dict[str, Any] | None = None,
    headers: dict[str, str] | None = None,
) -> Response:
    return JSONResponse(error_body(status, code, message, details), status_code=status, headers=headers)


def _jsonable(value: Any) -> Any:
    """Validation error contexts may hold exceptions or other objects: make them JSON."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)


async def _deci_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, DeciError)
    status = exc.status if 400 <= exc.status <= 599 else 500
    if status >= 500 and not isinstance(exc, NotReady):
        log.error("%s %s: %s", request.method, request.url.path, exc.message)
    headers = {"WWW-Authenticate": "Bearer"} if isinstance(exc, Unauthorized) else None
    return error_response(status, exc.code, exc.message, _jsonable(exc.details), headers)


async def _validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    errors = [
        {"loc": [str(p) for p in err.get("loc", ())], "msg": str(err.get("msg", "")), "type": err.get("type", "")}
        for err in exc.errors()
    ]
    names = [e["loc"][-1] for e in errors if len(e["loc"]) > 1 and e["loc"][0] in ("query", "path", "header")]
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    name = names[0] if names else ".".join(first["loc"]) or "request"
    message = f"{name}: {first['msg']}"
    details: dict[str, Any] = {"parameter": name, "errors": errors}
    return error_response(422, "invalid_parameter", message, details)


async def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    code = _HTTP_CODES.get(exc.status_code, "http_error")
    message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
    if exc.status_code == 404 and message == "Not Found":
        message = f"no such resource: {request.url.path}"
    headers = dict(exc.headers) if exc.headers else None
    return error_response(exc.status_code, code, message, None, headers)


async def _unexpected(request: Request, exc: Exception) -> Response:
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_response(500, "internal_error", "internal error; the server log has the details")


def install_error_handlers(app: FastAPI) -> None:
    """Route every error of ``app`` through the one JSON shape."""
    app.add_exception_handler(DeciError, _deci_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)
