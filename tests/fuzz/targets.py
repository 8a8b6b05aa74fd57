"""The fuzz targets: how each makes an input from a :class:`~tests.fuzz.draw.Draw`, runs and checks it.

=============  ================================================================
``nmea``       a stream of damaged lines into ``NmeaDecoder.feed``
``nmea_paths`` the same kind of stream through the fast and the pyais decoder,
               which must give the same records, counts, frames and rejects
``nmea_file``  a damaged log file (line ends, encodings, compression) through
               ``iter_lines`` into the decoder
``csv``        a damaged CSV export (every layout, compressed) through ``iter_export``
``parquet``    a Parquet export with odd types and values, maybe damaged
=============  ================================================================

A crash file (and a regression case) is JSON: ``{"target", "case", "note"}``,
``case`` being the target's input as :meth:`to_json` writes it.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.fuzz import export_cases, invariants, nmea_cases
from tests.fuzz.draw import Draw


@dataclass(frozen=True)
class Context:
    """Where a target may write its input file and keep rejects."""

    folder: Path
    tap: invariants.RejectsTap | None = None
    full: bool = True


@dataclass(frozen=True)
class Target:
    name: str
    make: Callable[[Draw], Any]
    run: Callable[[Any, Context], Counter[str]]
    load: Callable[[dict[str, Any]], Any]


def _run_nmea(case: nmea_cases.NmeaCase, ctx: Context) -> Counter[str]:
    return invariants.run_nmea(case, ctx.tap, full=ctx.full)


def _run_paths(case: nmea_cases.NmeaCase, ctx: Context) -> Counter[str]:
    from tests.fuzz.paths import compare_paths

    return compare_paths(case, frames=ctx.full)


def _run_file(case: nmea_cases.FileCase, ctx: Context) -> Counter[str]:
    return invariants.run_nmea_file(case, ctx.folder, ctx.tap)


def _run_export(case: export_cases.ExportCase, ctx: Context) -> Counter[str]:
    return invariants.run_export(case, ctx.folder, ctx.tap)


TARGETS: dict[str, Target] = {
    "nmea": Target("nmea", nmea_cases.nmea_case, _run_nmea, nmea_cases.NmeaCase.from_json),
    "nmea_paths": Target("nmea_paths", nmea_cases.nmea_case, _run_paths, nmea_cases.NmeaCase.from_json),
    "nmea_file": Target("nmea_file", nmea_cases.nmea_file_case, _run_file, nmea_cases.FileCase.from_json),
    "csv": Target("csv", export_cases.export_case, _run_export, export_cases.ExportCase.from_json),
    "parquet": Target("parquet", export_cases.parquet_case, _run_export, export_cases.ExportCase.from_json),
}


def dump_case(target: str, case: Any, note: str = "", *, must_read: bool = False) -> str:
    """The JSON text of a crash or regression file.

    ``must_read``: the input must be read, not refused with a documented error
    (for a regression whose bug was refusing a whole file over one bad row).
    """
    obj = {"target": target, "case": case.to_json(), "note": note, "must_read": must_read}
    return json.dumps(obj, indent=1, ensure_ascii=True) + "\n"


def load_case(text: str) -> tuple[Target, Any, dict[str, Any]]:
    """``(target, case, the file's other fields)`` of a crash or regression file's text."""
    obj = json.loads(text)
    target = TARGETS[obj.pop("target")]
    return target, target.load(obj.pop("case")), obj


def replay(path: Path, folder: Path) -> Counter[str]:
    """Run one crash or regression file through its target's checks (raises on a failure)."""
    target, case, meta = load_case(Path(path).read_text(encoding="utf-8"))
    tap = invariants.RejectsTap(folder / "rejects")
    try:
        got = target.run(case, Context(folder / "input", tap))
    finally:
        tap.close()
    refused = [k for k in got if k.startswith("(")]
    invariants.require(not (meta.get("must_read") and refused), "the input was refused, not read",
                       outcome=refused)
    return got
