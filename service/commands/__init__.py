"""Subcommands of ``deci``. Each module has ``register(subparsers)``; heavy imports
happen inside the command so that ``deci --help`` stays fast."""

from service.commands import (
    backfill,
    coastline,
    decode,
    deda,
    ingest,
    point_cloud,
    report,
    run,
    serve,
    simulate,
)

COMMANDS = (run, point_cloud, decode, simulate, backfill, ingest, serve, report, coastline, deda)
