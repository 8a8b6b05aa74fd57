"""One module of routes per resource, each an ``APIRouter`` named ``router``.

Every route refuses query parameters it does not take (422 naming the unknown
one, the closest known one and the list: :func:`check_query`), so a typo such
as ``?limt=5`` is never ignored. ``access_token`` (the API key for clients that
cannot send headers) is accepted everywhere.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any
from weakref import WeakKeyDictionary

from fastapi import APIRouter
from fastapi.routing import APIRoute
from starlette.requests import HTTPConnection, Request
from starlette.responses import Response

from service.api.errors import unknown_parameters
from service.api.schemas import ErrorOut

ERRORS: dict[int | str, dict] = {
    401: {"model": ErrorOut, "description": "missing or invalid API key (header WWW-Authenticate: Bearer)"},
    403: {"model": ErrorOut, "description": "no API key configured and the client is not on loopback"},
    404: {"model": ErrorOut, "description": "unknown area (or minute, or report file)"},
    422: {"model": ErrorOut, "description": "a parameter is invalid or unknown; details.parameter names it"},
}

ANY_ROUTE_PARAMETERS = ("access_token",)
"""Query parameters every route accepts besides its own (read by :mod:`service.api.auth`)."""

_KNOWN: WeakKeyDictionary[Any, tuple[str, ...]] = WeakKeyDictionary()
"""Query parameter names by route endpoint (a route's declared parameters do not change)."""


def route_query_parameters(route: Any) -> tuple[str, ...]:
    """The query parameter names a FastAPI route declares (its own and its dependencies'), in order."""
    found = _KNOWN.get(route.endpoint)
    if found is None:
        names: list[str] = []
        todo = [route.dependant]
        while todo:
            dependant = todo.pop(0)
            names += [f.alias for f in dependant.query_params if f.alias not in names]
            todo += dependant.dependencies
        found = _KNOWN[route.endpoint] = tuple(names)
    return found


def check_query(conn: HTTPConnection, route: Any = None) -> None:
    """Raise :class:`~service.api.errors.InvalidParameter` when the request has a query parameter its route
    (``route``, by default the one the request was routed to) lacks."""
    route = route if route is not None else conn.scope.get("route")
    if route is None or not hasattr(route, "dependant") or not conn.scope.get("query_string"):
        return
    known = route_query_parameters(route)
    unknown = [k for k in dict.fromkeys(conn.query_params.keys()) if k not in known and k not in ANY_ROUTE_PARAMETERS]
    if unknown:
        raise unknown_parameters(unknown, known)


class CheckedRoute(APIRoute):
    """An HTTP route that first refuses the query parameters it does not take (:func:`check_query`).

    The check runs in the route's handler, before FastAPI reads the parameters,
    rather than as a router dependency: FastAPI solves every dependency per
    request (a cache key and a nested solve), and under ``make load`` that was
    some 3 % of the server's CPU. WebSocket routes call :func:`check_query`
    themselves.
    """

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def checked(request: Request) -> Response:
            check_query(request, self)
            return await handler(request)

        return checked


def api_router(**kwargs: Any) -> APIRouter:
    """The ``APIRouter`` of a resource: :class:`CheckedRoute` routes, the error responses in the OpenAPI."""
    return APIRouter(responses=ERRORS, route_class=CheckedRoute, **kwargs)
