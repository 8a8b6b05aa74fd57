"""`deci run`: the main job: live worker on the built-in feed plus the API, in one process."""

from __future__ import annotations

import argparse
import logging
import threading
from typing import Any

from ingest.errors import DeciError
from service.commands._common import (
    add_config,
    check_live_options,
    freeze_startup_objects,
    limit_memory_growth,
    load,
)

log = logging.getLogger("deci.run")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run the service: live worker on the built-in feed (or --source) and the API",
        description=(
            "The service in one process: a live worker reading the built-in simulator of the first "
            "configured area (or --source SPEC, as for `deci ingest`) writes per-minute DECI to SQL and "
            "Parquet, and the API and dashboard are served on --host/--port (default 127.0.0.1:8000). "
            "The simulator starts --warmup minutes in the past so the dashboard has history at once."
        ),
    )
    add_config(p)
    p.add_argument("--source", default="sim", metavar="SPEC", help="feed (default: sim, the built-in simulator)")
    p.add_argument("--area", action="append", metavar="NAME", help="only this area (repeatable)")
    p.add_argument("--speed", type=float, default=None, help="simulator/replay speed (default: simulate.speed)")
    p.add_argument("--warmup", type=int, default=60, metavar="MIN",
                   help="simulated minutes before now, computed at start (default 60)")
    p.add_argument("--host", default=None, help="API bind address (default: api.host)")
    p.add_argument("--port", type=int, default=None,
                   help="API port (default: api.port, 8000; also DECI_API__PORT); 0 picks a free one")
    p.add_argument("--no-api", action="store_true", help="run the worker only")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    limit_memory_growth()  # before pyarrow loads and the worker's threads start
    settings = load(args)
    check_live_options(args, settings)  # a wrong value is reported before the worker's modules load
    from service.live import run_live

    sock = None
    if not args.no_api:  # a busy port is an error before the worker starts or anything is printed
        from service.commands.serve import listen

        sock = listen(args.host or settings.api.host, settings.api.port if args.port is None else args.port)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    failure: list[BaseException] = []

    servers: list[Any] = []

    def work() -> None:
        try:
            run_live(settings, args.source, area_names=args.area, stop=stop, speed=args.speed,
                     warmup_minutes=args.warmup)
        except DeciError as exc:  # a bad --source, say: the command's error, without a traceback
            failure.append(exc)
        except BaseException as exc:  # reported by the main thread  # noqa: BLE001
            failure.append(exc)
            log.exception("live worker stopped")
        if failure and servers:
            servers[0].should_exit = True  # the API stops too: the service is the worker and the API

    if sock is None:
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        work()
    else:
        import uvicorn

        from service.api.app import create_app
        from service.commands._common import uvicorn_log_level
        from service.commands.serve import GRACEFUL_SHUTDOWN_S, _make_server_class

        # The store (and its schema) exists before the API opens it.
        from service.store import open_store

        open_store(settings).close()
        worker = threading.Thread(target=work, name="deci-live-worker", daemon=True)
        worker.start()
        app = create_app(settings)
        freeze_startup_objects()  # full collections then skip the start-up's objects
        host = args.host or settings.api.host
        port = sock.getsockname()[1]
        config = uvicorn.Config(app, host=host, port=port, lifespan="on", access_log=False,
                                timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S, log_level=uvicorn_log_level(args))
        server = _make_server_class()(config, stop_feed=app.state.deci.hub.stop_threadsafe)
        servers.append(server)
        if failure:
            server.should_exit = True
        print(f"DECI: dashboard and API on http://{host}:{port}/ (docs at /docs); data in {settings.data_dir}; "
              "Ctrl-C stops", flush=True)
        try:
            server.run(sockets=[sock])
        finally:
            sock.close()
            stop.set()
            worker.join(timeout=10)
    if failure:
        raise failure[0]
    return 0
