"""`deci decode`: NMEA AIS files to JSON lines, with reject counts by reason."""

from __future__ import annotations

import argparse
import json
import sys

from ingest.errors import InputError
from service.commands._common import add_config

DESCRIPTION = """\
Decode NMEA 0183 AIS sentences (!AIVDM/!AIVDO, any talker; NMEA 4 tag blocks,
Gatehouse $PGHP lines, leading epochs, trailing USCG/AISHub fields) and print
every position (types 1, 2, 3, 18, 19, 27) and static (5, 19, 24) record as one
JSON object per line, with the keys kind, mmsi, msg_type, time (ISO 8601 UTC or
null when the input carries no time), lat, lon, sog_knots, cog_deg,
heading_deg, nav_status, ship_class, name, ship_type, to_bow_m, to_stern_m,
to_port_m, to_starboard_m, length_m (null where unknown or "not available").
Duplicates (same payload within snapshot.dedup_window_s of its first
reception) are printed once. Every line that gives no record is counted by
reason; --stats writes the counts, --keep-rejects the lines themselves.

When nothing decodes and an input looks like a CSV or Parquet export (a
header row naming columns such as MMSI, LAT, LON), the command says "this
looks like an export; use deci backfill" and exits with status 2, after
writing --stats and --keep-rejects: exports are read by deci backfill, not
decoded here.
"""

EXPORT_COLUMNS = frozenset({"mmsi", "lat", "lon", "latitude", "longitude", "basedatetime", "timestamp", "sog"})
"""Header names (lower case) that mark a CSV export; with ingest.exports' known formats."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "decode",
        help="decode NMEA AIS files to JSON lines (and count rejects by reason)",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "paths",
        nargs="+",
        metavar="PATH",
        help="NMEA file (.gz, .bz2, .zip read transparently), directory (files in name order) or - for stdin",
    )
    p.add_argument(
        "--stats",
        metavar="FILE",
        default=None,
        help='write the counts as JSON: {"messages", "positions", "statics", "duplicates", "ignored": '
        '{type: n}, "untimed", "rejected": {reason: n}} (- for stderr)',
    )
    p.add_argument(
        "--keep-rejects",
        metavar="FILE",
        default=None,
        help="append every rejected line with its reason (JSON lines); default: ingest.rejects_file, if set",
    )
    p.add_argument(
        "--trailing-epoch",
        action="store_true",
        help="take the unix time after the checksum (USCG/AISHub ',1357134218') as the report time "
        "(also ingest.trailing_epoch) "
        "when the line has no tag block, leading epoch or $PGHP",
    )
    p.add_argument(
        "--decoder",
        choices=("fast", "pyais"),
        default=None,
        help="AIS payload decoder: fast (numpy bit slicing, the default) or pyais (the reference); "
        "both give the same output (default: ingest.decoder)",
    )
    add_config(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ingest.nmea import NmeaDecoder, batches, iter_lines, record_to_json
    from ingest.records import RejectCounter
    from service.commands._common import load

    settings = load(args)
    rejects_path = args.keep_rejects or settings.ingest.rejects_file or None
    out = _Output(sys.stdout, keep_counting=bool(args.stats))
    try:
        counter = RejectCounter(rejects_path)
    except OSError as exc:
        option = "--keep-rejects" if args.keep_rejects else "ingest.rejects_file"
        raise InputError(f"{option} {rejects_path}: cannot write it ({exc.strerror or exc}); "
                         "give a file path in a folder you can write") from None
    with counter as rejects:
        decoder = NmeaDecoder(
            dedup_window_s=settings.snapshot.dedup_window_s,
            fragment_expiry_s=settings.ingest.fragment_expiry_s,
            rejects=rejects,
            records=True,
            trailing_epoch=args.trailing_epoch or settings.ingest.trailing_epoch,
            decoder=args.decoder or settings.ingest.decoder,
        )
        heads: dict[str, str] = {}
        for path in args.paths:
            decoder.source = str(path)
            for batch in batches(iter_lines(path)):
                if str(path) not in heads:
                    head = next((line.strip() for line in batch if line.strip()), None)
                    if head is not None:
                        heads[str(path)] = head
                decoder.feed_lines(batch)
                _write(out, decoder.take_records(), record_to_json)
        decoder.finish()
        _write(out, decoder.take_records(), record_to_json)
        out.flush()
    if args.stats:
        text = json.dumps(decoder.stats.as_dict(), indent=2) + "\n"
        if args.stats == "-":
            sys.stderr.write(text)
        else:
            with open(args.stats, "w", encoding="utf-8") as fh:
                fh.write(text)
    if not decoder.stats.positions and not decoder.stats.statics:
        exports = [p for p in map(str, args.paths) if looks_like_export(p, heads.get(p, ""))]
        if exports:
            raise InputError(
                f"{', '.join(exports)}: no AIS sentence decoded ({decoder.stats.lines:,} lines); this looks like "
                f"an export; use deci backfill {exports[0]} to read it (CSV/Parquet exports are read there, "
                "not decoded as NMEA)",
                details={"parameter": "paths"},
            )
    return 0


def looks_like_export(path: str, head: str) -> bool:
    """Whether a file whose first line is ``head`` is a CSV (or Parquet) export rather than NMEA."""
    from ingest.exports import detect_format

    if path.lower().endswith(".parquet") or head.startswith("PAR1"):
        return True
    if head.startswith(("!", "$", "\\")) or head.count(",") < 2:
        return False
    header = [h.strip().strip('"').lstrip("# ") for h in head.split(",")]
    return detect_format(header) is not None or len({h.lower() for h in header} & EXPORT_COLUMNS) >= 2


class _Output:
    """stdout that, when ``keep_counting``, outlives its reader: after ``| head`` closes the pipe
    the records go nowhere, and the input is still read to the end so that --stats counts all of it."""

    def __init__(self, stream, *, keep_counting: bool) -> None:
        self.stream = stream
        self.keep_counting = keep_counting
        self.closed = False

    def _guard(self, call, *args) -> None:
        if self.closed:
            return
        try:
            call(*args)
        except BrokenPipeError:
            if not self.keep_counting:
                raise
            self.closed = True
            silence_stdout()

    def write(self, text: str) -> None:
        self._guard(self.stream.write, text)

    def flush(self) -> None:
        self._guard(self.stream.flush)


def silence_stdout() -> None:
    """Point stdout at /dev/null, so that the exit's flush of a closed pipe says nothing."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    finally:
        os.close(devnull)


def _write(out, records: list[dict], to_json) -> None:
    if records:
        out.write("".join(to_json(r) + "\n" for r in records))
