"""The fast decoder against the pyais one on the same input: the same records, counts, frames and rejects.

:func:`compare_paths` feeds one stream of lines to two
:class:`~ingest.nmea.NmeaDecoder` (``decoder="fast"`` and ``decoder="pyais"``)
and raises :class:`~tests.fuzz.invariants.InvariantError` on the first
difference: the ``deci decode`` JSON lines, the ``--stats`` object, the
position and static frames, the per-minute counts and the rejects by reason.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import pandas as pd

from ingest.nmea import NmeaDecoder, record_to_json
from ingest.records import RejectCounter
from tests.fuzz.invariants import require
from tests.fuzz.nmea_cases import NmeaCase


def _run(
    lines: list[str], receive_ms: list[int | None], options: dict[str, Any], decoder: str, frames: bool
) -> dict[str, Any]:
    rejects = RejectCounter()
    d = NmeaDecoder(rejects=rejects, source="fuzz", decoder=decoder, records=bool(options.get("records", False)),
                    trailing_epoch=bool(options.get("trailing_epoch", False)),
                    dedup_window_s=float(options.get("dedup_window_s", 10.0)),
                    fragment_expiry_s=float(options.get("fragment_expiry_s", 10.0)))  # fmt: skip
    if decoder == "fast":  # in batches, as backfill and deci decode feed it
        for k in range(0, len(lines), 1000):
            d.feed_lines(lines[k : k + 1000], receive_ms[k : k + 1000])
    else:
        for line, rt in zip(lines, receive_ms, strict=True):
            d.feed(line, rt)
    d.finish()
    return {
        "records": [record_to_json(r) for r in d.take_records()] if d.keep_records else [],
        "stats": d.stats.as_dict(),
        "positions": d.take_positions() if frames else None,
        "statics": d.take_statics() if frames else None,
        "minutes": d.take_minute_stats() if frames else d.take_minute_counts(),
        "rejects": dict(rejects.counts),
    }


def compare_paths(case: NmeaCase, *, frames: bool = True) -> Counter[str]:
    """Decode ``case`` with both decoders; raises on any difference; returns the rejects by reason.

    ``frames=False`` compares the per-minute counts as objects and leaves the frames out (pandas
    takes most of the time of a short stream); the records, when the case keeps them, hold the
    same values.
    """
    fast = _run(case.lines, case.receive_ms, case.options, "fast", frames)
    ref = _run(case.lines, case.receive_ms, case.options, "pyais", frames)
    require(fast["stats"] == ref["stats"], "the fast decoder's counts differ from pyais's",
            fast=fast["stats"], pyais=ref["stats"])  # fmt: skip
    if fast["records"] != ref["records"]:
        a, b = fast["records"], ref["records"]
        first = next((i for i in range(min(len(a), len(b))) if a[i] != b[i]), min(len(a), len(b)))
        require(False, "the fast decoder's records differ from pyais's", index=first,
                fast=fast["records"][first : first + 1], pyais=ref["records"][first : first + 1])  # fmt: skip
    if not frames:
        require(fast["minutes"] == ref["minutes"], "the per-minute counts differ")
    for name in ("positions", "statics", "minutes") if frames else ():
        try:
            pd.testing.assert_frame_equal(fast[name], ref[name], check_exact=True)
        except AssertionError as exc:
            require(False, f"the fast decoder's {name} frame differs from pyais's", detail=str(exc)[:500])
    require(fast["rejects"] == ref["rejects"], "the rejects by reason differ", fast=fast["rejects"],
            pyais=ref["rejects"])  # fmt: skip
    return Counter(fast["stats"]["rejected"])
