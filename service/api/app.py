"""The FastAPI application: ``create_app(settings)``.

Layout of the URL space:

* ``/api/v1/...``: the resources (areas, config, live, minutes, aggregates, feed);
* ``/healthz``, ``/readyz``, ``/metrics``: operations, at the root only;
* ``/docs``, ``/redoc``, ``/openapi.json``: the OpenAPI description;
* ``/``: the dashboard's static page, when ``service/dashboard/static/index.html`` exists.

Middleware, outermost first: CORS (``api.cors_origins``), the replica's name
(``X-DECI-Replica``), request metrics, then
:class:`~service.api.auth.GuardMiddleware` (API keys or loopback-only,
request body limit), then :class:`HeadMiddleware` (``HEAD`` answered as
``GET`` without a body). Errors of every kind leave in the one JSON shape of
:mod:`service.api.errors`.
"""

from __future__ import annotations

import json
import logging
import socket
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import anyio
from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import SQLAlchemyError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ingest.errors import ConfigError
from service import metrics, status
from service.api.auth import GuardMiddleware, install_log_redaction, log_access_mode
from service.api.context import ApiContext
from service.api.db import ResultCache, SettledCache, StoreFacts, StoreVersion
from service.api.errors import install_error_handlers
from service.api.feed import KEEPALIVE_S, FeedHub
from service.api.risk import RiskViews
from service.api.routes import (
    aggregates,
    alerts,
    areas,
    config,
    health,
    minutes,
    overview,
    reports,
    stream,
)
from service.settings import Settings
from service.store import check_area_timezones
from service.store.read import Reader

log = logging.getLogger(__name__)

API_PREFIX = "/api/v1"
DASHBOARD_DIR = Path(__file__).resolve().parents[1] / "dashboard" / "static"
_UNTIMED_SUFFIXES = ("/stream", "/ws")


class MetricsMiddleware:
    """Counts every HTTP request by route template and status, and times it (streams are not timed)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            template = (
                getattr((scope.get("fastapi") or {}).get("effective_route_context"), "path", None)
                or getattr(scope.get("route"), "path", None)
                or "unmatched"
            )
            elapsed = time.perf_counter() - started
            if template.endswith(_UNTIMED_SUFFIXES):
                metrics.HTTP_REQUESTS.labels(method=scope["method"], route=template, status=str(status)).inc()
            else:
                metrics.http_observed(scope["method"], template, status, elapsed)


class HeadMiddleware:
    """``HEAD`` on any route answers as ``GET`` would (status and headers), without the body.

    The request reaches the routes as a ``GET``; the response's first body
    message is replaced by an empty last one, and a streaming response (the
    SSE feed) is cancelled there instead of running on.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return
        done = False
        with anyio.CancelScope() as cancel:

            async def send_head(message: Message) -> None:
                nonlocal done
                if done:
                    return
                if message["type"] == "http.response.body":
                    done = True
                    await send({"type": "http.response.body", "body": b"", "more_body": False})
                    if message.get("more_body", False):
                        cancel.cancel()
                    return
                await send(message)

            await self.app({**scope, "method": "GET"}, receive, send_head)


class ReplicaMiddleware:
    """Names the answering process on every HTTP response: ``X-DECI-Replica: <host name>``.

    Behind a proxy over several replicas (docker/compose.yaml) it tells which one answered;
    in a container the host name is the container's.
    """

    def __init__(self, app: ASGIApp, replica: str | None = None) -> None:
        self.app = app
        self.header = (b"x-deci-replica", (replica or socket.gethostname()).encode("latin-1", "replace"))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_named(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", ()), self.header]}
            await send(message)

        await self.app(scope, receive, send_named)


def create_app(
    settings: Settings,
    *,
    reader: Reader | None = None,
    keepalive_s: float = KEEPALIVE_S,
    dashboard_dir: Path | None = None,
) -> FastAPI:
    """The API over the store named by ``settings.store.database_url``.

    Parameters
    ----------
    settings : Settings
        The service's settings (areas, ``[api]``, ``[store]``).
    reader : Reader, optional
        Read through this reader instead of one on ``store.database_url``
        (the caller then owns it). By default the reader shares the process's
        engine on the database with the store's writer (``deci run``: one pool).
    keepalive_s : float
        Seconds between keep-alive comments of an idle live feed.
    dashboard_dir : Path, optional
        Static dashboard folder (default ``service/dashboard/static``); mounted
        at ``/`` when it holds ``index.html``.
    """
    install_log_redaction()
    own_reader = reader is None
    reader = reader if reader is not None else Reader.from_settings(settings)
    try:
        _check_timezones(reader, settings)
    except ConfigError:
        if own_reader:
            reader.close()
        raise
    version = StoreVersion(reader, refresh_s=settings.api.stream_poll_s)
    hub = FeedHub(reader, [a.name for a in settings.areas], poll_s=settings.api.stream_poll_s,
                  keepalive_s=keepalive_s, version=version)
    risk = RiskViews(reader, settings)
    # what /readyz and /metrics read from the store: once per store version and api.stream_poll_s at most
    facts = StoreFacts(version, ttl_s=settings.api.stream_poll_s)
    ctx = ApiContext(settings=settings, reader=reader, version=version, cache=ResultCache(version), hub=hub,
                     risk=risk, facts=facts, settled=SettledCache(reader, version))
    # newest minutes by key, no scan; their context memoised with the API's
    metrics.attach_store(reader, areas=[a.name for a in settings.areas], risk=risk, facts=facts)
    metrics.attach_status(status.status_dir(settings))

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        log_access_mode(settings.api.api_keys)
        await hub.start()
        try:
            yield
        finally:
            await hub.stop()
            version.close()
            if own_reader:
                reader.close()

    app = FastAPI(
        title="DECI API",
        version="1",
        summary="Per-minute maritime congestion and risk (DECI) from AIS: live feed, series and aggregates.",
        description=(
            "Times are ISO 8601; parameters without an offset are UTC; responses carry +00:00. "
            "A minute is named by its start. Errors: `{status, code, message, details}`. "
            "Send `Authorization: Bearer <token>` when API keys are configured."
        ),
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,  # served encoded once by _install_docs (FastAPI's route encodes it per request)
    )
    _install_docs(app)
    app.state.deci = ctx
    install_error_handlers(app)
    for module in (areas, overview, config, minutes, aggregates, alerts, reports, stream):
        app.include_router(module.router, prefix=API_PREFIX)
    app.include_router(health.router)

    app.add_middleware(HeadMiddleware)
    app.add_middleware(
        GuardMiddleware, api_keys=settings.api.api_keys, max_request_bytes=settings.api.max_request_bytes
    )
    app.add_middleware(MetricsMiddleware)
    app.add_middleware(ReplicaMiddleware)
    if settings.api.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.api.cors_origins),
            allow_methods=["GET", "OPTIONS"],
            allow_headers=["Authorization", "Last-Event-ID", "Content-Type"],
            max_age=600,
        )
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]

    static = dashboard_dir or DASHBOARD_DIR
    if (static / "index.html").is_file():
        app.mount("/", StaticFiles(directory=static, html=True), name="dashboard")
    return app


OPENAPI_URL = "/openapi.json"
"""The OpenAPI document: encoded once (it is some 60 kB of JSON), not at every request as FastAPI's own route does."""

DOCS_ASSETS = DASHBOARD_DIR / "vendor"
"""Swagger UI and ReDoc, vendored from their npm packages (with licences), so /docs works offline."""


def _install_docs(app: FastAPI) -> None:
    """``/docs`` and ``/redoc`` served with the package's own assets (FastAPI's self-hosted docs)."""
    from fastapi.openapi.docs import (
        get_redoc_html,
        get_swagger_ui_html,
        get_swagger_ui_oauth2_redirect_html,
    )
    from fastapi.responses import HTMLResponse, Response
    from starlette.requests import Request

    assets = "/docs/assets"
    openapi_url = OPENAPI_URL
    encoded: list[bytes] = []  # the document's JSON, made at the first request (every route is added by then)

    async def openapi_json(_: Request) -> Response:
        if not encoded:
            encoded.append(json.dumps(app.openapi(), ensure_ascii=False, allow_nan=False,
                                      separators=(",", ":")).encode())
        return Response(encoded[0], media_type="application/json")

    # add_route as FastAPI's own docs routes (GET and HEAD)
    async def swagger_ui(_: Request) -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url, title=f"{app.title} - Swagger UI",
            oauth2_redirect_url="/docs/oauth2-redirect",
            swagger_js_url=f"{assets}/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url=f"{assets}/swagger-ui/swagger-ui.css",
            swagger_favicon_url=f"{assets}/swagger-ui/favicon-32x32.png",
        )

    async def swagger_ui_redirect(_: Request) -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    async def redoc(_: Request) -> HTMLResponse:
        return get_redoc_html(
            openapi_url=openapi_url, title=f"{app.title} - ReDoc",
            redoc_js_url=f"{assets}/redoc/redoc.standalone.js",
            redoc_favicon_url=f"{assets}/swagger-ui/favicon-32x32.png",
            with_google_fonts=False,
        )

    app.add_route(openapi_url, openapi_json, include_in_schema=False)
    app.add_route("/docs", swagger_ui, include_in_schema=False)
    app.add_route("/docs/oauth2-redirect", swagger_ui_redirect, include_in_schema=False)
    app.add_route("/redoc", redoc, include_in_schema=False)
    if DOCS_ASSETS.is_dir():
        app.mount(assets, StaticFiles(directory=DOCS_ASSETS), name="docs-assets")


def _check_timezones(reader: Reader, settings: Settings) -> None:
    """The store's recorded area time zones must be the configured ones (see ``check_area_timezones``)."""
    try:
        recorded = reader.area_timezones()
    except SQLAlchemyError:  # no store yet: nothing recorded
        return
    check_area_timezones(recorded, {a.name: a.timezone for a in settings.areas})


def _openapi(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI document, with the bearer (or ``?access_token=``) scheme on every route but ``/healthz``."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title, version=app.version, summary=app.summary, description=app.description, routes=app.routes
    )
    schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
    schemes["bearer"] = {
        "type": "http",
        "scheme": "bearer",
        "description": "an API key; its SHA-256 hex digest is in api.api_keys",
    }
    schemes["access_token"] = {
        "type": "apiKey",
        "in": "query",
        "name": "access_token",
        "description": "the same key as a query parameter, for clients that cannot send headers "
        "(a browser's EventSource or WebSocket); redacted from the server's logs",
    }
    for path, ops in schema.get("paths", {}).items():
        if path == "/healthz":
            continue
        for op in ops.values():
            op["security"] = [{"bearer": []}, {"access_token": []}]
    app.openapi_schema = schema
    return schema
