"""`deci serve`: the REST API and live feed over the store, with uvicorn."""

from __future__ import annotations

import argparse
import logging
from typing import Any

from service.commands._common import add_config, load

log = logging.getLogger(__name__)

GRACEFUL_SHUTDOWN_S = 5
"""After a stop signal, open connections get this long before they are cut."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the REST API and live feed (uvicorn)",
        description="Serve the DECI REST API under /api/v1, the live feed (SSE and WebSocket), /healthz, "
        "/readyz, /metrics and the OpenAPI docs at /docs, over the store of --config. Without API keys "
        "configured only loopback clients are served.",
    )
    add_config(p)
    p.add_argument("--host", default=None, help="bind address (default: api.host, 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default: api.port, 8000)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from service.api.app import create_app
    from service.settings import redact_url

    settings = load(args)
    app = create_app(settings)
    host = args.host or settings.api.host
    port = settings.api.port if args.port is None else args.port
    config = uvicorn.Config(
        app,
        host=host,
        port=port,
        lifespan="on",
        access_log=False,
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
        log_level="info",
    )
    server = _make_server_class()(config, stop_feed=app.state.deci.hub.stop_threadsafe)
    log.info("serving %s on http://%s:%d", redact_url(settings.store.database_url), host, port)
    server.run()
    return 0


def _make_server_class() -> Any:
    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn's server that also ends the live feeds at the first stop signal.

        uvicorn waits for open responses before shutting down; the feed streams
        are endless, so they are told to finish first.
        """

        def __init__(self, config: uvicorn.Config, *, stop_feed: Any) -> None:
            super().__init__(config)
            self._stop_feed = stop_feed

        def handle_exit(self, sig: int, frame: Any) -> None:
            self._stop_feed()
            super().handle_exit(sig, frame)

    return Server
