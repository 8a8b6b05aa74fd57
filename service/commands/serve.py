"""`deci serve`: the REST API and live feed over the store, with uvicorn."""

from __future__ import annotations

import argparse
import errno
import logging
import socket
from typing import Any

from ingest.errors import InputError
from service.commands._common import add_config, load, uvicorn_log_level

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
    p.add_argument("--port", type=int, default=None,
                   help="TCP port (default: api.port, 8000; also DECI_API__PORT); 0 picks a free one")
    p.set_defaults(func=run)


def listen(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port``, bound before anything says the server is up.

    uvicorn is handed this socket, so a busy port is found here, with the options that pick
    another, and not after the start-up message.

    Raises
    ------
    InputError
        The port is taken, or the address is not one of this machine; names ``--port``/
        ``DECI_API__PORT`` (``--host``/``DECI_API__HOST``).
    """
    if not 0 <= port <= 65535:
        raise InputError(f"--port {port}: a TCP port is 0 to 65535 (set it with --port N or DECI_API__PORT=N)")
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn: restart at once after a stop
        sock.bind((host.strip("[]"), port))
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise InputError(
                f"port {port} on {host} is already in use (another deci serve or deci run?): stop that one, "
                "or pick another port with --port N or DECI_API__PORT=N",
                details={"parameter": "port"},
            ) from None
        raise InputError(
            f"cannot listen on {host}:{port} ({exc.strerror or exc}): give an address of this machine with "
            "--host (or DECI_API__HOST), or another port with --port (or DECI_API__PORT)",
            details={"parameter": "host"},
        ) from None
    sock.set_inheritable(True)
    return sock


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from service.api.app import create_app
    from service.settings import redact_url

    settings = load(args)
    host = args.host or settings.api.host
    port = settings.api.port if args.port is None else args.port
    sock = listen(host, port)
    port = sock.getsockname()[1]
    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=host,
        port=port,
        lifespan="on",
        access_log=False,
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
        log_level=uvicorn_log_level(args),
    )
    server = _make_server_class()(config, stop_feed=app.state.deci.hub.stop_threadsafe)
    log.info("serving %s on http://%s:%d", redact_url(settings.store.database_url), host, port)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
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
