"""`deci serve`: the REST API and live feed over the store, with uvicorn.

``--workers N`` (N > 1) forks N worker processes after binding the port; they
share its listening socket (the kernel hands each new connection to one of
them). Each worker builds its own app: its own engine and connection pool, its
own result cache and its own live feed hub, which follows the store (so every
SSE / WebSocket client sees every minute whichever worker holds it). The
parent only supervises: it forwards SIGINT / SIGTERM to the workers, starts a
worker again when one dies unexpectedly (at most ``RESTARTS_MAX`` times a
minute), and exits when all have stopped.

Metrics with N > 1: prometheus_client's multiprocess mode over a private
folder (``PROMETHEUS_MULTIPROC_DIR``, made and removed by the parent), so a
scrape answered by any worker gives the sum over all of them of the figures
counted in processes (``deci_http_requests_total``, the latency histogram,
``deci_feed_clients`` of the live workers) and the largest
``deci_feed_lag_seconds``; the figures read from the store
(``deci_store_*``, ``deci_area_*``, alerts, webhooks, components) are the
same whichever worker answers. See :func:`service.metrics.render`.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import shutil
import signal
import socket
import sys
import tempfile
import time
from typing import Any

from ingest.errors import InputError
from service.commands._common import (
    SERVER_MMAP_THRESHOLD,
    add_config,
    freeze_startup_objects,
    limit_memory_growth,
    load,
    uvicorn_log_level,
)

log = logging.getLogger(__name__)

GRACEFUL_SHUTDOWN_S = 5
"""After a stop signal, open connections get this long before they are cut."""


WORKERS_MAX = 64
RESTARTS_MAX = 5
"""A worker that dies unexpectedly is started again, at most this many times a minute (then the server stops)."""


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
    p.add_argument("--workers", type=int, default=1,
                   help="worker processes sharing the port (default 1); each follows the store, the feed included")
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
    from service.settings import redact_url

    workers = int(getattr(args, "workers", 1) or 1)
    if not 1 <= workers <= WORKERS_MAX:
        raise InputError(f"--workers {workers}: give 1 to {WORKERS_MAX} worker processes",
                         details={"parameter": "workers"})
    limit_memory_growth(mmap_threshold_bytes=SERVER_MMAP_THRESHOLD)  # before pyarrow loads; inherited by forked workers
    settings = load(args)
    host = args.host or settings.api.host
    port = settings.api.port if args.port is None else args.port
    sock = listen(host, port)
    port = sock.getsockname()[1]
    if workers > 1:
        log.info("serving %s on http://%s:%d with %d worker processes", redact_url(settings.store.database_url),
                 host, port, workers)
        try:
            return _supervise(sock, workers, lambda: _serve_one(settings, host, port, sock, args))
        finally:
            sock.close()
    log.info("serving %s on http://%s:%d", redact_url(settings.store.database_url), host, port)
    try:
        _serve_one(settings, host, port, sock, args)
    finally:
        sock.close()
    return 0


SWITCH_INTERVAL_S = 0.001
"""The interpreter's thread switch interval in a server process (Python's default: 5 ms).

A computation in a worker thread (a new store version's answers) gives up the
GIL at each SQLite call and waits to take it back while the event loop runs,
up to the switch interval each time: at 5 ms, a few milliseconds of work took
a hundred or more under load, and the requests waiting for it with it. Two
back-to-back pairs of 45-s ``bench_load`` runs, 5 ms then 1 ms: 1,916 -> 2,025
and 2,240 -> 2,433 req/s (+6 %, +9 %), the p99 of most routes lower (of
``/monthly`` 122 -> 120 and 115 -> 88 ms), of a few within the runs' noise.
"""


def _serve_one(settings: Any, host: str, port: int, sock: socket.socket, args: argparse.Namespace) -> None:
    """One uvicorn server of the app on the bound ``sock`` (the whole server, or one worker process)."""
    import uvicorn

    from service.api.app import create_app

    app = create_app(settings)
    freeze_startup_objects()  # full collections then skip the start-up's objects
    sys.setswitchinterval(SWITCH_INTERVAL_S)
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
    server.run(sockets=[sock])


def _supervise(sock: socket.socket, workers: int, serve: Any) -> int:
    """Fork ``workers`` processes running ``serve()``; forward stop signals; restart the ones that die.

    Returns the exit status: 0 after a stop signal when every worker stopped cleanly, else 1.
    """
    folder = tempfile.mkdtemp(prefix="deci-metrics-")
    # read when prometheus_client is first imported (below, before any fork): every metric of every worker
    # then lives in a file of this folder, and a scrape of any worker sums them
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = folder
    from prometheus_client import multiprocess
    children: dict[int, int] = {}  # pid -> worker index
    stopping = False
    restarts: list[float] = []
    failed = False

    def spawn(index: int) -> None:
        pid = os.fork()
        if pid == 0:  # the worker
            code = 0
            try:
                signal.signal(signal.SIGINT, signal.default_int_handler)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                os.environ["DECI_SERVE_WORKER"] = str(index)
                serve()
            except KeyboardInterrupt:  # a stop signal before uvicorn took the signals over
                pass
            except BaseException:  # reported, then the worker exits non-zero
                log.exception("serve worker %d failed", index)
                code = 1
            finally:
                logging.shutdown()
                os._exit(code)
        children[pid] = index

    def forward(signum: int, _frame: Any) -> None:
        nonlocal stopping
        stopping = True
        for pid in list(children):
            try:
                os.kill(pid, signum)
            except ProcessLookupError:
                pass

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for i in range(workers):
            spawn(i)
        while children:
            try:
                pid, wait_status = os.wait()
            except ChildProcessError:
                break
            except InterruptedError:
                continue
            index = children.pop(pid, None)
            if index is None:
                continue
            multiprocess.mark_process_dead(pid, folder)
            code = os.waitstatus_to_exitcode(wait_status)
            if code not in (0, -signal.SIGINT, -signal.SIGTERM):
                failed = True
            if stopping:
                continue
            now = time.monotonic()
            restarts = [t for t in restarts if now - t < 60.0] + [now]
            if len(restarts) > RESTARTS_MAX:
                log.error("serve worker %d exited with %s; more than %d restarts in a minute: stopping",
                          index, code, RESTARTS_MAX)
                forward(signal.SIGTERM, None)
                failed = True
                continue
            log.warning("serve worker %d (pid %d) exited with %s: starting it again", index, pid, code)
            spawn(index)
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        shutil.rmtree(folder, ignore_errors=True)
    return 1 if failed else 0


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
