"""`deci backfill`: historical files -> per-minute DECI in both stores, resumable."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ingest.errors import InputError
from service.commands._common import TIME_FORMS, add_config, load, parse_time

DEFAULT_CONNECT_TIMEOUT_S = 10.0  # service.distributed.DEFAULT_CONNECT_TIMEOUT_S, not imported: --help stays fast


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "backfill",
        help="compute per-minute DECI from historical files into the stores",
        description=(
            "Read NMEA logs and CSV/Parquet exports (files, directories, globs; .gz/.bz2/.zip), build "
            "the per-minute snapshots of every configured area, compute DECI and write SQL and Parquet. "
            "Work is checkpointed per month: rerunning the same command after a crash skips finished "
            "months and redoes the interrupted one; writes are idempotent. "
            "With --workers N or --scheduler URL the files are read and the (area, day) partitions "
            "computed on a Dask cluster (pip install 'deci[dask]'); this process writes the same "
            "rows to the same stores, with the same checkpoints."
        ),
    )
    add_config(p)
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="files, directories or globs (quote globs)")
    p.add_argument("--from", dest="start", metavar="TIME",
                   help=f"first minute to compute: {TIME_FORMS}; relative times count from the command's start")
    p.add_argument("--to", dest="end", metavar="TIME", help="end of the range, exclusive (the same forms as --from)")
    p.add_argument("--area", action="append", metavar="NAME", help="only this area (repeatable); default: all")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or progress log lines")
    p.add_argument("--summary", metavar="FILE", help="also write the run's summary as JSON to FILE")
    p.add_argument("--deliver-alerts", action="store_true",
                   help="send the alert episodes found to the configured webhooks (default: store them only)")
    dist = p.add_argument_group(
        "distributed (Dask)",
        "Read the inputs and compute one task per area and UTC day on Dask workers; without either "
        "option everything runs in this process. Workers need deci installed and the INPUT files at "
        "the same paths (a shared file system). Needs: pip install 'deci[dask]'.",
    )
    where = dist.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="URL",
                       help="use the running Dask scheduler at URL (e.g. tcp://host:8786)")
    where.add_argument("--workers", metavar="N", type=_positive_int,
                       help="start a local Dask cluster of N worker processes (one thread each) for this run")
    dist.add_argument("--connect-timeout", metavar="SECONDS", type=float, default=DEFAULT_CONNECT_TIMEOUT_S,
                      help="how long to wait for the --scheduler and its first worker before giving up "
                           "(default: %(default)g)")
    p.set_defaults(func=run)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def run(args: argparse.Namespace) -> int:
    from datetime import UTC, datetime

    now = datetime.now(UTC)  # one "now" for both ends
    args.start = None if args.start is None else parse_time(args.start, option="--from", now=now)
    args.end = None if args.end is None else parse_time(args.end, option="--to", now=now)
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise InputError(f"--to ({args.end.isoformat()}) must be after --from ({args.start.isoformat()})",
                         details={"parameter": "to"})
    if args.summary and not Path(args.summary).resolve().parent.is_dir():
        raise InputError(f"--summary {args.summary}: {Path(args.summary).parent} is not a folder; "
                         "give a file path in an existing folder", details={"parameter": "summary"})
    settings = load(args)
    if args.scheduler is not None or args.workers is not None:
        from service.distributed import backfill_distributed

        report = backfill_distributed(
            settings, args.inputs, scheduler=args.scheduler, workers=args.workers,
            connect_timeout_s=args.connect_timeout, start=args.start, end=args.end, area_names=args.area,
            progress=not args.no_progress, deliver_alerts=args.deliver_alerts,
        )
    else:
        from service.backfill import backfill

        report = backfill(
            settings, args.inputs, start=args.start, end=args.end, area_names=args.area,
            progress=not args.no_progress, deliver_alerts=args.deliver_alerts,
        )
    summary = report.as_dict()
    text = json.dumps(summary, indent=2, default=str)
    if args.summary:
        with open(args.summary, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    print(
        f"backfill: {report.files} file(s), {report.positions:,} positions, {report.statics:,} statics, "
        f"{report.duplicates:,} duplicates, {sum(report.rejected.values()):,} rejected "
        f"{json.dumps(report.rejected)}; {report.months} month(s) written, {report.months_skipped} already done, "
        f"{report.minutes:,} minutes, {report.alert_events:,} alert change(s) in {report.seconds:.1f} s; "
        f"ships without length {report.no_length:,} of {report.ship_minutes:,} ship-minutes "
        f"(moving: {report.moving_no_length:,} of {report.moving_ship_minutes:,}), without interval "
        f"{report.no_interval:,}, field warnings {json.dumps(report.field_warnings)}",
        file=sys.stderr,
    )
    if report.length_warning:
        print(f"backfill: WARNING: {report.length_warning}", file=sys.stderr)
    return 0
