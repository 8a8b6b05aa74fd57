"""`deci backfill`: historical files -> per-minute DECI in both stores, resumable."""

from __future__ import annotations

import argparse
import json
import sys

from service.commands._common import add_config, load


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "backfill",
        help="compute per-minute DECI from historical files into the stores",
        description=(
            "Read NMEA logs and CSV/Parquet exports (files, directories, globs; .gz/.bz2/.zip), build "
            "the per-minute snapshots of every configured area, compute DECI and write SQL and Parquet. "
            "Work is checkpointed per month: rerunning the same command after a crash skips finished "
            "months and redoes the interrupted one; writes are idempotent."
        ),
    )
    add_config(p)
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="files, directories or globs (quote globs)")
    p.add_argument("--from", dest="start", metavar="TIME", help="first minute to compute (ISO 8601, UTC if no offset)")
    p.add_argument("--to", dest="end", metavar="TIME", help="end of the range, exclusive (ISO 8601)")
    p.add_argument("--area", action="append", metavar="NAME", help="only this area (repeatable); default: all")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or progress log lines")
    p.add_argument("--summary", metavar="FILE", help="also write the run's summary as JSON to FILE")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from service.worker import backfill

    settings = load(args)
    report = backfill(
        settings, args.inputs, start=args.start, end=args.end, area_names=args.area,
        progress=not args.no_progress,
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
        f"{report.minutes:,} minutes in {report.seconds:.1f} s",
        file=sys.stderr,
    )
    return 0
