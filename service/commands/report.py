"""`deci report`: the monthly (or yearly) report of one area: JSON, CSV, charts and an HTML page."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ingest.errors import InputError
from service.commands._common import add_config

DEFAULT_OUT = "{reports_dir}/{area}/{period}"
"""Default ``--out``: under ``api.reports_dir`` (``reports``), where the API serves reports from."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="monthly/yearly report of an area (JSON, CSV, PNG/SVG charts, HTML)",
        description=(
            "Write the report of one area for a calendar month (or a year) in the area's time zone: "
            "report.json and report.csv (Table 10 row, the 24 hour-of-day means, busiest and quietest "
            "hours and days, minutes covered, ship counts, ingest quality), charts as PNG and SVG "
            "(hour-of-day profile against the previous months, ln DECI and ships at each hour, the "
            "distribution of per-minute ln DECI) and a self-contained report.html. Re-running "
            "overwrites the same files with the same content. Exits with status 3 when the period "
            "has no stored minute."
        ),
    )
    add_config(p)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--area", metavar="NAME", help="a configured area")
    who.add_argument(
        "--all-areas",
        action="store_true",
        help="compare every configured area instead: ranked by minutes at elevated/high level and by mean "
        "ln DECI, their alert episodes and hour-of-day profiles ({area} of --out is 'all-areas')",
    )
    when = p.add_mutually_exclusive_group(required=True)
    when.add_argument(
        "--month",
        metavar="YYYY-MM",
        help="the month to report, 'previous' for the month before the current one, or 'current' for the "
        "month so far (partial: its minutes are counted against the whole month); in the area's time zone",
    )
    when.add_argument("--year", metavar="YYYY", help="report the twelve months of a year")
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="output directory, created if missing (an existing file is refused); {area} and {period} are filled in (default: <api.reports_dir>/{area}/{period}, "
        "i.e. reports/{area}/{period}, where GET /api/v1/areas/{area}/reports finds it)",
    )
    p.add_argument(
        "--api",
        metavar="URL",
        default=None,
        help="take the aggregates from a running DECI API at this base URL (e.g. http://127.0.0.1:8000) "
        "instead of reading the store; the bearer token, if any, from $DECI_API_TOKEN",
    )
    p.add_argument(
        "--method",
        choices=("sql", "pandas"),
        default="sql",
        help="sql: the aggregates the API serves, computed in the database (default); "
        "pandas: read the stored minutes and aggregate them here (a cross-check)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os
    from datetime import UTC, datetime

    from service import reports
    from service.commands._common import load

    settings = load(args)
    if args.all_areas:
        return _run_all_areas(args, settings)
    area = settings.area(args.area)
    if args.year:
        period = reports.Period.year(args.year)
    elif args.month.strip().lower() == "previous":
        period = reports.Period.previous_month(datetime.now(UTC), area.timezone)
    elif args.month.strip().lower() == "current":
        from zoneinfo import ZoneInfo

        local = datetime.now(UTC).astimezone(ZoneInfo(area.timezone))
        period = reports.Period.month(f"{local.year:04d}-{local.month:02d}")
    else:
        period = reports.Period.month(args.month.strip())

    template = args.out or DEFAULT_OUT.replace("{reports_dir}", settings.api.reports_dir.replace("{", "{{").replace("}", "}}"))
    out = reports.output_dir(template, area=area.name, period=period)
    check_out_dir(out)
    try:
        if args.api:
            import httpx

            token = os.environ.get("DECI_API_TOKEN")
            headers = {"Authorization": f"Bearer {token}"} if token else {}
            try:
                with httpx.Client(base_url=args.api.rstrip("/"), headers=headers, timeout=60.0) as client:
                    data = reports.data_from_api(client, area.name, period, settings=settings)
            except httpx.TransportError as exc:
                from ingest.errors import SourceError

                raise SourceError(f"--api {args.api}: cannot reach the API ({exc}); is `deci serve` running?") from None
        elif args.method == "pandas":
            data = reports.data_from_store(settings, area.name, period)
        else:
            data = reports.data_from_aggregates(settings, area.name, period)
        summary = reports.write_report(data, out)
    except reports.NoData as exc:
        print(f"deci report: no data: {exc.message}", file=sys.stderr)
        return 3
    except OSError as exc:  # full disk, a folder made read-only meanwhile, ...
        raise InputError(f"--out {out}: cannot write the report ({exc.strerror or exc}); choose another folder "
                         "with --out DIR", details={"parameter": "out"}) from None
    tot = summary["total"]
    partial = (f" (partial: {tot['minutes']:,} of {tot['minutes_in_period']:,} minutes)"
               if tot["minutes"] < tot["minutes_in_period"] else "")
    print(
        f"deci report: {area.name} {period.label}{partial}: {tot['minutes']} minutes, mean ln DECI "
        f"{tot['mean']:.4f} -> {out}/report.html",
        file=sys.stderr,
    )
    return 0


def check_out_dir(out: Path) -> None:
    """Refuse an ``--out`` that cannot become a folder of report files, before anything is computed.

    Raises
    ------
    InputError
        ``out`` is an existing file, lies below a file, or below a folder this user cannot write.
    """
    import os

    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: is an existing file, not a folder; the report writes report.json, "
                         "report.csv, report.html and the charts into a folder: give a folder path",
                         details={"parameter": "out"})
    parent = out
    while not parent.exists():
        if parent.parent == parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise InputError(f"--out {out}: {parent} is a file, so no folder can be made below it; give another path",
                         details={"parameter": "out"})
    target = out if out.exists() else parent
    if not os.access(target, os.W_OK | os.X_OK):
        raise InputError(f"--out {out}: {target} is not writable by this user; give a folder you can write",
                         details={"parameter": "out"})


def _run_all_areas(args: argparse.Namespace, settings: Any) -> int:
    """`deci report --all-areas`: the comparison report of every configured area (service.reports_areas)."""
    from datetime import UTC, datetime

    from service import reports, reports_areas

    if args.api or args.method != "sql":
        raise InputError("--all-areas reads the store itself: leave out --api and --method")
    now = datetime.now(UTC)   # 'previous' and 'current' are UTC months here: the areas' zones differ
    month = (args.month or "").strip().lower()
    if args.year:
        period = reports.Period.year(args.year)
    elif month == "previous":
        period = reports.Period.previous_month(now, "UTC")
    elif month == "current":
        period = reports.Period.month(f"{now:%Y-%m}")
    else:
        period = reports.Period.month(args.month.strip())
    template = args.out or DEFAULT_OUT.replace("{reports_dir}", settings.api.reports_dir.replace("{", "{{").replace("}", "}}"))
    out = reports_areas.output_dir(template, period=period, settings=settings)
    check_out_dir(out)
    try:
        summary = reports_areas.write_comparison(reports_areas.areas_from_store(settings, period), period, out)
    except reports.NoData as exc:
        print(f"deci report: no data: {exc.message}", file=sys.stderr)
        return 3
    print(
        f"deci report: {len(summary['areas'])} areas {period.label}: most minutes at elevated/high level: "
        f"{summary['ranking_by_level'][0]} -> {out}/report.html",
        file=sys.stderr,
    )
    return 0
