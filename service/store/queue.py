"""Closed minutes waiting for the store: written in order, retried with backoff, never dropped.

The live worker closes a minute, then hands it to a :class:`WriteQueue`. A write that fails
with a :class:`~ingest.errors.StoreError` (disk full, read-only folder, database locked, ...)
leaves the batch in the queue; the next :meth:`WriteQueue.flush` after the backoff writes
everything still waiting, oldest first, in one store write. While writes fail:

* one error is logged per fault (what broke and how to fix it), retries are logged at
  INFO only, and the recovery is logged with how many minutes it wrote;
* the component ``store`` of the health board (:mod:`service.status`) is ``degraded`` for a
  fault that often passes by itself (locked, unreachable, I/O error) and ``down`` for the
  others, or once the fault has lasted ``store.down_after_s`` (``/readyz`` answers 503 while a
  component is down); it is ``ok`` again after the first write that works;
* the waits between retries double from ``store.retry_min_s`` to ``store.retry_max_s``;
* at most ``store.max_pending_minutes`` closed minutes wait. When the queue is full,
  :meth:`WriteQueue.flush` does not return until the write works (or the stop event is set):
  the caller stops reading its source (backpressure) instead of dropping minutes.

Nothing here knows about minutes beyond their count: the caller gives the function that
writes a list of batches (rows and checkpoint) and publishes what :meth:`flush` returns.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pandas as pd

from ingest.errors import StoreError
from service.store.faults import TRANSIENT

log = logging.getLogger("deci.store")

COMPONENT = "store"
"""The health-board component of the store writer."""


@dataclass
class Batch:
    """The rows of the closed minutes ``[start_ms, end_ms)`` (unix ms), not yet stored."""

    start_ms: int
    end_ms: int
    minutes: pd.DataFrame
    ships: pd.DataFrame | None
    stats: pd.DataFrame | None

    @property
    def n_minutes(self) -> int:
        return (self.end_ms - self.start_ms) // 60_000


class WriteQueue:
    """Batches of closed minutes between the worker and the store (see the module docstring).

    Parameters
    ----------
    write : callable
        ``write(batches)`` stores the batches (oldest first) and their checkpoint; raises
        :class:`StoreError` on a storage fault (anything else propagates: a bug is not retried).
    board : StatusBoard
        Where the ``store`` component is reported.
    retry_min_s, retry_max_s : float
        First and longest wait between retries.
    down_after_s : float
        A passing fault is reported down after this long.
    max_pending_minutes : int
        Closed minutes that may wait; past it :meth:`flush` blocks (backpressure).
    notices : callable, optional
        Returns messages to report as ``degraded`` after a write that worked (the store
        kept an unreadable Parquet file aside, say); an empty list means all is well.
    clock : callable
        Monotonic seconds (tests may pass their own).
    """

    def __init__(
        self,
        write: Callable[[list[Batch]], None],
        *,
        board: Any,
        retry_min_s: float = 1.0,
        retry_max_s: float = 60.0,
        down_after_s: float = 30.0,
        max_pending_minutes: int = 1440,
        notices: Callable[[], list[str]] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._write = write
        self.board = board
        self.retry_min_s = float(retry_min_s)
        self.retry_max_s = max(float(retry_max_s), self.retry_min_s)
        self.down_after_s = float(down_after_s)
        self.max_pending_minutes = int(max_pending_minutes)
        self._notices = notices or (lambda: [])
        self._clock = clock
        self._pending: deque[Batch] = deque()
        self.pending_minutes = 0
        self.failures = 0
        """Failed write attempts so far."""
        self.error: StoreError | None = None
        """The fault of the current episode (None while writes work)."""
        self._failing_since: float | None = None
        self._delay_s = self.retry_min_s
        self._retry_at = 0.0
        self._reported: str | None = None  # the board state last set by this queue
        self._full_logged = False

    # ------------------------------------------------------------------ state

    def __len__(self) -> int:
        return len(self._pending)

    @property
    def full(self) -> bool:
        return self.pending_minutes >= self.max_pending_minutes

    @property
    def oldest_start_ms(self) -> int | None:
        return self._pending[0].start_ms if self._pending else None

    def put(self, batch: Batch) -> None:
        """Queue a batch (written by the next :meth:`flush` that is due).

        A batch's stats rows supersede the same ``(source, minute)`` rows of the batch before
        it (each close rewrites the counts of the minutes still open to late reports), so those
        are dropped here: during a long fault each minute's counts are held once, not once per
        waiting batch.
        """
        prev = self._pending[-1] if self._pending else None
        if prev is not None and prev.stats is not None and batch.stats is not None:
            keys = ["source", "minute"]
            newer = pd.MultiIndex.from_frame(batch.stats[keys])
            old = prev.stats
            prev.stats = old.loc[~pd.MultiIndex.from_frame(old[keys]).isin(newer)]
        self._pending.append(batch)
        self.pending_minutes += batch.n_minutes
        if self.error is not None:  # keep the board's count current between retries
            self._report(self.error)

    # ------------------------------------------------------------------ writing

    def flush(self, *, block: bool = False, stop: threading.Event | None = None) -> list[Batch]:
        """Write what waits if a retry is due; returns the batches written (oldest first).

        Parameters
        ----------
        block : bool
            Wait and retry until the write works (the worker's last flush).
        stop : threading.Event, optional
            Ends a blocking wait (one more try is made when it is set).

        A full queue blocks like ``block=True``: the caller's source is not read meanwhile.
        """
        while self._pending:
            stopping = stop is not None and stop.is_set()
            if self._clock() >= self._retry_at or (stopping and block):
                try:
                    self._write(list(self._pending))
                except StoreError as exc:
                    self._failed(exc)
                else:
                    return self._written()
            if stopping or not (block or self.full):
                return []
            if self.full and not self._full_logged:
                self._full_logged = True
                log.error("store: %d closed minutes wait in memory (store.max_pending_minutes = %d): the worker "
                          "stops reading its source until the store takes writes again; none is dropped",
                          self.pending_minutes, self.max_pending_minutes)
                self._report(self.error)
            wait_s = max(0.0, self._retry_at - self._clock())
            if stop is not None:
                stop.wait(wait_s)
            else:
                time.sleep(wait_s)
        return []

    def _failed(self, exc: StoreError) -> None:
        now = self._clock()
        first = self.error is None or self.error.kind != exc.kind
        if self._failing_since is None:
            self._failing_since = now
            self._delay_s = self.retry_min_s
        else:
            self._delay_s = min(self._delay_s * 2, self.retry_max_s)
        self._retry_at = now + self._delay_s
        self.failures += 1
        self.error = exc
        if first:
            log.error("store write failed, %d closed minute(s) kept in memory, retrying (every %g-%g s): %s",
                      self.pending_minutes, self.retry_min_s, self.retry_max_s, exc.message)
        else:
            log.info("store write still failing (%s, attempt %d, next in %.1f s)", exc.kind, self.failures,
                     self._delay_s)
        self._report(exc)

    def _report(self, exc: StoreError | None) -> None:
        if exc is None:
            return
        failing_for = 0.0 if self._failing_since is None else self._clock() - self._failing_since
        down = exc.kind not in TRANSIENT or failing_for >= self.down_after_s or self.full
        state = "down" if down else "degraded"
        self.board.set(COMPONENT, state, exc.message, kind=exc.kind, pending_minutes=self.pending_minutes,
                       retry_in_s=round(self._delay_s, 3), failing_for_s=round(failing_for, 3),
                       backpressure=self.full, **{k: v for k, v in exc.details.items() if k != "kind"})
        self._reported = state

    def _written(self) -> list[Batch]:
        batches = list(self._pending)
        n = self.pending_minutes
        self._pending.clear()
        self.pending_minutes = 0
        if self.error is not None:
            failing_for = self._clock() - (self._failing_since or self._clock())
            log.warning("store: writes work again after %.1f s (%s); wrote %d closed minute(s) from %s to %s",
                        failing_for, self.error.kind, n,
                        pd.Timestamp(batches[0].start_ms, unit="ms", tz="UTC").isoformat(),
                        pd.Timestamp(batches[-1].end_ms, unit="ms", tz="UTC").isoformat())
        recovered_from = self.error.kind if self.error is not None else None
        self.error = None
        self._failing_since = None
        self._delay_s = self.retry_min_s
        self._retry_at = 0.0
        self._full_logged = False
        notices = self._notices()
        if notices:
            self.board.set(COMPONENT, "degraded", "; ".join(notices), notices=len(notices))
            self._reported = "degraded"
        elif self._reported != "ok":
            self.board.ok(COMPONENT, f"writing again after {recovered_from}" if recovered_from else "writing")
            self._reported = "ok"
        return batches
