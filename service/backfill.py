"""The backfill: historical files -> snapshots -> batch engine -> both stores, a month at a time, resumable.

All inputs are read (NMEA logs through one decoder, merged in time order;
CSV/Parquet exports one by one), then processed a calendar month (UTC) at a
time with the history each month needs (:class:`service.pipeline.Pipeline`).
Each finished month is checkpointed under a run id made of the inputs and the
settings that change results (:class:`BackfillRun`), so a rerun after a crash
skips finished months and redoes the interrupted one; writes are idempotent
upserts, so the result equals an uninterrupted run. :mod:`service.distributed`
runs the same backfill on a Dask cluster through the same :class:`BackfillRun`
(same run id, same checkpoints, same rows).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import heapq
import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ingest.errors import InputError, SourceError
from ingest.exports import iter_export
from ingest.files import expand_inputs
from ingest.nmea import NmeaDecoder, batches, iter_lines, line_time_ms
from ingest.records import RejectCounter
from ingest.schema import POSITION_COLUMNS, STATIC_COLUMNS, empty_frame
from ingest.snapshots import history_ms
from ingest.units import MINUTE_MS, floor_minute_ms
from service.compute import LengthCoverage, position_noise_deg
from service.pipeline import Pipeline, export_mapping, export_stats, input_kind, stats_frame
from service.progress import Progress
from service.risk.monitor import RiskMonitor
from service.settings import Settings
from service.store import Store, StoreError
from service.store.schema import STATS_COLUMNS

log = logging.getLogger("deci.backfill")

ALL_AREAS = "*"
"""The area of a backfill's checkpoint: one per run, for all its areas."""


# --------------------------------------------------------------------------- inputs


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
    alert_events: int = 0
    """Alert state changes (opened, peak, closed) the run's minutes caused (docs/method.md §10)."""
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds spent reading, building snapshots, in the engine and writing the stores."""
    field_warnings: dict[str, int] = field(default_factory=dict)
    """Reports kept with a field set to null, by reason (a COG or heading out of range)."""
    ship_minutes: int = 0
    """Ships summed over the minutes written (``SUM(n_ships)``)."""
    no_length: int = 0
    """Of them, ships of unknown length (``SUM(n_no_length)``): their radius is 0."""
    no_interval: int = 0
    """Of them, ships with no report interval (``SUM(n_no_interval)``)."""
    moving_ship_minutes: int = 0
    """Ship-minutes moving at a speed the radius uses (SOG > 0)."""
    moving_no_length: int = 0
    """Of them, those with no length (:class:`service.compute.LengthCoverage`)."""
    length_warning: str | None = None
    """The warning given (logged once) when more than 20 % of the moving ship-minutes have no length."""

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def count_minutes(self, minutes: pd.DataFrame, ships: pd.DataFrame) -> None:
        """Add one written month's data-quality counts (then :attr:`length_warning` is up to date)."""
        self.ship_minutes += int(minutes["n_ships"].sum())
        self.no_length += int(minutes["n_no_length"].sum())
        self.no_interval += int(minutes["n_no_interval"].sum())
        coverage = LengthCoverage(self.moving_ship_minutes, self.moving_no_length)
        coverage.add(ships)
        self.moving_ship_minutes, self.moving_no_length = coverage.moving, coverage.moving_no_length
        self.length_warning = coverage.warning("backfill")

    def warn_lengths(self) -> None:
        """Log :attr:`length_warning` (once, at the end of the run), if any."""
        if self.length_warning is not None:
            log.warning("%s", self.length_warning)


def explicit_inputs(inputs: Iterable[str]) -> frozenset[Path]:
    """The inputs that name a file (not a directory or a glob): they must be NMEA logs or exports."""
    return frozenset(Path(i) for i in inputs if Path(i).is_file())


def _timed_lines(index: int, path: Path) -> Iterator[tuple[int, int, int, str]]:
    """``(time key, file index, line number, line)``: a line without its own time takes the last one."""
    key = -(1 << 62)
    for n, line in enumerate(iter_lines(path)):
        t = line_time_ms(line)
        if t is not None:
            key = t
        yield key, index, n, line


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
    return pos, st, export_stats(source, pos, st)


def read_nmea_logs(
    nmea: Sequence[Path], settings: Settings, rejects: RejectCounter, report: BackfillReport,
    source: str | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Positions, statics and per-minute ingest counters of all NMEA logs, through ONE decoder.

    The logs are merged in time order into one decoder, so that a report heard by several
    stations (one log each) counts once (docs/method.md §5): they cannot be decoded apart.
    ``source`` names them in ``ingest_stats`` (default :func:`nmea_source`).
    """
    source = nmea_source(nmea) if source is None else source
    decoder = NmeaDecoder(
        dedup_window_s=settings.snapshot.dedup_window_s,
        fragment_expiry_s=settings.ingest.fragment_expiry_s,
        rejects=rejects, source=source, trailing_epoch=settings.ingest.trailing_epoch,
        decoder=settings.ingest.decoder,
    )
    streams = [_timed_lines(i, p) for i, p in enumerate(nmea)]
    merged = heapq.merge(*streams) if len(streams) > 1 else streams[0]
    for batch in batches(item[3] for item in merged):
        decoder.feed_lines(batch)
    decoder.finish()
    pos, st = decoder.take_positions(), decoder.take_statics()
    per_minute = decoder.take_minute_counts()
    report.rows += decoder.stats.lines
    report.duplicates += decoder.stats.duplicates
    report.positions += len(pos)
    report.statics += len(st)
    return pos, st, stats_frame(source, per_minute, sorted(per_minute))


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


# --------------------------------------------------------------------------- months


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
    first = floor_minute_ms(int(time_ms[0]))
    last = floor_minute_ms(int(time_ms[-1])) + MINUTE_MS
    lo = first if start_ms is None else max(first, start_ms)
    hi = last if end_ms is None else min(last, end_ms)
    return list(month_bounds(lo, hi)) if hi > lo else []


def month_label(m0: int) -> str:
    """``YYYY-MM`` of the month starting at ``m0`` (unix ms, UTC): how checkpoints name it."""
    return pd.Timestamp(m0, unit="ms", tz="UTC").strftime("%Y-%m")


def month_stats(stats: pd.DataFrame, m0: int, m1: int) -> pd.DataFrame:
    """The ``ingest_stats`` rows of the minutes in ``[m0, m1)`` (unix ms)."""
    return stats.loc[(stats["minute"] >= pd.Timestamp(m0, unit="ms", tz="UTC"))
                     & (stats["minute"] < pd.Timestamp(m1, unit="ms", tz="UTC"))]


def to_minute_ms(value: datetime | str | None) -> int | None:
    """The start of the UTC minute of ``value`` (UTC when naive) in unix ms; None for None."""
    if value is None:
        return None
    ts = pd.Timestamp(value)
    ts = ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")
    return floor_minute_ms(int(ts.value // 1_000_000))


def minute_range(start: datetime | str | None, end: datetime | str | None) -> tuple[int | None, int | None]:
    """``--from`` and ``--to`` as minute starts (unix ms); the end must be after the start."""
    start_ms, end_ms = to_minute_ms(start), to_minute_ms(end)
    if start_ms is not None and end_ms is not None and end_ms <= start_ms:
        raise InputError("--to must be after --from", details={"parameter": "to"})
    return start_ms, end_ms


# --------------------------------------------------------------------------- the run


def backfill_run_id(files: Sequence[Path], pipeline: Pipeline, start_ms: int | None, end_ms: int | None) -> str:
    """``backfill:<hash>`` of the input files (path, size, time), the settings that change results and the range.

    Where the work runs is not part of it: an in-process run and a Dask run of the same inputs resume each other.
    """
    h = hashlib.sha256()
    for f in files:
        st = f.stat()
        h.update(f"{f.resolve()}|{st.st_size}|{int(st.st_mtime)}\n".encode())
    h.update(json.dumps({
        "params": pipeline.params.__dict__,
        "areas": [(a.name, a.coord_mode, a.bbox) for a in pipeline.areas],
        "dedup": pipeline.settings.snapshot.dedup_window_s,
        "range": [start_ms, end_ms],
        # only when on, so that runs made before the option keep their ids
        **({"noise_deg": noise} if any((noise := position_noise_deg(pipeline.settings)).values()) else {}),
    }, sort_keys=True, default=str).encode())
    return "backfill:" + h.hexdigest()[:32]


@dataclass
class BackfillRun:
    """One backfill: its id and range, its input files, the months finished so far, its report, its store.

    Months are written by one writer thread (:meth:`writing`) while the next one is computed:
    :meth:`submit_month` hands a month over once the previous one is written, so at most one
    month waits, and a month is checkpointed (:meth:`write_month`) only once it is in both stores.

    Parameters
    ----------
    pipeline : Pipeline
        Areas, snapshot parameters and the store written to.
    files : list of Path
        The input files, in the order read (named in the checkpoint).
    run_id : str
        :func:`backfill_run_id` of the files, the pipeline and the range.
    done : set of str
        Labels (``YYYY-MM``) of the months written and checkpointed, this run's and earlier ones'.
    report : BackfillReport
        Counts months and minutes written and the seconds spent writing.
    start_ms, end_ms : int, optional
        The range of minutes (unix ms), as given.
    on_month : callable, optional
        Called with each written month's bounds (ms) after its checkpoint (in the writer thread).
    monitor : RiskMonitor, optional
        Evaluates context and alert rules on each month once written (the live worker's rules).
    """

    pipeline: Pipeline
    files: list[Path]
    run_id: str
    done: set[str]
    report: BackfillReport
    start_ms: int | None = None
    end_ms: int | None = None
    on_month: Callable[[int, int], None] | None = None
    monitor: RiskMonitor | None = None
    _writer: ThreadPoolExecutor | None = field(default=None, init=False, repr=False)
    _pending: Future[None] | None = field(default=None, init=False, repr=False)

    @classmethod
    def resume(
        cls, pipeline: Pipeline, files: Sequence[Path], report: BackfillReport, *,
        start_ms: int | None = None, end_ms: int | None = None, on_month: Callable[[int, int], None] | None = None,
        monitor: RiskMonitor | None = None,
    ) -> BackfillRun:
        """The run of ``files`` over ``[start_ms, end_ms)``, with the months its checkpoint lists as done."""
        run_id = backfill_run_id(files, pipeline, start_ms, end_ms)
        _, state = pipeline.store.get_checkpoint(run_id, ALL_AREAS)
        return cls(pipeline, list(files), run_id, set(state.get("months", [])), report,
                   start_ms=start_ms, end_ms=end_ms, on_month=on_month, monitor=monitor)

    @property
    def store(self) -> Store:
        return self.pipeline.store

    def months(self, time_ms: np.ndarray) -> list[tuple[int, int]]:
        """The months this run computes, given its sorted report times (:func:`backfill_months`).

        The store is told the last minute of the last one (:meth:`service.store.Store.expect_until`):
        per-ship rows too old for its SQL window by then go to Parquet only, not into SQL and out again.
        """
        months = backfill_months(time_ms, self.start_ms, self.end_ms)
        if months:
            self.store.expect_until(pd.Timestamp(months[-1][1] - MINUTE_MS, unit="ms", tz="UTC"))
        return months

    def finished(self, m0: int) -> bool:
        """Whether the month starting at ``m0`` is already written and checkpointed."""
        return month_label(m0) in self.done

    def write_month(self, m0: int, m1: int, minutes: pd.DataFrame, ships: pd.DataFrame, stats: pd.DataFrame) -> None:
        """Write one month's rows to both stores, then checkpoint it as done (its label added to ``done``)."""
        t_store = time.perf_counter()
        self.store.write(minutes, ships, stats)
        if self.monitor is not None:  # before the checkpoint: a month is done once its alerts are too
            events = self.monitor.observe(minutes, ships, until=m1, areas=[a.name for a in self.pipeline.areas])
            self.report.alert_events += len(events)
        self.report.timings["store_s"] = self.report.timings.get("store_s", 0.0) + time.perf_counter() - t_store
        self.done.add(month_label(m0))
        self.store.set_checkpoint(
            self.run_id, "backfill", ALL_AREAS,
            pd.Timestamp(m1, unit="ms", tz="UTC").to_pydatetime(),
            {"months": sorted(self.done), "files": [str(f) for f in self.files]},
        )
        self.report.months += 1
        self.report.minutes += len(minutes)
        self.report.count_minutes(minutes, ships)

    @contextlib.contextmanager
    def writing(self) -> Iterator[BackfillRun]:
        """The writer thread of :meth:`submit_month`.

        On a normal exit, waits for the last month's write (its failure re-raised); on an error,
        lets the month being written finish, then the error goes on.
        """
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="deci-store") as writer:
            self._writer, self._pending = writer, None
            try:
                yield self
                if self._pending is not None:
                    self._pending.result()
            finally:
                self._writer, self._pending = None, None

    def submit_month(self, m0: int, m1: int, minutes: pd.DataFrame, ships: pd.DataFrame, stats: pd.DataFrame) -> None:
        """Hand a month to the writer thread once the previous one is written (its failure re-raised here).

        ``stats`` may hold every minute of the run: the month's rows are taken (:func:`month_stats`).
        """
        if self._writer is None:
            raise RuntimeError("BackfillRun.submit_month outside BackfillRun.writing()")
        if self._pending is not None:
            self._pending.result()
        written = self._writer.submit(self.write_month, m0, m1, minutes, ships, month_stats(stats, m0, m1))
        if self.on_month is not None:
            written.add_done_callback(functools.partial(_month_done, self.on_month, m0, m1))
        self._pending = written


def _month_done(on_month: Callable[[int, int], None], m0: int, m1: int, written: Future[None]) -> None:
    """``on_month(m0, m1)`` once a month's write has succeeded (a failed one re-raises in the caller)."""
    if written.exception() is None:
        on_month(m0, m1)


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


# --------------------------------------------------------------------------- the in-process backfill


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
    deliver_alerts: bool = False,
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
    store : Store, optional
        Write here instead of the settings' store (left open).
    on_month : callable, optional
        Called with each written month's bounds (ms) after its checkpoint.
    deliver_alerts : bool
        Send the alert episodes found to the configured webhooks. Off by default: they are
        stored (``alerts``, ``alert_events``) but a backfill of the past notifies nobody.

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
            start_ms, end_ms = minute_range(start, end)
            t_read = time.perf_counter()
            with Progress(None, unit="file", desc="reading", enabled=progress) as bar:
                positions, statics, stats = read_inputs(files, settings, rejects, report, bar, explicit_inputs(inputs))
            report.timings["read_s"] = time.perf_counter() - t_read
            report.rejected = rejects.as_dict()
            report.field_warnings = rejects.warnings_dict()
            if positions.empty:
                log.warning("backfill: the inputs hold no timed position report")
                return report
            with RiskMonitor(settings, pipeline.store, deliver=deliver_alerts).start() as monitor:
                run = BackfillRun.resume(pipeline, files, report, start_ms=start_ms, end_ms=end_ms,
                                         on_month=on_month, monitor=monitor)
                _compute_months(run, positions, statics, stats, progress=progress)
            report.warn_lengths()
            return report
    finally:
        rejects.close()
        report.seconds = time.monotonic() - started
        if own_store:
            pipeline.store.close()


def _compute_months(
    run: BackfillRun, positions: pd.DataFrame, statics: pd.DataFrame, stats: pd.DataFrame, *, progress: bool = True,
) -> None:
    """Compute and write every month of ``run`` not yet done, in this process.

    ``positions`` in time order; each month gets the reports of ``[m0 - history_ms, m1)`` and
    every static before its end. Month N is written by the writer thread while month N+1 is
    computed: the two cores overlap numpy work with SQLite/Parquet I/O.
    """
    t = positions["time_ms"].to_numpy(dtype=np.int64)
    months = run.months(t)
    back = history_ms(run.pipeline.params)
    with Progress(len(months), unit="month", desc="backfill", enabled=progress) as bar, run.writing():
        for m0, m1 in months:
            if run.finished(m0):
                run.report.months_skipped += 1
                bar.update(1)
                continue
            a, b = np.searchsorted(t, [m0 - back, m1], side="left")
            st_until = statics.loc[statics["time_ms"].to_numpy() < m1] if not statics.empty else statics
            minutes, ships = run.pipeline.compute(positions.iloc[a:b], st_until, m0, m1, run.report.timings)
            run.submit_month(m0, m1, minutes, ships, stats)
            bar.update(1, rows=int(b - a), minutes=len(minutes))
