"""The input counters of one UTC minute: one type from the decoder to the stored ``ingest_stats`` row.

:class:`ingest.nmea.NmeaDecoder` counts each minute of report time in a
:class:`MinuteCounts` (:meth:`~ingest.nmea.NmeaDecoder.take_minute_counts`);
the live worker adds its ``late`` reports to the same object, and the
pipeline turns them into ``ingest_stats`` rows. Minutes are keyed by their
start in unix milliseconds (:func:`ingest.units.floor_minute_ms`).

Examples
--------
>>> c = MinuteCounts(messages=2, positions=1)
>>> c.reject("not_ais")
>>> c.add(MinuteCounts(messages=1, late=1, rejected=1, rejects=Counter({"bad_checksum": 1})))
>>> c.messages, c.late, c.rejected, c.rejects_json()
(3, 1, 2, '{"bad_checksum": 1, "not_ais": 1}')
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(slots=True)
class MinuteCounts:
    """What one minute of input held, by kind.

    ``messages`` counts complete AIS messages (duplicates included), ``positions`` and
    ``statics`` the records made, ``duplicates`` the repeated receptions, ``late`` the reports
    that reached a live worker after their minute was closed, ``rejected`` every reject and
    ``rejects`` the same by reason (so ``rejected == sum(rejects.values())``), and ``warnings``
    the field warnings by reason (reports kept with a field set to null, not in ``rejected``;
    :data:`ingest.records.FIELD_WARNINGS`).
    """

    messages: int = 0
    positions: int = 0
    statics: int = 0
    duplicates: int = 0
    late: int = 0
    rejected: int = 0
    rejects: Counter[str] = field(default_factory=Counter)
    warnings: Counter[str] = field(default_factory=Counter)

    def warn(self, reason: str, n: int = 1) -> None:
        """Count ``n`` field warnings of ``reason`` (the report was kept)."""
        self.warnings[reason] += n

    def reject(self, reason: str, n: int = 1) -> None:
        """Count ``n`` rejects of ``reason``."""
        self.rejected += n
        self.rejects[reason] += n

    def add(self, other: MinuteCounts) -> None:
        """Add ``other``'s counts to these."""
        self.messages += other.messages
        self.positions += other.positions
        self.statics += other.statics
        self.duplicates += other.duplicates
        self.late += other.late
        self.rejected += other.rejected
        self.rejects.update(other.rejects)
        self.warnings.update(other.warnings)

    def rejects_json(self) -> str:
        """The rejects by reason as the stored JSON object (reasons in name order)."""
        return json.dumps(dict(sorted(self.rejects.items())))

    def warnings_json(self) -> str:
        """The field warnings by reason as the stored JSON object (reasons in name order)."""
        return json.dumps(dict(sorted(self.warnings.items())))

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> MinuteCounts:
        """The counts of a stored ``ingest_stats`` row (``rejects_json`` as text or as a mapping)."""
        rejects = row["rejects_json"]
        by_reason = json.loads(rejects) if isinstance(rejects, str) else dict(rejects or {})
        warned = row.get("warnings_json", "{}")
        warnings = json.loads(warned) if isinstance(warned, str) else dict(warned or {})
        return cls(
            messages=int(row["messages"]), positions=int(row["positions"]), statics=int(row["statics"]),
            duplicates=int(row["duplicates"]), late=int(row["late"]), rejected=int(row["rejected"]),
            rejects=Counter(by_reason), warnings=Counter(warnings),
        )


def add_counts(totals: dict[int, MinuteCounts], counts: Mapping[int, MinuteCounts]) -> None:
    """Add per-minute ``counts`` (minute start, unix ms -> counts) to the running ``totals``."""
    for minute_ms, c in counts.items():
        total = totals.get(minute_ms)
        if total is None:
            totals[minute_ms] = total = MinuteCounts()
        total.add(c)
