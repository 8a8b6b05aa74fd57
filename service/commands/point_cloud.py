"""`deci point-cloud`: DECI of a CSV of points for one radius, a sweep, or a radius column."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from ingest.errors import InputError
from service.commands._common import add_config


def parse_radii(text: str) -> list[float]:
    """``"10"``, ``"inf"`` or ``"10,20,inf"`` as a list of radii (>= 0)."""
    out = []
    for part in text.split(","):
        part = part.strip().lower()
        if not part:
            continue
        try:
            value = math.inf if part in ("inf", "+inf", "infinity") else float(part)
        except ValueError:
            raise InputError(f"--radius: {part!r} is not a number or 'inf' (example: --radius 10,20,inf)") from None
        if math.isnan(value) or value < 0:
            raise InputError(f"--radius: {part!r} must be a number >= 0 or 'inf'")
        out.append(value)
    if not out:
        raise InputError("--radius needs at least one value (example: --radius 40)")
    return out


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "point-cloud",
        help="DECI of a CSV of 2-D points",
        description=(
            "Compute the DECI of a CSV of 2-D points (columns x,y by default) for a radius, "
            "a comma-separated sweep of radii (as the thesis's Table 9: 10,20,...,70,inf), "
            "or per-point radii from a column. Prints CSV with the header 'radius,deci,ln_deci,n' and "
            "one row per radius (ln_deci: natural log, n: the number of points; deci and ln_deci empty "
            "when undefined); --per-point prints 'radius,x,y,k,h,deci' (h in nats) per point instead. "
            "A file without data rows is an error."
        ),
    )
    add_config(p)
    p.add_argument("file", metavar="FILE.csv", help="CSV file with a header row ('-' for stdin)")
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--radius", metavar="R", help="a radius, 'inf', or a comma list such as 10,20,inf")
    group.add_argument("--radius-column", metavar="NAME", help="take each point's radius from this column")
    p.add_argument("--x-column", default="x", metavar="NAME", help="column of x (default: x)")
    p.add_argument("--y-column", default="y", metavar="NAME", help="column of y (default: y)")
    p.add_argument("--per-point", action="store_true", help="print per-point x, y, radius, k, h, deci as CSV")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import pandas as pd

    from service.commands._common import load
    from service.engine import compute_deci

    load(args)  # nothing here depends on the settings, but a wrong --config is an error in every subcommand
    source = sys.stdin if args.file == "-" else args.file
    try:
        frame = pd.read_csv(source)
    except FileNotFoundError:
        raise InputError(f"{args.file}: no such file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(f"{args.file}: not a readable CSV ({exc})") from None
    if frame.empty:
        raise InputError(f"{args.file}: no points (the file has a header but no data rows); "
                         "give at least one x,y row")
    for col in (args.x_column, args.y_column) + ((args.radius_column,) if args.radius_column else ()):
        if col not in frame.columns:
            raise InputError(
                f"{args.file}: no column {col!r}; columns are {', '.join(map(str, frame.columns))} "
                "(choose with --x-column/--y-column/--radius-column)"
            )
    try:
        points = frame[[args.x_column, args.y_column]].to_numpy(dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"{args.file}: x and y must be numbers ({exc})") from None
    _require_finite(args.file, f"{args.x_column}/{args.y_column}", np.isfinite(points).all(axis=1))
    if args.radius_column:
        try:
            column = frame[args.radius_column].to_numpy(dtype=np.float64)
        except ValueError as exc:
            raise InputError(f"{args.file}: --radius-column {args.radius_column!r} must hold numbers ({exc})") from None
        _require_finite(args.file, f"radius column {args.radius_column!r}", ~np.isnan(column) & (column >= 0), ">= 0 or inf")
        sweeps: list[tuple[Any, Any]] = [("column", column)]
    else:
        sweeps = [(r, r) for r in parse_radii(args.radius)]

    out = sys.stdout
    if args.per_point:
        out.write("radius,x,y,k,h,deci\n")
    else:
        out.write("radius,deci,ln_deci,n\n")
    for label, radii in sweeps:
        res = compute_deci(points, radii)
        if args.per_point:
            table = pd.DataFrame(
                {
                    "radius": np.broadcast_to(np.asarray(radii, dtype=np.float64), (res.n,)),
                    "x": points[:, 0],
                    "y": points[:, 1],
                    "k": res.neighbours,
                    "h": res.entropy,
                    "deci": res.values,
                }
            )
            table.to_csv(out, header=False, index=False, lineterminator="\n")  # floats round-trip
        else:
            index = "" if res.index is None else repr(res.index)
            ln = "" if res.ln_index is None else repr(res.ln_index)
            out.write(f"{label},{index},{ln},{res.n}\n")
    return 0


def _require_finite(file: str, what: str, ok, expected: str = "finite numbers") -> None:
    """InputError naming the CSV data rows (1 = first row after the header) that fail ``ok``."""
    import numpy as np

    bad = np.flatnonzero(~ok)
    if bad.size:
        shown = ", ".join(str(int(i) + 1) for i in bad[:5]) + (", ..." if bad.size > 5 else "")
        raise InputError(
            f"{file}: {what} must be {expected}; {bad.size} row(s) are not (data rows {shown}): fix or drop them"
        )
