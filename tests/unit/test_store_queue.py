"""The write queue during a long storage fault: each minute's counts held once, the newest written."""

from __future__ import annotations

import pandas as pd

from ingest.errors import StoreError
from service.status import StatusBoard
from service.store.queue import Batch, WriteQueue

T0 = pd.Timestamp("2026-03-01T00:00:00Z")


def _stats(first: int, last: int, messages: int) -> pd.DataFrame:
    """Counts of minutes ``first..last`` (offsets from T0), each with ``messages`` messages."""
    minutes = [T0 + pd.Timedelta(minutes=m) for m in range(first, last + 1)]
    return pd.DataFrame({"source": "tcp", "minute": minutes, "messages": messages})


def test_a_long_fault_keeps_each_minutes_counts_once_and_writes_the_newest():
    written: list[list[Batch]] = []
    failing = {"on": True}

    def write(batches: list[Batch]) -> None:
        if failing["on"]:
            raise StoreError("database is locked", kind="locked")
        written.append(batches)

    queue = WriteQueue(write, board=StatusBoard(None, process="t"), retry_min_s=0.0, retry_max_s=0.0,
                       max_pending_minutes=10_000)
    n = 200
    for i in range(n):
        # close minute i: the counts of the last 60 minutes are rewritten each time (late reports)
        minute = pd.DataFrame({"minute": [T0 + pd.Timedelta(minutes=i)]})
        queue.put(Batch(i * 60_000, (i + 1) * 60_000, minute, None, _stats(max(0, i - 59), i, messages=i)))
        queue.flush()
    held = sum(len(b.stats) for b in queue._pending if b.stats is not None)
    assert held == n  # one row per minute, not 60 per waiting batch
    failing["on"] = False
    queue.flush()
    rows = pd.concat([b.stats for b in written[0] if b.stats is not None])
    assert len(rows) == n and rows["minute"].is_unique
    # minute m was last rewritten by the close of minute min(m + 59, n - 1)
    expected = [min(m + 59, n - 1) for m in range(n)]
    assert rows.sort_values("minute")["messages"].tolist() == expected
    assert len(pd.concat([b.minutes for b in written[0]])) == n
