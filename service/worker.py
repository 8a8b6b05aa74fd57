"""The pipeline: ingest -> snapshots -> engine -> store, live and in batch.

Both paths use the same code for each step: :class:`ingest.nmea.NmeaDecoder`
(or the export readers) for records, :func:`ingest.snapshots.build_snapshots`
for the snapshots and their radii, :func:`service.compute.compute_minutes` for
DECI, and :class:`service.store.Store` for the writes. Snapshots are causal
(a minute only looks at reports before its end), so a live worker fed a file
in time order and a backfill of the same file write the same rows.

Live (:class:`LiveWorker`)
    A minute ``[m, m + 60 s)`` closes when the feed's time (the newest report
    time seen) passes ``m + 60 s + lateness_s``. Closed minutes are computed,
    written, checkpointed (run ``live:<source>``) and then published to the
    in-process live feed: a minute is announced only once it is stored. A
    storage fault (disk full, read-only folder, database locked, ...) keeps the
    closed minutes in memory and retries with backoff
    (:mod:`service.store.queue`; component ``store`` of the health board); past
    ``store.max_pending_minutes`` waiting the worker stops reading its source
    until the store takes writes again, and drops none. A report for a minute that this run already closed is
    *late*: it is counted (reason ``late``, and in that minute's
    ``ingest_stats.late``), kept as history for the report intervals of later
    minutes, and does not change the closed minute. After a restart the
    worker continues after the last closed minute of its checkpoint; reports
    before it only serve as history (counted as ``before_checkpoint``).

Batch (:func:`backfill`)
    All inputs are read (NMEA logs through the same decoder, one per file;
    CSV/Parquet exports), then processed a calendar month (UTC) at a time with
    the history each month needs. Each finished month is checkpointed under a
    run id made of the inputs and the settings that change results, so a
    rerun after a crash skips finished months and redoes the interrupted one;
    writes are idempotent upserts, so the result equals an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import hashlib
import heapq
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ingest.areas import Area, areas_from_config
from ingest.errors import InputError, SourceError
from ingest.exports import detect_format, iter_export
from ingest.nmea import NmeaDecoder, iter_lines
from ingest.records import Reason, RejectCounter
from ingest.schema import POSITION_COLUMNS, STATIC_COLUMNS, empty_frame
from ingest.snapshots import SnapshotParams, build_snapshots, history_ms
from ingest.vessels import latest_statics
from service import status
from service.compute import compute_minutes
from service.progress import Progress
from service.settings import Settings, redact_url
from service.store import Store, StoreError
from service.store.queue import Batch, WriteQueue
from service.store.schema import STATS_COLUMNS

log = logging.getLogger("deci.worker")

MINUTE_MS = 60_000
ALL_AREAS = "*"
FUTURE_TOLERANCE_MS = 5 * MINUTE_MS
"""Live reports stamped further than this after the wall clock are rejected as ``future_time``."""


# --------------------------------------------------------------------------- shared set-up


@dataclass
class Pipeline:
    """What both paths need: areas, snapshot parameters, the store."""

    settings: Settings
    areas: list[Area]
    params: SnapshotParams
    store: Store

    @property
    def coord_modes(self) -> dict[str, str]:
        return {a.name: a.coord_mode for a in self.areas}

    @classmethod
    def open(cls, settings: Settings, *, area_names: Sequence[str] | None = None, store: Store | None = None) -> Pipeline:
        dumped = settings.model_dump()
        areas = areas_from_config(
            dumped["areas"], settings.config_dir, settings.engine.coord_mode,
            earth_radius_m=settings.engine.earth_radius_m,
        )
        if not areas:
            raise InputError("no [[areas]] configured: add at least one sea area to the config file")
        if area_names:
            known = {a.name for a in areas}
            unknown = [n for n in area_names if n not in known]
            if unknown:
                raise InputError(
                    f"unknown area(s) {', '.join(unknown)}; configured: {', '.join(sorted(known))}",
                    details={"parameter": "area"},
                )
            areas = [a for a in areas if a.name in set(area_names)]
        params = SnapshotParams.from_settings(dumped["snapshot"], dumped["engine"])
        if store is None:
            from service.store import open_store

            store = open_store(settings)
        return cls(settings, areas, params, store)

    def compute(self, positions: pd.DataFrame, statics: pd.DataFrame, start_ms: int, end_ms: int,
                timings: dict[str, float] | None = None):
        """Snapshots of ``[start_ms, end_ms)`` and their per-minute results (seconds added to ``timings``)."""
        t0 = time.perf_counter()
        snaps = build_snapshots(positions, statics, self.areas, self.params, start_ms=start_ms, end_ms=end_ms)
        t1 = time.perf_counter()
        result = compute_minutes(snaps, self.coord_modes)
        if timings is not None:
            timings["snapshots_s"] = timings.get("snapshots_s", 0.0) + t1 - t0
            timings["engine_s"] = timings.get("engine_s", 0.0) + time.perf_counter() - t1
        return result


def _stats_frame(source: str, per_minute: dict[int, list[Any]], minutes_ms: Iterable[int]) -> pd.DataFrame:
    rows = []
    for m in minutes_ms:
        c = per_minute[m]
        rows.append({
            "source": source,
            "minute": pd.Timestamp(m, unit="ms", tz="UTC"),
            "messages": c[0], "positions": c[1], "statics": c[2], "duplicates": c[3],
            "late": c[4], "rejected": c[5], "rejects_json": json.dumps(dict(sorted(c[6].items()))),
        })
    if not rows:
        return empty_frame(STATS_COLUMNS)
    return pd.DataFrame(rows).astype(STATS_COLUMNS)


def _export_stats(source: str, pos: pd.DataFrame, st: pd.DataFrame) -> pd.DataFrame:
    """``ingest_stats`` rows of an export: positions and statics per minute (vectorised)."""
    counts = [
        pd.Series(frame["time_ms"].to_numpy(dtype=np.int64) // MINUTE_MS * MINUTE_MS).value_counts()
        for frame in (pos, st)
    ]
    per = pd.concat(counts, axis=1, keys=["positions", "statics"]).fillna(0).astype(np.int64).sort_index()
    if per.empty:
        return empty_frame(STATS_COLUMNS)
    return pd.DataFrame({
        "source": source, "minute": pd.to_datetime(per.index.to_numpy(), unit="ms", utc=True),
        "messages": per["positions"].to_numpy(), "positions": per["positions"].to_numpy(),  # one row, one message
        "statics": per["statics"].to_numpy(), "duplicates": 0, "late": 0, "rejected": 0, "rejects_json": "{}",
    }).astype(STATS_COLUMNS)


def _no_counts() -> list[Any]:
    """Counters of one minute: messages, positions, statics, duplicates, late, rejected, {reason: n}."""
    return [0, 0, 0, 0, 0, 0, {}]


def _accumulate(per_minute: dict[int, list[Any]], frame: pd.DataFrame) -> None:
    """Add a decoder's ``take_minute_stats()`` frame to running per-minute totals."""
    for row in frame.itertuples(index=False):
        c = per_minute.setdefault(int(row.minute_ms), _no_counts())
        c[0] += int(row.messages)
        c[1] += int(row.positions)
        c[2] += int(row.statics)
        c[3] += int(row.duplicates)
        c[5] += int(row.rejected)
        for reason, n in json.loads(row.rejects_json).items():
            c[6][reason] = c[6].get(reason, 0) + int(n)


# --------------------------------------------------------------------------- live


@dataclass
class LiveStatus:
    """What the live worker has done so far (for logs, tests and /metrics)."""

    lines: int = 0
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
        )
        if publish is None:
            from service.api.feed import publish as feed_publish

            publish = feed_publish
        self.publish = publish
        self.lateness_ms = int(round(s.ingest.lateness_s * 1000))
        self.drain_every = max(1, int(drain_every))
        self.history_ms = history_ms(pipeline.params)
        self.status = LiveStatus()
        self._positions: list[pd.DataFrame] = []
        self._history = empty_frame(POSITION_COLUMNS)
        self._statics = empty_frame(STATIC_COLUMNS)
        self._new_statics: list[pd.DataFrame] = []
        self._per_minute: dict[int, list[Any]] = {}
        self._since_drain = 0
        self.feed_time_ms: int | None = None
        self.next_minute_ms: int | None = None
        self._resume_from_ms: int | None = None
        self._stop: threading.Event | None = None
        self._quarantined_seen = len(pipeline.store.parquet.quarantined)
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
            log.warning("live worker %s resumes after %s", self.run_id, pd.Timestamp(last).isoformat())

    # ------------------------------------------------------------ input

    def feed(self, line: str, receive_time_ms: int | None = None) -> list[pd.DataFrame]:
        """Take one line; returns the minute frames closed because of it (usually none)."""
        self.decoder.feed(line, receive_time_ms)
        self.status.lines += 1
        self._since_drain += 1
        if self._since_drain >= self.drain_every:
            return self.drain()
        return []

    def drain(self, *, final: bool = False) -> list[pd.DataFrame]:
        """Move decoded records into the history and close every minute the feed time allows."""
        self._since_drain = 0
        if final:
            self.decoder.finish()
        pos = self.decoder.take_positions()
        st = self.decoder.take_statics()
        self._add_stats(self.decoder.take_minute_stats())
        if not st.empty:
            self._new_statics.append(st)
        if not pos.empty:
            pos = self._drop_future(pos)
        if not pos.empty:
            t = pos["time_ms"].to_numpy(dtype=np.int64)
            newest = int(t.max())
            self.feed_time_ms = newest if self.feed_time_ms is None else max(self.feed_time_ms, newest)
            if self.next_minute_ms is None:
                self.next_minute_ms = int(t.min()) // MINUTE_MS * MINUTE_MS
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
            end = (horizon // MINUTE_MS) * MINUTE_MS
            if final:
                end = max(end, (self.feed_time_ms // MINUTE_MS + 1) * MINUTE_MS)
            if end > self.next_minute_ms:
                closed = self._close(self.next_minute_ms, end)
        if not closed and len(self._queue):
            closed = self._flush()
        return closed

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

    def _add_stats(self, frame: pd.DataFrame) -> None:
        """Add the decoder's per-minute counts to the running totals.

        A minute that was already written and is no longer in memory (a late report more than an
        hour after it) starts from its stored row, so the upsert adds to it instead of replacing it
        with a partial count. Minutes before the checkpoint of a restart are not counted again.
        """
        if frame.empty:
            return
        if self._resume_from_ms is not None:
            frame = frame.loc[frame["minute_ms"] >= self._resume_from_ms]
        if self.next_minute_ms is not None:
            unreadable = set()
            for m in frame["minute_ms"].tolist():
                if m < self.next_minute_ms and m not in self._per_minute and m not in unreadable:
                    try:
                        self._per_minute[int(m)] = self._stored_stats(int(m))
                    except StoreError as exc:  # a partial count would replace the stored one: skip
                        unreadable.add(m)
                        log.warning("live %s: late counts of %s not added to ingest_stats (%s)", self.run_id,
                                    pd.Timestamp(int(m), unit="ms", tz="UTC").isoformat(), exc.message)
            if unreadable:
                frame = frame.loc[~frame["minute_ms"].isin(unreadable)]
        _accumulate(self._per_minute, frame)

    def _stored_stats(self, minute_ms: int) -> list[Any]:
        at = pd.Timestamp(minute_ms, unit="ms", tz="UTC")
        rows = self.pipeline.store.read_stats(self.source_name, start=at, end=at + pd.Timedelta(minutes=1))
        if rows.empty:
            return _no_counts()
        r = rows.iloc[0]
        rejects = r["rejects_json"]
        rejects = json.loads(rejects) if isinstance(rejects, str) else dict(rejects or {})
        return [int(r["messages"]), int(r["positions"]), int(r["statics"]), int(r["duplicates"]),
                int(r["late"]), int(r["rejected"]), rejects]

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
            minutes, counts = np.unique(t[old] // MINUTE_MS * MINUTE_MS, return_counts=True)
            for m, n in zip(minutes.tolist(), counts.tolist(), strict=True):
                c = self._per_minute.setdefault(int(m), _no_counts())
                c[4] += int(n)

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
        stats = _stats_frame(self.source_name, self._per_minute, done)
        _record_metrics(self.source_name, minutes, stats)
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
        forget_before = (end_ms if oldest is None else oldest) - 60 * MINUTE_MS
        for m in [m for m in self._per_minute if m < forget_before]:
            del self._per_minute[m]
        self.status.close_latency_s.append(time.monotonic() - t0)
        if len(self.status.close_latency_s) > 10_000:
            del self.status.close_latency_s[:5_000]
        return stored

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

        At the end, closed minutes still waiting for the store (a storage fault) are retried
        until they are written or ``stop`` is set; then the ones left are logged as not stored
        (the checkpoint is before them: a restart on the same input computes them again).
        """
        self._stop = stop
        last_drain = time.monotonic()
        for line, received in lines:
            self.feed(line, received)
            now = time.monotonic()
            if now - last_drain >= idle_flush_s:
                self.drain()
                last_drain = now
            if stop is not None and stop.is_set():
                break
        self.drain(final=stop is None or not stop.is_set())
        self.finish_writes()
        self.rejects.flush()
        self.status.rejected = self.rejects.as_dict()
        return self.status


def _concat(frames: list[pd.DataFrame]) -> pd.DataFrame | None:
    """One frame of ``frames`` (empty ones left out unless all are); None for no frame."""
    if not frames:
        return None
    full = [f for f in frames if not f.empty]
    if len(full) <= 1:
        return full[0] if full else frames[0]
    return pd.concat(full, ignore_index=True)


def _record_metrics(source: str, minutes: pd.DataFrame, stats: pd.DataFrame) -> None:
    from service import metrics

    for area, n in minutes["area"].value_counts().items():
        metrics.minute_computed(str(area), int(n))
    if not stats.empty:
        rejects: dict[str, int] = {}
        for text in stats["rejects_json"]:
            for k, v in json.loads(text).items():
                rejects[k] = rejects.get(k, 0) + int(v)
        metrics.ingest_counted(source, messages=int(stats["messages"].sum()),
                               positions=int(stats["positions"].sum()), rejects=rejects)


# --------------------------------------------------------------------------- batch


NMEA_STARTS = ("!", "$", "\\")


def expand_inputs(inputs: Sequence[str]) -> list[Path]:
    """Files, directories (their files in name order) and globs, in the order given."""
    out: list[Path] = []
    for item in inputs:
        matches = sorted(glob.glob(item)) if any(c in item for c in "*?[") else [item]
        if not matches:
            raise SourceError(f"{item}: no file matches this pattern")
        for m in matches:
            p = Path(m)
            if p.is_dir():
                out.extend(sorted(f for f in p.rglob("*") if f.is_file() and not f.name.startswith(".")))
            elif p.is_file():
                out.append(p)
            else:
                raise SourceError(f"{m}: no such file or directory")
    return out


def input_kind(path: Path, mapping: dict[str, str] | None = None) -> str | None:
    """``"nmea"``, ``"export"`` or ``None`` (neither), from the file name and its first data line.

    An export is a Parquet file, or a CSV whose header is a known format or holds the mapped columns.
    """
    name = path.name.lower()
    if name.endswith(".parquet"):
        return "export"
    try:
        for line in iter_lines(path):
            text = line.strip()
            if not text or text.startswith("#") and not text.startswith("# Timestamp"):
                continue  # blank lines and comments (a DMA export's header starts with "# Timestamp")
            head = text.split(" ", 1)
            if text.startswith(NMEA_STARTS) or (len(head) == 2 and head[1].lstrip().startswith(NMEA_STARTS)):
                return "nmea"
            header = [h.strip().strip('"') for h in text.split(",")]
            if detect_format(header) is not None or (mapping and set(mapping.values()) <= set(header)):
                return "export"
            return None
    except (SourceError, UnicodeDecodeError, OSError):
        return None
    return "nmea"


def _timed_lines(index: int, path: Path) -> Iterator[tuple[int, int, int, str]]:
    """``(time key, file index, line number, line)``: a line without its own time takes the last one."""
    from ingest.nmea import line_time_ms

    key = -(1 << 62)
    for n, line in enumerate(iter_lines(path)):
        t = line_time_ms(line)
        if t is not None:
            key = t
        yield key, index, n, line


@dataclass
class BackfillReport:
    """What a backfill read and wrote."""

    files: int = 0
    rows: int = 0
    positions: int = 0
    statics: int = 0
    duplicates: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    months: int = 0
    months_skipped: int = 0
    skipped: list[str] = field(default_factory=list)
    minutes: int = 0
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds spent reading, building snapshots, in the engine and writing the stores."""

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _run_id(files: Sequence[Path], pipeline: Pipeline, start_ms: int | None, end_ms: int | None) -> str:
    h = hashlib.sha256()
    for f in files:
        st = f.stat()
        h.update(f"{f.resolve()}|{st.st_size}|{int(st.st_mtime)}\n".encode())
    h.update(json.dumps({
        "params": pipeline.params.__dict__,
        "areas": [(a.name, a.coord_mode, a.bbox) for a in pipeline.areas],
        "dedup": pipeline.settings.snapshot.dedup_window_s,
        "range": [start_ms, end_ms],
    }, sort_keys=True, default=str).encode())
    return "backfill:" + h.hexdigest()[:32]


def classify_inputs(
    files: Sequence[Path], settings: Settings, report: BackfillReport, explicit: frozenset[Path] = frozenset(),
) -> tuple[list[Path], list[Path]]:
    """The exports and the NMEA logs among ``files``, each in the order given.

    Files named on the command line (``explicit``) must be NMEA or exports; other files found in
    a directory that are neither (a README, say) are skipped with a warning and listed in the report.
    """
    mapping = export_mapping(settings)
    exports: list[Path] = []
    nmea: list[Path] = []
    for path in files:
        kind = input_kind(path, mapping)
        if kind is None:
            if path in explicit:
                raise SourceError(f"{path}: neither an NMEA log nor a CSV/Parquet export")
            log.warning("backfill: skipping %s (neither an NMEA log nor an export)", path)
            report.skipped.append(str(path))
            continue
        report.files += 1
        (nmea if kind == "nmea" else exports).append(path)
    return exports, nmea


def export_mapping(settings: Settings) -> dict[str, str]:
    """The ``[ingest.columns]`` mapping of generic exports (empty: none configured)."""
    return {k: v for k, v in settings.ingest.columns.model_dump().items() if v}


def read_export_file(
    path: Path, mapping: dict[str, str], rejects: RejectCounter, report: BackfillReport,
    progress: Progress | None = None, source: str | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Positions, statics and per-minute ingest counters of one CSV/Parquet export (``report`` counts it).

    ``source`` names the file in ``ingest_stats`` and the rejects file (default: ``path`` as given).
    """
    source = str(path) if source is None else source
    pos_parts, st_parts = [], []
    for part in iter_export(path, columns=mapping or None, rejects=rejects, source=source):
        pos_parts.append(part.positions)
        st_parts.append(part.statics)
        report.rows += part.rows
        report.duplicates += part.duplicates
        if progress is not None:
            progress.update(0, rows=len(part.positions))
    pos = pd.concat(pos_parts, ignore_index=True) if pos_parts else empty_frame(POSITION_COLUMNS)
    st = pd.concat(st_parts, ignore_index=True) if st_parts else empty_frame(STATIC_COLUMNS)
    report.positions += len(pos)
    report.statics += len(st)
    # Per minute, an export gives its positions and statics; a rejected row often has no usable
    # time, so rejects and duplicates are counted per run (the summary), not per minute.
    return pos, st, _export_stats(source, pos, st)


def read_nmea_logs(
    nmea: Sequence[Path], settings: Settings, rejects: RejectCounter, report: BackfillReport,
    source: str | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Positions, statics and per-minute ingest counters of all NMEA logs, through ONE decoder.

    The logs are merged in time order into one decoder, so that a report heard by several
    stations (one log each) counts once (METHOD.md §5): they cannot be decoded apart.
    ``source`` names them in ``ingest_stats`` (default :func:`nmea_source`).
    """
    source = nmea_source(nmea) if source is None else source
    decoder = NmeaDecoder(
        dedup_window_s=settings.snapshot.dedup_window_s,
        fragment_expiry_s=settings.ingest.fragment_expiry_s,
        rejects=rejects, source=source, trailing_epoch=settings.ingest.trailing_epoch,
    )
    feed = decoder.feed
    streams = [_timed_lines(i, p) for i, p in enumerate(nmea)]
    for _, _, _, line in (heapq.merge(*streams) if len(streams) > 1 else streams[0]):
        feed(line)
    decoder.finish()
    pos, st = decoder.take_positions(), decoder.take_statics()
    per_minute: dict[int, list[Any]] = {}
    _accumulate(per_minute, decoder.take_minute_stats())
    report.rows += decoder.stats.lines
    report.duplicates += decoder.stats.duplicates
    report.positions += len(pos)
    report.statics += len(st)
    return pos, st, _stats_frame(source, per_minute, sorted(per_minute))


def nmea_source(nmea: Sequence[Path]) -> str:
    """The ``ingest_stats`` source of a backfill's NMEA logs: the one file, or ``nmea:<common folder>``."""
    return str(nmea[0]) if len(nmea) == 1 else f"nmea:{os.path.commonpath([str(p) for p in nmea])}"


def merge_inputs(
    parts: Sequence[tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]],
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """One positions, statics and stats frame of the inputs' parts, positions in time order.

    Positions keep the order of ``parts`` among equal times (ties: the last received wins).
    """
    pos_all = pd.concat([p[0] for p in parts], ignore_index=True) if parts else empty_frame(POSITION_COLUMNS)
    st_all = pd.concat([p[1] for p in parts], ignore_index=True) if parts else empty_frame(STATIC_COLUMNS)
    stats_all = pd.concat([p[2] for p in parts], ignore_index=True) if parts else empty_frame(STATS_COLUMNS)
    order = np.argsort(pos_all["time_ms"].to_numpy(dtype=np.int64), kind="stable")
    pos_all = pos_all.iloc[order].reset_index(drop=True)
    return pos_all, st_all, stats_all


def read_inputs(
    files: Sequence[Path], settings: Settings, rejects: RejectCounter, report: BackfillReport,
    progress: Progress | None = None, explicit: frozenset[Path] = frozenset(),
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Positions, statics and per-minute ingest counters of every input file.

    Exports are read one by one in the order given, then all NMEA logs together
    (:func:`read_nmea_logs`); see :func:`classify_inputs` for the files that are neither.
    """
    exports, nmea = classify_inputs(files, settings, report, explicit)
    mapping = export_mapping(settings)
    parts = [read_export_file(path, mapping, rejects, report, progress) for path in exports]
    if nmea:
        parts.append(read_nmea_logs(nmea, settings, rejects, report))
    return merge_inputs(parts)


def month_stats(stats: pd.DataFrame, m0: int, m1: int) -> pd.DataFrame:
    """The ``ingest_stats`` rows of the minutes in ``[m0, m1)`` (unix ms)."""
    return stats.loc[(stats["minute"] >= pd.Timestamp(m0, unit="ms", tz="UTC"))
                     & (stats["minute"] < pd.Timestamp(m1, unit="ms", tz="UTC"))]


def write_checkpointed_month(
    pipeline: Pipeline, report: BackfillReport, run_id: str, files: Sequence[Path], done: set[str],
    label: str, m1: int, minutes: pd.DataFrame, ships: pd.DataFrame, stats: pd.DataFrame,
) -> None:
    """Write one month's rows to both stores, then checkpoint it as done (``label`` added to ``done``)."""
    t_store = time.perf_counter()
    pipeline.store.write(minutes, ships, stats)
    report.timings["store_s"] = report.timings.get("store_s", 0.0) + time.perf_counter() - t_store
    done.add(label)
    pipeline.store.set_checkpoint(
        run_id, "backfill", ALL_AREAS,
        pd.Timestamp(m1, unit="ms", tz="UTC").to_pydatetime(),
        {"months": sorted(done), "files": [str(f) for f in files]},
    )
    report.months += 1
    report.minutes += len(minutes)


def month_bounds(start_ms: int, end_ms: int) -> Iterator[tuple[int, int]]:
    """Calendar months (UTC) covering ``[start_ms, end_ms)``, clipped to it."""
    cur = pd.Timestamp(start_ms, unit="ms", tz="UTC").normalize().replace(day=1)
    while True:
        m0 = int(cur.value // 1_000_000)
        if m0 >= end_ms:
            return
        nxt = cur + pd.offsets.MonthBegin(1)
        m1 = int(nxt.value // 1_000_000)
        yield max(m0, start_ms), min(m1, end_ms)
        cur = nxt


def backfill_months(time_ms: np.ndarray, start_ms: int | None, end_ms: int | None) -> list[tuple[int, int]]:
    """The months (UTC, clipped) a backfill computes, given its sorted report times (unix ms).

    From the first report's minute to the end of the last report's minute, within
    ``[start_ms, end_ms)`` when those are given.
    """
    first = int(time_ms[0]) // MINUTE_MS * MINUTE_MS
    last = int(time_ms[-1]) // MINUTE_MS * MINUTE_MS + MINUTE_MS
    lo = first if start_ms is None else max(first, start_ms)
    hi = last if end_ms is None else min(last, end_ms)
    return list(month_bounds(lo, hi)) if hi > lo else []


def _to_ms(value: datetime | str | None) -> int | None:
    if value is None:
        return None
    ts = pd.Timestamp(value)
    ts = ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")
    ms = int(ts.value // 1_000_000)
    return ms // MINUTE_MS * MINUTE_MS


def _month_done(on_month: Callable[[int, int], None], m0: int, m1: int, written: Future[None]) -> None:
    """``on_month(m0, m1)`` once a month's write has succeeded (a failed one re-raises in the caller)."""
    if written.exception() is None:
        on_month(m0, m1)


def submit_month_write(
    writer: ThreadPoolExecutor, pending: Future[None] | None, on_month: Callable[[int, int], None] | None,
    pipeline: Pipeline, report: BackfillReport, run_id: str, files: Sequence[Path], done: set[str],
    label: str, m0: int, m1: int, minutes: pd.DataFrame, ships: pd.DataFrame, stats: pd.DataFrame,
) -> Future[None]:
    """Hand a month to the writer thread once the previous one is written (its failure re-raised here).

    At most one month waits to be written; ``on_month(m0, m1)`` is called after its checkpoint.
    """
    if pending is not None:
        pending.result()
    written = writer.submit(write_checkpointed_month, pipeline, report, run_id, files, done,
                            label, m1, minutes, ships, month_stats(stats, m0, m1))
    if on_month is not None:
        written.add_done_callback(functools.partial(_month_done, on_month, m0, m1))
    return written


@contextlib.contextmanager
def store_faults_explained(report: BackfillReport) -> Iterator[None]:
    """Re-raise a storage fault of a backfill with what was written and how to go on."""
    try:
        yield
    except StoreError as exc:
        raise StoreError(
            f"backfill stopped: {exc.message}. {report.months} month(s) of this run were written and "
            "checkpointed; once the fault is fixed, rerun the same command: finished months are skipped",
            kind=exc.kind, details={**exc.details, "months_written": report.months},
        ) from exc


def backfill(
    settings: Settings,
    inputs: Sequence[str],
    *,
    start: datetime | str | None = None,
    end: datetime | str | None = None,
    area_names: Sequence[str] | None = None,
    progress: bool = True,
    store: Store | None = None,
    on_month: Callable[[int, int], None] | None = None,
) -> BackfillReport:
    """Files -> snapshots -> batch engine -> both stores, a month at a time, resumable.

    Parameters
    ----------
    settings : Settings
    inputs : sequence of str
        Files (NMEA logs, CSV/Parquet exports, compressed), directories, globs.
    start, end : datetime or ISO str, optional
        Only minutes in ``[start, end)`` (UTC when naive).
    area_names : sequence of str, optional
        Only these configured areas.
    progress : bool
        Progress bar on a terminal, log lines otherwise.
    on_month : callable, optional
        Called with each written month's bounds (ms) after its checkpoint.

    Returns
    -------
    BackfillReport
    """
    started = time.monotonic()
    files = expand_inputs(inputs)
    if not files:
        raise SourceError("backfill: no input files given")
    own_store = store is None
    pipeline = Pipeline.open(settings, area_names=area_names, store=store)
    report = BackfillReport()
    rejects = RejectCounter(settings.ingest.rejects_file or None)
    try:
        with store_faults_explained(report):
            start_ms, end_ms = _to_ms(start), _to_ms(end)
            if start_ms is not None and end_ms is not None and end_ms <= start_ms:
                raise InputError("--to must be after --from", details={"parameter": "to"})
            t_read = time.perf_counter()
            with Progress(None, unit="file", desc="reading", enabled=progress) as bar:
                explicit = frozenset(Path(i) for i in inputs if Path(i).is_file())
                positions, statics, stats = read_inputs(files, settings, rejects, report, bar, explicit)
            report.timings["read_s"] = time.perf_counter() - t_read
            report.rejected = rejects.as_dict()
            if positions.empty:
                log.warning("backfill: the inputs hold no timed position report")
                return report
            t = positions["time_ms"].to_numpy(dtype=np.int64)
            run_id = _run_id(files, pipeline, start_ms, end_ms)
            _, state = pipeline.store.get_checkpoint(run_id, ALL_AREAS)
            done = set(state.get("months", []))
            months = backfill_months(t, start_ms, end_ms)
            back = history_ms(pipeline.params)
            # Month N is written by one writer thread while month N+1 is computed: the two cores
            # overlap numpy work with SQLite/Parquet I/O. At most one month waits to be written, and a
            # month is checkpointed only once it is in both stores.
            pending: Future[None] | None = None
            with Progress(len(months), unit="month", desc="backfill", enabled=progress) as bar, \
                    ThreadPoolExecutor(max_workers=1, thread_name_prefix="deci-store") as writer:
                for m0, m1 in months:
                    label = pd.Timestamp(m0, unit="ms", tz="UTC").strftime("%Y-%m")
                    if label in done:
                        report.months_skipped += 1
                        bar.update(1)
                        continue
                    a, b = np.searchsorted(t, [m0 - back, m1], side="left")
                    st_until = statics.loc[statics["time_ms"].to_numpy() < m1] if not statics.empty else statics
                    minutes, ships = pipeline.compute(positions.iloc[a:b], st_until, m0, m1, report.timings)
                    pending = submit_month_write(writer, pending, on_month, pipeline, report, run_id, files, done,
                                                 label, m0, m1, minutes, ships, stats)
                    bar.update(1, rows=int(b - a), minutes=len(minutes))
                if pending is not None:
                    pending.result()
            return report
    finally:
        rejects.close()
        report.seconds = time.monotonic() - started
        if own_store:
            pipeline.store.close()


# --------------------------------------------------------------------------- live drivers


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
        # A file's receive time is not a report time (METHOD.md §6): only live sources stamp lines.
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
) -> LiveStatus:
    """Run a live worker on a source spec (or ``sim`` / ``sim:AREA``, the built-in simulator)."""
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
            start = (now - warmup_minutes * MINUTE_MS) // MINUTE_MS * MINUTE_MS
            worker = LiveWorker(pipeline, f"sim:{area.name}", publish=publish)
            if worker.next_minute_ms is not None and worker.next_minute_ms > start:
                start = worker.next_minute_ms  # continue after what is stored: never recompute a closed minute
            lines: Iterable[tuple[str, int]] = simulated_lines(
                settings, area, start_ms=start,
                speed=settings.simulate.speed if speed is None else speed, stop=stop,
            )
        else:
            decoders: list[NmeaDecoder] = []  # the worker's, once it exists (the lines start after)

            def on_reject(reason: str, head: str) -> None:
                if decoders:
                    decoders[0].reject(reason, head)

            name, lines = source_lines(spec, settings, stop, speed=speed, on_reject=on_reject, board=board)
            worker = LiveWorker(pipeline, name, publish=publish)
            decoders.append(worker.decoder)
        log.warning("live worker %s: writing %s and %s", worker.run_id, redact_url(settings.store.database_url),
                    settings.parquet_dir)
        reporter = threading.Thread(target=_report_status, args=(worker, stop, status_every_s), daemon=True)
        reporter.start()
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
        log.warning("live %s: %d lines, %d positions, %d minutes closed (last %s), %d late, rejects %s",
                    worker.run_id, s.lines, s.positions, s.minutes_closed, last, s.late,
                    json.dumps(worker.rejects.as_dict()))
