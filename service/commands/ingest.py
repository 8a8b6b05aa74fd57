"""`deci ingest`: the live worker, from a feed to the stores and the live feed."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from service.commands._common import (
    add_config,
    check_live_options,
    freeze_startup_objects,
    limit_memory_growth,
    load,
    positive_seconds,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ingest",
        help="run the live worker on a feed (TCP, UDP, file, replay, simulator)",
        description=(
            "Read AIS NMEA lines from a source, close each minute when the feed's time passes its end "
            "plus ingest.lateness_s, compute its DECI, write SQL and Parquet and publish it to the live "
            "feed. A restart continues after the last closed minute. Sources: PATH, file:PATH, - (stdin), "
            "tail:PATH, tcp://HOST:PORT, udp://HOST:PORT, replay:PATH?speed=60, sim or sim:AREA "
            "(the built-in simulator)."
        ),
    )
    add_config(p)
    p.add_argument("--source", required=True, metavar="SPEC", help="where the lines come from (see above)")
    p.add_argument("--area", action="append", metavar="NAME", help="only this area (repeatable); default: all")
    p.add_argument("--speed", type=float, default=None,
                   help="replay/simulator speed: 1 = real time, 60 = a minute a second, 0 = as fast as possible")
    p.add_argument("--status-every", type=positive_seconds, default=60.0, metavar="S",
                   help="seconds between status log lines (> 0; default 60)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    limit_memory_growth()  # before pyarrow loads and the worker's threads start
    settings = load(args)
    check_live_options(args, settings)  # a wrong value is reported before the worker's modules load
    from service.engine import warm_up
    from service.live import run_live

    def ready() -> None:
        # The engine's kernel loaded first (its compiled code brings numba's objects), then the
        # start-up's objects frozen: a full collection walked some 200,000 of them in 140 ms, a
        # stall of the minute close it fell on (freeze_startup_objects).
        warm_up()
        freeze_startup_objects()

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    status = run_live(settings, args.source, area_names=args.area, stop=stop, speed=args.speed,
                      status_every_s=args.status_every, on_ready=ready)
    print(json.dumps({
        "lines": status.lines, "positions": status.positions, "minutes_closed": status.minutes_closed,
        "late": status.late, "before_checkpoint": status.before_checkpoint, "rejected": status.rejected,
    }), file=sys.stderr)
    if status.lines and not status.positions and status.rejected.get("no_time"):
        print("deci ingest: the input carries no report times (no tag block c:, leading epoch or $PGHP), "
              "so nothing could be put into minutes; replay it through a live source or add times",
              file=sys.stderr)
    return 0
