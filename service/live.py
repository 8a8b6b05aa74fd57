"""The live worker: a stream of NMEA lines -> closed, stored, published minutes.

A minute ``[m, m + 60 s)`` closes when the feed's time (the newest report
time seen) passes ``m + 60 s + lateness_s``. Closed minutes are computed
(:class:`service.pipeline.Pipeline`), written, checkpointed (run
``live:<source>``) and then published to the in-process live feed: a minute
is announced only once it is stored. A storage fault (disk full, read-only
folder, database locked, ...) keeps the closed minutes in memory and retries
with backoff (:mod:`service.store.queue`; component ``store`` of the health
board); past ``store.max_pending_minutes`` waiting the worker stops reading
its source until the store takes writes again, and drops none. A report for
a minute that this run already closed is *late*: it is counted (reason
``late``, and in that minute's ``ingest_stats.late``), kept as history for
the report intervals of later minutes, and does not change the closed
minute. After a restart the worker continues after the last closed minute of
its checkpoint; reports before it only serve as history (counted as
``before_checkpoint``).

:class:`LiveWorker` is the worker; :func:`run_live` runs one on a source spec
(:func:`source_lines`) or on the built-in simulator (:func:`simulated_lines`)
and reports its status.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ingest.areas import Area
from ingest.counts import MinuteCounts, add_counts
from ingest.errors import InputError
from ingest.nmea import NmeaDecoder
from ingest.records import Reason, RejectCounter
from ingest.schema import POSITION_COLUMNS, STATIC_COLUMNS, empty_frame
from ingest.snapshots import history_ms
from ingest.units import HOUR_MS, MINUTE_MS, floor_minute_ms
from ingest.vessels import latest_statics
from service import status
from service.compute import LengthCoverage
from service.engine import warm_up
from service.pipeline import Pipeline, StoredMeter, stats_frame
from service.risk.monitor import RiskMonitor
from service.settings import Settings, redact_url
from service.store import StoreError
from service.store.queue import Batch, WriteQueue

log = logging.getLogger("deci.live")

FUTURE_TOLERANCE_MS = 5 * MINUTE_MS
"""Live reports stamped further than this after the wall clock are rejected as ``future_time``."""

LIVE_DRAIN_MIN_S = 0.25
"""``deci ingest`` / ``deci run``'s :class:`LiveWorker` ``drain_min_s``: at most four looks a second.

A live feed of a few thousand lines a second is looked at every quarter second (a minute closes
at most 0.25 s after the line that closes it); a backlog or a replay read faster than real time
closes several minutes per look and writes them in one transaction. A feed that goes quiet
right after a burst is looked at by :meth:`LiveWorker.run`'s idle thread."""

READ_CHECK_LINES = 64
"""Lines :meth:`LiveWorker.run`'s reading loop reads between two looks at the clock (a trickle between
is the idle thread's to look at)."""

LENGTH_WARMUP_MINUTES = 6
"""Closed minutes left out of the run's length coverage: class A ships send their static (type 5)
report every 6 minutes, so a fresh feed's first minutes lack lengths that are on their way."""
NO_LENGTH_BOARD_MESSAGE = (
    "more than 20 % of the moving ships have no length: their search radius is 0 and DECI undercounts; feed "
    "static data (AIS type 5/24, or a length column) or set snapshot.default_length_m")
"""The health board's message of the ``data_quality:<source>`` component while the warning holds."""
LENGTH_CHECK_MINUTES = 10
"""Minutes counted (after the warm-up) before the live worker judges the run's length coverage."""


@dataclass
class LiveStatus:
    """What the live worker has done so far (for logs, tests and /metrics)."""

    lines: int = 0
    """Lines given to the decoder (a line read joins them at the next look, at most ``drain_min_s`` later)."""
    positions: int = 0
    minutes_closed: int = 0
    late: int = 0
    before_checkpoint: int = 0
    last_closed_ms: int | None = None
    close_latency_s: list[float] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    minutes_stored: int = 0
    pending_minutes: int = 0
    """Closed minutes waiting for the store (a storage fault)."""
    store_failures: int = 0
    length_coverage: LengthCoverage = field(default_factory=LengthCoverage)
    """Moving-speed ship-minutes of the run (after the warm-up) and how many had no length."""
    length_warning: str | None = None
    """The run's warning on ships with no length (logged once), or None."""


class LiveWorker:
    """Turns a stream of NMEA lines into closed, stored, published minutes.

    Parameters
    ----------
    pipeline : Pipeline
    source_name : str
        Names the run (``live:<source_name>``) and the ``ingest_stats`` rows.
    publish : callable, optional
        ``publish(area, minute_row)`` for each stored minute (the in-process
        live feed); default :func:`service.api.feed.publish`.
    rejects : RejectCounter, optional
        Shared reject counter (kept in ``ingest.rejects_file`` when set).
    drain_every : int
        Lines between two looks at the decoder's output.
    drain_min_s : float
        Wall-clock seconds at least between two looks (0: every ``drain_every`` lines). A feed
        read faster than real time (a backlog, a replay) then closes several minutes per look and
        writes them in one transaction; a live feed of a few thousand lines a second is looked at
        every ``drain_every`` lines as before (:meth:`run` also looks after ``idle_flush_s`` of
        wall time).
    board : StatusBoard, optional
        Health board for the ``store`` component (default: the process's).
    """

    def __init__(
        self,
        pipeline: Pipeline,
        source_name: str,
        *,
        publish: Callable[[str, dict[str, Any]], None] | None = None,
        rejects: RejectCounter | None = None,
        drain_every: int = 1000,
        drain_min_s: float = 0.0,
        board: status.StatusBoard | None = None,
    ) -> None:
        s = pipeline.settings
        self.pipeline = pipeline
        self.source_name = source_name
        self.run_id = f"live:{source_name}"
        self.rejects = rejects or RejectCounter(s.ingest.rejects_file or None)
        self.decoder = NmeaDecoder(
            dedup_window_s=s.snapshot.dedup_window_s,
            fragment_expiry_s=s.ingest.fragment_expiry_s,
            rejects=self.rejects,
            source=source_name,
            trailing_epoch=s.ingest.trailing_epoch,
            decoder=s.ingest.decoder,
        )
        if publish is None:
            from service.api.feed import publish as feed_publish

            publish = feed_publish
        self.publish = publish
        self.lateness_ms = int(round(s.ingest.lateness_s * 1000))
        self.drain_every = max(1, int(drain_every))
        self.drain_min_s = max(0.0, float(drain_min_s))
        self._last_drain_s = time.monotonic()
        self.history_ms = history_ms(pipeline.params)
        self.status = LiveStatus()
        self._positions: list[pd.DataFrame] = []
        self._history = empty_frame(POSITION_COLUMNS)
        self._statics = empty_frame(STATIC_COLUMNS)
        self._new_statics: list[pd.DataFrame] = []
        self._per_minute: dict[int, MinuteCounts] = {}
        self._since_drain = 0
        self._lock = threading.RLock()  # :meth:`run`'s reading loop, its idle thread and :meth:`reject` take turns
        # Lines read and their receive times, not yet given to the decoder (at the next look). The
        # reading loop appends a line, then its time, without the lock; a look (under it, from either
        # thread) takes as many of each as there are times, so a line and its time go together.
        self._read: deque[str] = deque()
        self._read_ms: deque[int | None] = deque()
        self.feed_time_ms: int | None = None
        self.next_minute_ms: int | None = None
        self._resume_from_ms: int | None = None
        self._stop: threading.Event | None = None
        self._quarantined_seen = len(pipeline.store.parquet.quarantined)
        self._area_names = [a.name for a in pipeline.areas]
        self._meter = StoredMeter(source_name)
        self._board = board or status.board()
        self._coverage_minutes = 0
        self._length_logged = False
        self.monitor = RiskMonitor(s, pipeline.store, deliver=True)
        try:
            self.monitor.start()
        except StoreError as exc:  # a storage fault never stops the worker: the first write starts it
            log.error("alerts: the saved alert state could not be read (%s); evaluating from the first "
                      "minute written", exc.message)
        self._queue = WriteQueue(
            self._write_batches, board=board or status.board(),
            retry_min_s=s.store.retry_min_s, retry_max_s=s.store.retry_max_s,
            down_after_s=s.store.down_after_s, max_pending_minutes=s.store.max_pending_minutes,
            notices=self._store_notices,
        )
        self._restore()

    # ------------------------------------------------------------ checkpoint

    def _restore(self) -> None:
        marks = [self.pipeline.store.get_checkpoint(self.run_id, a.name)[0] for a in self.pipeline.areas]
        known = [m for m in marks if m is not None]
        if marks and len(known) == len(marks):
            last = min(known)
            nxt = int(pd.Timestamp(last).value // 1_000_000) + MINUTE_MS
            self.next_minute_ms = nxt
            self._resume_from_ms = nxt
            log.info("live worker %s resumes after %s", self.run_id, pd.Timestamp(last).isoformat())

    # ------------------------------------------------------------ input

    def feed(self, line: str, receive_time_ms: int | None = None) -> list[pd.DataFrame]:
        """Take one line; returns the minute frames closed because of it (usually none)."""
        self._read.append(line)
        self._read_ms.append(receive_time_ms)
        self._since_drain += 1
        if self._since_drain >= self.drain_every and (
            not self.drain_min_s or time.monotonic() - self._last_drain_s >= self.drain_min_s
        ):
            return self.drain()
        return []

    def drain(self, *, final: bool = False) -> list[pd.DataFrame]:
        """Move decoded records into the history and close every minute the feed time allows."""
        self._since_drain = 0
        self._last_drain_s = time.monotonic()
        self._decode()
        if final:
            self.decoder.finish()
        pos = self.decoder.take_positions()
        st = self.decoder.take_statics()
        self._add_stats(self.decoder.take_minute_counts())
        if not st.empty:
            self._new_statics.append(st)
        if not pos.empty:
            pos = self._drop_future(pos)
        if not pos.empty:
            t = pos["time_ms"].to_numpy(dtype=np.int64)
            newest = int(t.max())
            self.feed_time_ms = newest if self.feed_time_ms is None else max(self.feed_time_ms, newest)
            if self.next_minute_ms is None:
                self.next_minute_ms = floor_minute_ms(int(t.min()))
            self._count_late(t)
            self.status.positions += len(pos)
            # Reports older than any later minute needs (a replay before the checkpoint, very late
            # ones) are counted above but not kept: memory stays bounded by history_ms.
            keep_from = self.next_minute_ms - self.history_ms - MINUTE_MS
            if int(t.min()) < keep_from:
                pos = pos.loc[t >= keep_from]
            if not pos.empty:
                self._positions.append(pos)
        closed = []
        if self.feed_time_ms is not None and self.next_minute_ms is not None:
            horizon = self.feed_time_ms - self.lateness_ms
            end = floor_minute_ms(horizon)
            if final:
                end = max(end, floor_minute_ms(self.feed_time_ms) + MINUTE_MS)
            if end > self.next_minute_ms:
                closed = self._close(self.next_minute_ms, end)
        if not closed and len(self._queue):
            closed = self._flush()
        return closed

    def _decode(self) -> None:
        """Give the decoder the lines read since the last look (one batch: :meth:`NmeaDecoder.feed_lines`).

        Takes exactly the lines there at its start (the reading loop may append meanwhile), in order."""
        n = len(self._read_ms)  # times are appended after their lines
        if n:
            line, ms = self._read.popleft, self._read_ms.popleft
            lines = [line() for _ in range(n)]
            receive = [ms() for _ in range(n)]
            self.status.lines += n
            self.decoder.feed_lines(lines, receive)

    def reject(self, reason: Reason | str, raw: Any = None) -> None:
        """Count input the source dropped (an over-long line) after the lines read before it.

        Called by the source while :meth:`run` waits for its next line: under the worker's lock, as
        the idle thread may be looking at the decoder then."""
        with self._lock:
            self._decode()
            self.decoder.reject(reason, raw)

    def _drop_future(self, pos: pd.DataFrame) -> pd.DataFrame:
        """Reject reports stamped more than ``FUTURE_TOLERANCE_MS`` after the wall clock.

        One such report would otherwise move the feed time ahead, close minutes that are still
        filling, and make every real report after it late.
        """
        t = pos["time_ms"].to_numpy(dtype=np.int64)
        ahead = t > int(time.time() * 1000) + FUTURE_TOLERANCE_MS
        n = int(np.count_nonzero(ahead))
        if not n:
            return pos
        self.rejects.add(Reason.FUTURE_TIME, None, source=self.source_name, n=n)
        return pos.loc[~ahead]

    def _add_stats(self, counts: dict[int, MinuteCounts]) -> None:
        """Add the decoder's per-minute counts to the running totals.

        A minute that was already written and is no longer in memory (a late report more than an
        hour after it) starts from its stored row, so the upsert adds to it instead of replacing it
        with a partial count. Minutes before the checkpoint of a restart are not counted again.
        """
        if not counts:
            return
        if self._resume_from_ms is not None:
            counts = {m: c for m, c in counts.items() if m >= self._resume_from_ms}
        if self.next_minute_ms is not None:
            unreadable = set()
            for m in counts:
                if m < self.next_minute_ms and m not in self._per_minute:
                    try:
                        self._per_minute[m] = self._stored_stats(m)
                        self._meter.known(m, self._per_minute[m])
                    except StoreError as exc:  # a partial count would replace the stored one: skip
                        unreadable.add(m)
                        log.warning("live %s: late counts of %s not added to ingest_stats (%s)", self.run_id,
                                    pd.Timestamp(m, unit="ms", tz="UTC").isoformat(), exc.message)
            if unreadable:
                counts = {m: c for m, c in counts.items() if m not in unreadable}
        add_counts(self._per_minute, counts)

    def _stored_stats(self, minute_ms: int) -> MinuteCounts:
        at = pd.Timestamp(minute_ms, unit="ms", tz="UTC")
        rows = self.pipeline.store.read_stats(self.source_name, start=at, end=at + pd.Timedelta(minutes=1))
        if rows.empty:
            return MinuteCounts()
        return MinuteCounts.from_row(rows.iloc[0])

    def _count_late(self, t: np.ndarray) -> None:
        closed_before = self.next_minute_ms
        if closed_before is None:
            return
        old = t < closed_before
        if not old.any():
            return
        if self._resume_from_ms is not None:
            before_ckpt = t < self._resume_from_ms
            self.status.before_checkpoint += int(np.count_nonzero(before_ckpt))
            old &= ~before_ckpt
        n_late = int(np.count_nonzero(old))
        if n_late:
            self.status.late += n_late
            self.rejects.add(Reason.LATE, None, source=self.source_name, n=n_late)
            minutes, counts = np.unique(floor_minute_ms(t[old]), return_counts=True)
            for m, n in zip(minutes.tolist(), counts.tolist(), strict=True):
                self._per_minute.setdefault(int(m), MinuteCounts()).late += int(n)

    # ------------------------------------------------------------ closing

    def _close(self, start_ms: int, end_ms: int) -> list[pd.DataFrame]:
        t0 = time.monotonic()
        if self._positions:
            self._history = pd.concat([self._history, *self._positions], ignore_index=True)
            self._positions = []
        if self._new_statics:
            self._statics = pd.concat([self._statics, *self._new_statics], ignore_index=True)
            self._new_statics = []
        minutes, ships = self.pipeline.compute(self._history, self._statics, start_ms, end_ms)
        # Of the statics, later minutes need the latest (with a length) at or before end_ms, and all newer ones.
        if not self._statics.empty:
            newer = self._statics["time_ms"].to_numpy(dtype=np.int64) > end_ms
            self._statics = pd.concat(
                [latest_statics(self._statics, at_ms=end_ms), self._statics.loc[newer]], ignore_index=True)
        done = sorted(m for m in self._per_minute if m < end_ms)
        stats = stats_frame(self.source_name, self._per_minute, done)
        self._check_lengths(ships, (end_ms - start_ms) // MINUTE_MS)
        self._queue.put(Batch(start_ms, end_ms, minutes, ships, stats))
        self.status.pending_minutes = self._queue.pending_minutes
        keep_from = end_ms - self.history_ms - MINUTE_MS
        t = self._history["time_ms"].to_numpy(dtype=np.int64)
        if t.size and t.min() < keep_from:
            self._history = self._history.loc[t >= keep_from].reset_index(drop=True)
        self.next_minute_ms = end_ms
        self.status.minutes_closed += (end_ms - start_ms) // MINUTE_MS
        self.status.last_closed_ms = end_ms - MINUTE_MS
        stored = self._flush()
        # Stats of closed minutes stay an hour (late reports still add to them), and while they
        # wait for the store (their stored row is not there to add to), then go.
        oldest = self._queue.oldest_start_ms
        forget_before = (end_ms if oldest is None else oldest) - HOUR_MS
        for m in [m for m in self._per_minute if m < forget_before]:
            del self._per_minute[m]
        self.status.close_latency_s.append(time.monotonic() - t0)
        if len(self.status.close_latency_s) > 10_000:
            del self.status.close_latency_s[:5_000]
        return stored

    def _check_lengths(self, ships: pd.DataFrame, n_minutes: int) -> None:
        """Count the run's moving-speed ships without a length; warn once (log, health board) past the share."""
        seen = self.status.minutes_closed
        if seen + n_minutes <= LENGTH_WARMUP_MINUTES:
            return
        if seen < LENGTH_WARMUP_MINUTES:  # the first counted minutes of this close only
            first = pd.Timestamp(ships["minute"].min()) if not ships.empty else None
            if first is not None:
                skip_to = first + pd.Timedelta(minutes=LENGTH_WARMUP_MINUTES - seen)
                ships = ships.loc[ships["minute"] >= skip_to]
            n_minutes -= LENGTH_WARMUP_MINUTES - seen
        cov = self.status.length_coverage
        cov.add(ships)
        self._coverage_minutes += n_minutes
        if self._coverage_minutes < LENGTH_CHECK_MINUTES:
            return
        message = cov.warning(f"live {self.run_id}")
        component = f"data_quality:{self.source_name}"
        if message is not None:
            if not self._length_logged:  # once per run, even if the share dips below and comes back
                self._length_logged = True
                log.warning("%s", message)
            self.status.length_warning = message
            # one steady message (the figures in details), so the board logs the change once
            self._board.set(component, "degraded", NO_LENGTH_BOARD_MESSAGE, **cov.as_dict())
        elif self.status.length_warning is not None:
            self.status.length_warning = None
            self._board.ok(component, "ship lengths known for the moving ships", **cov.as_dict())

    # ------------------------------------------------------------ storing

    def _flush(self, *, block: bool = False) -> list[pd.DataFrame]:
        """Write the closed minutes that wait (if a retry is due), then publish them; the frames stored."""
        written = self._queue.flush(block=block, stop=self._stop)
        self.status.pending_minutes = self._queue.pending_minutes
        self.status.store_failures = self._queue.failures
        frames = []
        for batch in written:
            self.status.minutes_stored += batch.n_minutes
            for row in batch.minutes.to_dict(orient="records"):
                row["minute"] = row["minute"].to_pydatetime()
                try:
                    self.publish(row["area"], row)
                except Exception:  # a feed problem must never stop the worker  # noqa: BLE001
                    log.exception("publishing minute %s of %s failed", row["minute"], row["area"])
            if not batch.minutes.empty:
                frames.append(batch.minutes)
        return frames

    def _write_batches(self, batches: list[Batch]) -> None:
        """Store the rows of ``batches`` (oldest first) in one write, then checkpoint their end."""
        minutes = _concat([b.minutes for b in batches])
        ships = _concat([b.ships for b in batches if b.ships is not None])
        stats = _concat([b.stats for b in batches if b.stats is not None])
        if stats is not None and len(batches) > 1:  # each close rewrites the last hour's counts: the last wins
            stats = stats.drop_duplicates(["source", "minute"], keep="last")
        self.pipeline.store.write(minutes, ships, stats)
        self._meter.stored(minutes, stats)  # /metrics: what is stored, each row's counts once
        self._meter.forget_before(batches[-1].end_ms - HOUR_MS, keep=lambda m: m in self._per_minute)
        try:
            self.monitor.observe(minutes, ships, until=batches[-1].end_ms, areas=self._area_names)
        except StoreError as exc:  # the minutes are stored: the monitor evaluates them from the store next time
            log.warning("alerts: evaluating minutes up to %s waits for the store (%s)",
                        pd.Timestamp(batches[-1].end_ms, unit="ms", tz="UTC").isoformat(), exc.message)
        checkpoint = pd.Timestamp(batches[-1].end_ms - MINUTE_MS, unit="ms", tz="UTC").to_pydatetime()
        for area in self.pipeline.areas:
            self.pipeline.store.set_checkpoint(self.run_id, "live", area.name, checkpoint,
                                               {"lines": self.status.lines, "late": self.status.late})

    def _store_notices(self) -> list[str]:
        """Unreadable Parquet files the last write kept aside (reported degraded on the board)."""
        kept = self.pipeline.store.parquet.quarantined[self._quarantined_seen:]
        self._quarantined_seen += len(kept)
        return [f"kept unreadable Parquet file {orig} aside as {aside} and rebuilt its day from SQL; "
                "inspect it and delete it when nothing in it is needed" for orig, aside in kept]

    def finish_writes(self) -> list[pd.DataFrame]:
        """Write what still waits for the store, retrying until it works or the stop event is set."""
        stored = self._flush(block=True)
        if len(self._queue):
            log.error("live %s stopped with %d closed minute(s) not stored (%s); the checkpoint is before them, "
                      "so a restart on the same input computes them again", self.run_id,
                      self._queue.pending_minutes, self._queue.error.message if self._queue.error else "no write")
        return stored

    def run(self, lines: Iterable[tuple[str, int | None]], *, stop: threading.Event | None = None,
            idle_flush_s: float = 1.0) -> LiveStatus:
        """Consume ``(line, receive_time_ms)`` pairs until they end or ``stop`` is set.

        The worker looks at the decoder's output every ``drain_every`` lines (at most once per
        ``drain_min_s``) and at least every ``idle_flush_s`` of wall time. When the source goes
        quiet, a thread of the worker's own looks at what was read once ``drain_min_s`` (at least
        0.1 s) has passed, so the last minutes of a burst close without a next line, and retries a
        waiting store write every ``idle_flush_s``; it and the reading loop take turns under one lock.

        At the end, closed minutes still waiting for the store (a storage fault) are retried
        until they are written or ``stop`` is set; then the ones left are logged as not stored
        (the checkpoint is before them: a restart on the same input computes them again).
        """
        self._stop = stop
        warm_up()  # the engine's compiled kernel is ready before the first minute closes
        lock = self._lock
        done = threading.Event()
        idle = threading.Thread(target=self._idle_drains, args=(lock, done, idle_flush_s),
                                name="deci-live-idle", daemon=True)
        idle.start()
        append, append_ms = self._read.append, self._read_ms.append
        every = self.drain_every
        step = min(every, READ_CHECK_LINES)
        n = since = 0  # lines since the last check of the clock; since this loop's last look
        try:
            for line, received in lines:
                append(line)  # no lock: see __init__
                append_ms(received)
                n += 1
                if n >= step:
                    since += n
                    n = 0
                    age_s = time.monotonic() - self._last_drain_s
                    if (since >= every and age_s >= self.drain_min_s) or age_s >= idle_flush_s:
                        with lock:
                            self.drain()
                        since = 0
                    step = min(every - since, READ_CHECK_LINES) if since < every else READ_CHECK_LINES
                if stop is not None and stop.is_set():
                    break
        finally:
            done.set()
            idle.join()
        self.drain(final=stop is None or not stop.is_set())
        self.finish_writes()
        self.monitor.stop()
        self.rejects.flush()
        self.status.rejected = self.rejects.as_dict()
        return self.status

    def _idle_drains(self, lock: threading.RLock, done: threading.Event, idle_flush_s: float) -> None:
        """While :meth:`run` reads: a look when lines or closed minutes wait and the last look is old.

        Old: ``drain_min_s`` (at least 0.1 s) for lines read and not looked at, ``idle_flush_s`` for
        closed minutes waiting for a store retry.
        """
        quiet_s = min(idle_flush_s, max(self.drain_min_s, 0.1))
        while not done.wait(quiet_s / 2):
            age_s = time.monotonic() - self._last_drain_s
            if not ((self._read_ms and age_s >= quiet_s) or (len(self._queue) and age_s >= idle_flush_s)):
                continue
            with lock:
                if done.is_set() or time.monotonic() - self._last_drain_s < quiet_s:
                    continue
                try:
                    self.drain()
                except Exception:  # the reading loop's next look meets the same fault  # noqa: BLE001
                    log.exception("live worker %s: a look while the source was quiet failed", self.run_id)
                    self._last_drain_s = time.monotonic()


def _concat(frames: list[pd.DataFrame]) -> pd.DataFrame | None:
    """One frame of ``frames`` (empty ones left out unless all are); None for no frame."""
    if not frames:
        return None
    full = [f for f in frames if not f.empty]
    if len(full) <= 1:
        return full[0] if full else frames[0]
    return pd.concat(full, ignore_index=True)


# --------------------------------------------------------------------------- drivers


def simulated_lines(
    settings: Settings, area: Area, *, start_ms: int, speed: float, stop: threading.Event,
    duration_s: float | None = None,
) -> Iterator[tuple[str, int]]:
    """The built-in feed: simulated traffic of ``area`` from ``start_ms``.

    Lines whose time has already passed (a warm-up before now) go at once;
    later ones are released when the simulated clock reaches them, the clock
    running ``speed`` times faster than the wall clock (0 = no waiting).
    """
    from ingest.simulate import simulate

    sim = settings.simulate
    wall0 = time.time() * 1000.0
    sim0 = max(float(start_ms), wall0)  # the simulated clock equals the wall clock from now on (times speed)
    for t_ms, line in simulate(area.bbox, ships=sim.ships, seed=sim.seed, start_ms=start_ms, duration_s=duration_s):
        if stop.is_set():
            return
        if speed > 0 and t_ms > sim0:
            due_wall = wall0 + (t_ms - sim0) / speed
            wait_s = (due_wall - time.time() * 1000.0) / 1000.0
            if wait_s > 0 and stop.wait(wait_s):
                return
        yield line, int(time.time() * 1000)


SOURCE_FAULT_COUNTERS = ("connects", "disconnects", "silences", "reconnects", "reconnect_attempts", "outages",
                         "too_long", "decode_errors", "read_errors")
"""Source counters shown with its ``source:<name>`` component on the health board."""
SOURCE_REFRESH_S = 1.0
"""How often the board's figures of a source that is not ok (its outage seconds) are refreshed."""


def source_details(source: Any) -> dict[str, Any]:
    """The figures of a source given with its board state: fault counters, outage seconds."""
    counters = source.counters.as_dict()
    details: dict[str, Any] = {k: counters[k] for k in SOURCE_FAULT_COUNTERS if k in counters}
    if hasattr(source, "outage_s"):
        details["outage_s"] = round(float(source.outage_s()), 3)
    return details


def source_lines(spec: str, settings: Settings, stop: threading.Event, *, speed: float | None = None,
                 on_reject: Callable[[str, str], None] | None = None,
                 board: status.StatusBoard | None = None):
    """``(line, receive_ms)`` pairs of a source spec (see :func:`ingest.sources.open_source`).

    Lines longer than ``ingest.max_line_bytes`` are dropped by the source and passed to
    ``on_reject(reason, head)``. A source that reports its state (TCP) is the component
    ``source:<name>`` of ``board`` (default: the process's board) with its fault counters and
    outage seconds as details; the component is removed when the lines end (a stop on purpose is
    not a fault).
    """
    from ingest.sources import open_source

    ing = settings.ingest
    component: list[str] = []  # set once the source has a name

    def on_state(state: str, message: str) -> None:
        if component:
            (board or status.board()).set(component[0], state, message, **source_details(source))

    source = open_source(
        spec, reconnect_min_s=ing.reconnect_min_s, reconnect_max_s=ing.reconnect_max_s,
        silence_timeout_s=ing.silence_timeout_s, speed=speed, max_line_bytes=ing.max_line_bytes,
        on_reject=on_reject, on_state=on_state,
    )
    name = source.name if hasattr(source, "name") else spec
    component.append(f"source:{name}")

    def lines() -> Iterator[tuple[str, int | None]]:
        # A file's receive time is not a report time (docs/method.md §6): only live sources stamp lines.
        live = bool(getattr(source, "live", True))
        done = threading.Event()

        def watch() -> None:
            last = time.monotonic()
            while not done.wait(0.2):
                if stop.is_set():
                    source.stop()
                    return
                if source.state not in (None, "ok") and time.monotonic() - last >= SOURCE_REFRESH_S:
                    last = time.monotonic()
                    on_state(source.state, source.state_message)  # the outage seconds grow

        threading.Thread(target=watch, name="deci-source-stop", daemon=True).start()
        try:
            with source:
                for line, received in source:
                    yield line, (received if live else None)
        finally:
            done.set()
            if source.state is not None:
                (board or status.board()).remove(component[0])

    return name, lines()


def run_live(
    settings: Settings,
    spec: str,
    *,
    area_names: Sequence[str] | None = None,
    stop: threading.Event | None = None,
    speed: float | None = None,
    warmup_minutes: int = 0,
    publish: Callable[[str, dict[str, Any]], None] | None = None,
    status_every_s: float = 60.0,
    on_ready: Callable[[], None] | None = None,
) -> LiveStatus:
    """Run a live worker on a source spec (or ``sim`` / ``sim:AREA``, the built-in simulator).

    ``on_ready`` is called once the worker is built, before it reads its first line (``deci ingest``
    freezes the start-up's objects then)."""
    stop = stop or threading.Event()
    board = status.board(status.status_dir(settings), process=f"worker-{os.getpid()}")
    board.flush()
    pipeline = Pipeline.open(settings, area_names=area_names)
    try:
        if spec == "sim" or spec.startswith("sim:"):
            name = spec.partition(":")[2] or pipeline.areas[0].name
            area = next((a for a in pipeline.areas if a.name == name), None)
            if area is None:
                raise InputError(f"sim:{name}: no such configured area", details={"parameter": "source"})
            now = int(time.time() * 1000)
            start = floor_minute_ms(now - warmup_minutes * MINUTE_MS)
            worker = LiveWorker(pipeline, f"sim:{area.name}", publish=publish, drain_min_s=LIVE_DRAIN_MIN_S)
            if worker.next_minute_ms is not None and worker.next_minute_ms > start:
                start = worker.next_minute_ms  # continue after what is stored: never recompute a closed minute
            lines: Iterable[tuple[str, int]] = simulated_lines(
                settings, area, start_ms=start,
                speed=settings.simulate.speed if speed is None else speed, stop=stop,
            )
        else:
            decoders: list[LiveWorker] = []  # the worker, once it exists (the lines start after)

            def on_reject(reason: str, head: str) -> None:
                if decoders:
                    decoders[0].reject(reason, head)

            name, lines = source_lines(spec, settings, stop, speed=speed, on_reject=on_reject, board=board)
            worker = LiveWorker(pipeline, name, publish=publish, drain_min_s=LIVE_DRAIN_MIN_S)
            decoders.append(worker)
        log.info("live worker %s: writing %s and %s", worker.run_id, redact_url(settings.store.database_url),
                    settings.parquet_dir)
        reporter = threading.Thread(target=_report_status, args=(worker, stop, status_every_s), daemon=True)
        reporter.start()
        if on_ready is not None:
            on_ready()
        return worker.run(lines, stop=stop)
    finally:
        pipeline.store.close()
        board.close()


def _report_status(worker: LiveWorker, stop: threading.Event, every_s: float) -> None:
    # The heartbeat file must be rewritten well within status.STALE_AFTER_S.
    beat_s = min(every_s, status.STALE_AFTER_S / 3)
    last_log = time.monotonic()
    while not stop.wait(beat_s):
        status.board().flush()
        if time.monotonic() - last_log < every_s:
            continue
        last_log = time.monotonic()
        s = worker.status
        last = "none" if s.last_closed_ms is None else pd.Timestamp(s.last_closed_ms, unit="ms", tz="UTC").isoformat()
        log.info("live %s: %d lines, %d positions, %d minutes closed (last %s), %d late, rejects %s",
                    worker.run_id, s.lines, s.positions, s.minutes_closed, last, s.late,
                    json.dumps(worker.rejects.as_dict()))
