"""The backfill on a Dask cluster: ``deci backfill --scheduler URL`` or ``--workers N``.

:func:`backfill_distributed` writes the same rows to the same stores as
:func:`service.backfill.backfill`, with the same monthly checkpoints (one
:class:`service.backfill.BackfillRun`: the run id does not depend on where the
work runs, so either kind of run resumes the other), while the reading and the
computing run on Dask workers:

Ingest: one task per input file
    Each CSV/Parquet export is read on a worker by its own task
    (:func:`read_export_task`). The NMEA logs are the exception: all of them
    go through ONE decoder, merged in time order, so that a report heard by
    two stations (one log each) is recognised as a duplicate and counts once
    (docs/method.md §5); decoded apart they would count it twice. So all NMEA logs
    of a run are one task (:func:`read_nmea_task`). The client merges the
    parts in the order the single-process backfill reads them (the exports
    as given, then the NMEA logs), so ties in time break the same way.

Compute: one task per (area, UTC day)
    A partition is one area and one UTC day ``[d0, d1)``, clipped to the
    run's months. Its task (:func:`compute_partition`) builds the snapshots
    of that area alone (:func:`ingest.snapshots.build_snapshots`) and runs
    :func:`service.compute.compute_minutes` on them. It gets the positions
    of ``[d0 - history_ms, d1)`` of the ships that are in the area that day
    (every report of theirs, wherever it is: their report intervals use
    them; other ships cannot change the area's rows): the history makes the
    trailing report-interval window (and held ships) of the first minutes of
    a day the same as in a run that is not cut at midnight. Areas without a
    ship that day get no task. The single-process run
    gives a month every static before the month's end, and a minute's length
    comes from the latest length report at or before the minute's end; a day
    gets what decides those lengths: each ship's latest length report at
    ``d0`` (:func:`ingest.vessels.latest_statics`, kept up to date day by
    day) and the statics of ``(d0, d1]`` (of ``(d0, m1)`` on the last day of
    a month ending at ``m1``, where the single-process run stops).

Memory
    The client holds the merged positions, as the single-process backfill
    does. It sends each (area, day) its slice once (``scatter``; the day's
    statics once, shared by its areas), instead of the whole table to every
    task, and keeps only a few days in flight (:data:`DAYS_IN_FLIGHT_PER_THREAD` per
    worker thread), so the workers hold a few days of input at a time. A
    month's results are kept on the client until a writer thread has
    written them, while the next month is computed.

Writes
    The client writes each finished month to both stores and checkpoints it
    (:meth:`service.backfill.BackfillRun.submit_month`); the frames it writes
    are those of the single-process run (minutes sorted by area and minute,
    ships by area in the config's order, minute and MMSI), so the SQL and
    Parquet results are the same row for row.

Workers need deci installed (the same version) and must see the input files
at the same paths as the client (a shared file system): the client reads
their first lines to tell NMEA from exports and hashes their sizes and times
into the run id. Rejected lines kept for ``ingest.rejects_file`` are sent
back by the workers and appended by the client, in the single-process order.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
import time
import uuid
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ingest.areas import Area
from ingest.errors import ConfigError, DeciError, InputError, SourceError
from ingest.files import expand_inputs
from ingest.records import RejectCounter
from ingest.schema import STATIC_COLUMNS, empty_frame
from ingest.snapshots import SnapshotParams, build_snapshots, history_ms
from ingest.units import DAY_MS
from ingest.vessels import latest_statics
from service.backfill import (
    BackfillReport,
    BackfillRun,
    classify_inputs,
    explicit_inputs,
    merge_inputs,
    minute_range,
    month_label,
    nmea_source,
    read_export_file,
    read_nmea_logs,
    store_faults_explained,
)
from service.compute import compute_minutes, position_noise_deg
from service.pipeline import Pipeline, export_mapping
from service.progress import Progress
from service.risk.monitor import RiskMonitor
from service.settings import Settings
from service.store import Store
from service.store.schema import MINUTE_INPUT_COLUMNS, SHIP_COLUMNS

log = logging.getLogger("deci.distributed")

DEFAULT_CONNECT_TIMEOUT_S = 10.0
"""How long ``--scheduler`` waits for the scheduler (and for its first worker)."""
DAYS_IN_FLIGHT_PER_THREAD = 2
"""Days submitted ahead per worker thread: enough to keep workers busy, few enough to bound memory."""
INSTALL_HINT = "pip install 'deci[dask]'"


# --------------------------------------------------------------------------- tasks (run on workers)


@dataclass
class IngestPart:
    """What one ingest task read: its frames, its counts and its kept rejects."""

    positions: pd.DataFrame
    statics: pd.DataFrame
    stats: pd.DataFrame
    report: BackfillReport
    rejects: dict[str, int] = field(default_factory=dict)
    rejects_jsonl: str = ""
    """The rejects file's lines of this part (``ingest.rejects_file`` set), else empty."""


def _ingest(read: Callable[[RejectCounter, BackfillReport], tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]],
            keep_rejects: bool) -> IngestPart:
    """Run one reader with a fresh report and reject counter; the kept rejects come back as text.

    A worker cannot append to the client's rejects file (it may be on another machine, and
    several workers would interleave), so it keeps them in a file of its own and returns them.
    """
    report = BackfillReport()
    with contextlib.ExitStack() as stack:
        path = None
        if keep_rejects:
            path = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="deci-rejects-"))) / "rejects.jsonl"
        rejects = RejectCounter(path)
        try:
            pos, st, stats = read(rejects, report)
        finally:
            rejects.close()
        text = path.read_text(encoding="utf-8") if path is not None else ""
    return IngestPart(pos, st, stats, report, rejects.as_dict(), text)


def read_export_task(path: str, source: str, mapping: dict[str, str], keep_rejects: bool) -> IngestPart:
    """Read one CSV/Parquet export on a worker (:func:`service.backfill.read_export_file`).

    Parameters
    ----------
    path : str
        Absolute path of the file, as the worker opens it.
    source : str
        The file's name in ``ingest_stats`` and the rejects file (as given to the command).
    mapping : dict
        The ``[ingest.columns]`` mapping (may be empty).
    keep_rejects : bool
        Return the rejected rows as rejects-file lines.
    """
    return _ingest(lambda rejects, report: read_export_file(Path(path), mapping, rejects, report, source=source),
                   keep_rejects)


def read_nmea_task(paths: Sequence[str], source: str, settings: Settings, keep_rejects: bool) -> IngestPart:
    """Decode ALL NMEA logs of a run on one worker, merged in time order through one decoder.

    They stay one task on purpose: a report heard by two stations (one log each) is a
    duplicate only when both lines meet in the same decoder (docs/method.md §5), so decoding the
    logs in separate tasks would count it twice (see :func:`service.backfill.read_nmea_logs`).

    Parameters
    ----------
    paths : sequence of str
        Absolute paths of the logs, in the order given to the command.
    source : str
        Their name in ``ingest_stats`` (:func:`service.backfill.nmea_source` of the paths as given).
    settings : Settings
        For the decoder's settings (deduplication window, fragment expiry, trailing epochs).
    keep_rejects : bool
        Return the rejected lines as rejects-file lines.
    """
    files = [Path(p) for p in paths]
    return _ingest(lambda rejects, report: read_nmea_logs(files, settings, rejects, report, source=source),
                   keep_rejects)


def compute_partition(
    positions: pd.DataFrame, statics: pd.DataFrame, area: Area, params: SnapshotParams,
    start_ms: int, end_ms: int, noise_deg: float = 0.0,
) -> tuple[pd.DataFrame, pd.DataFrame, dict[str, float]]:
    """Per-minute DECI of one area over ``[start_ms, end_ms)`` (one partition, on a worker).

    Parameters
    ----------
    positions : DataFrame
        ``POSITION_COLUMNS`` of ``[start_ms - history_ms(params), end_ms)`` in time order
        (ties in the order received).
    statics : DataFrame
        ``STATIC_COLUMNS`` that decide the lengths of the range's minutes.
    area : Area
    params : SnapshotParams
    start_ms, end_ms : int
        Whole UTC minutes, unix ms.
    noise_deg : float, optional
        The area's position noise ``σ`` in engine coordinates (``engine.position_noise_m``
        converted by :func:`service.compute.position_noise_deg`; 0 = the thesis's index).

    Returns
    -------
    minutes, ships : DataFrame
        As :func:`service.compute.compute_minutes` returns them for this area.
    timings : dict
        Seconds spent building snapshots (``snapshots_s``) and in the engine (``engine_s``).
    """
    t0 = time.perf_counter()
    snaps = build_snapshots(positions, statics, [area], params, start_ms=start_ms, end_ms=end_ms)
    t1 = time.perf_counter()
    minutes, ships = compute_minutes(snaps, {area.name: area.coord_mode},
                                     position_noise_deg={area.name: noise_deg})
    return minutes, ships, {"snapshots_s": t1 - t0, "engine_s": time.perf_counter() - t1}


# --------------------------------------------------------------------------- the cluster


def _import_distributed() -> Any:
    try:
        import dask.distributed
    except ImportError as exc:
        raise ConfigError(
            f"--scheduler and --workers need Dask, which is not installed: {INSTALL_HINT} "
            "(or run the backfill without --scheduler/--workers, in this process)"
        ) from exc
    return dask.distributed


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None,
                connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S) -> Iterator[Any]:
    """A ``dask.distributed.Client``: of the scheduler at ``scheduler``, or of a local cluster.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``).
    workers : int, optional
        Instead, start a ``LocalCluster`` of this many worker processes (one thread each, on
        127.0.0.1) for the duration of the block, and close it after.
    connect_timeout_s : float
        How long to wait for the scheduler, and then for it to have a worker.

    Raises
    ------
    ConfigError
        Dask is not installed.
    SourceError
        The scheduler cannot be reached, or has no worker, within ``connect_timeout_s``.
    """
    if (scheduler is None) == (workers is None):
        raise InputError("give exactly one of --scheduler URL and --workers N", details={"parameter": "scheduler"})
    dd = _import_distributed()
    if workers is not None:
        if workers < 1:
            raise InputError(f"--workers must be at least 1, got {workers}", details={"parameter": "workers"})
        with dd.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                             dashboard_address=None) as cluster, dd.Client(cluster) as client:
            yield client
        return
    fix = (f"start one (`dask scheduler`, then `dask worker {scheduler}` on each machine), check the "
           "address and the firewall, raise --connect-timeout, or use --workers N for a cluster on this machine")
    try:
        client = dd.Client(scheduler, timeout=connect_timeout_s)
    except ValueError as exc:
        raise InputError(f"--scheduler {scheduler!r} is not a Dask scheduler address ({exc}); "
                         "give one like tcp://HOST:8786", details={"parameter": "scheduler"}) from exc
    except OSError as exc:
        raise SourceError(f"cannot reach the Dask scheduler at {scheduler} within {connect_timeout_s:g} s "
                          f"({exc}): {fix}") from exc
    except Exception as exc:  # anything else that answers there is not a Dask scheduler
        raise SourceError(f"no Dask scheduler answers at {scheduler} ({type(exc).__name__}: {exc}): {fix}") from exc
    with client:
        try:
            client.wait_for_workers(1, timeout=connect_timeout_s)
        except TimeoutError as exc:
            raise SourceError(f"the Dask scheduler at {scheduler} has no worker after {connect_timeout_s:g} s: "
                              f"start some with `dask worker {scheduler}`") from exc
        yield client


def _result(future: Any, what: str) -> Any:
    """The result of a task, or a clear error naming what the task was doing."""
    try:
        return future.result()
    except DeciError as exc:
        raise type(exc)(f"{what}: {exc.message}", details=exc.details) from exc
    except Exception as exc:
        raise DeciError(
            f"{what} failed on the Dask cluster: {type(exc).__name__}: {exc}. Fix the cause and run the "
            "same command again: months already written are skipped"
        ) from exc


def _worker_threads(client: Any) -> int:
    return max(1, sum(client.nthreads().values()))


# --------------------------------------------------------------------------- ingest


def _read_on_cluster(
    client: Any, files: Sequence[Path], settings: Settings, report: BackfillReport,
    explicit: frozenset[Path], bar: Progress,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Positions, statics and stats of all inputs, read on the workers (one task per export, one for NMEA)."""
    exports, nmea = classify_inputs(files, settings, report, explicit)
    keep = bool(settings.ingest.rejects_file)
    mapping = export_mapping(settings)
    tasks: list[tuple[str, Any]] = []
    for path in exports:
        fut = client.submit(read_export_task, str(path.resolve()), str(path), mapping, keep,
                            key=f"deci-read-{uuid.uuid4().hex}", pure=False)
        tasks.append((f"reading export {path}", fut))
    if nmea:
        fut = client.submit(read_nmea_task, [str(p.resolve()) for p in nmea], nmea_source(nmea), settings, keep,
                            key=f"deci-read-nmea-{uuid.uuid4().hex}", pure=False)
        tasks.append((f"decoding the NMEA logs {', '.join(map(str, nmea))}", fut))
    what = {fut.key: label for label, fut in tasks}
    parts: dict[str, IngestPart] = {}
    for fut in _import_distributed().as_completed([f for _, f in tasks]):
        part = _result(fut, what[fut.key])
        parts[fut.key] = part
        bar.update(1, rows=part.report.positions)
    ordered = [parts[fut.key] for _, fut in tasks]  # the single-process order: exports as given, then NMEA
    rejected: Counter[str] = Counter()
    for part in ordered:
        for name in ("rows", "positions", "statics", "duplicates"):
            setattr(report, name, getattr(report, name) + getattr(part.report, name))
        rejected.update(part.rejects)
    report.rejected = dict(sorted(rejected.items()))
    if keep:
        target = Path(settings.ingest.rejects_file)
        target.parent.mkdir(parents=True, exist_ok=True)
        with target.open("a", encoding="utf-8") as fh:
            for part in ordered:
                fh.write(part.rejects_jsonl)
    return merge_inputs([(p.positions, p.statics, p.stats) for p in ordered])


# --------------------------------------------------------------------------- partitions


@dataclass(frozen=True)
class Partition:
    """One area over one UTC day (clipped to its month): the unit of work of a task."""

    area: str
    start_ms: int
    end_ms: int

    @property
    def label(self) -> str:
        day = pd.Timestamp(self.start_ms, unit="ms", tz="UTC").strftime("%Y-%m-%d")
        return f"partition area={self.area} day={day} (UTC)"


def days_of(m0: int, m1: int) -> Iterator[tuple[int, int]]:
    """UTC days covering ``[m0, m1)``, clipped to it (unix ms)."""
    d0 = m0
    while d0 < m1:
        d1 = min((d0 // DAY_MS + 1) * DAY_MS, m1)
        yield d0, d1
        d0 = d1


class _StaticsByDay:
    """The statics a day's partitions need, without sending every older static each day.

    A minute's length comes from the ship's latest length report at or before the minute's end
    (:class:`ingest.vessels.StaticHistory`), so for the minutes of ``[d0, d1)`` each ship's latest
    length report at ``d0`` stands for all older ones. That summary is carried forward day by day
    (days must be asked for in time order).
    """

    def __init__(self, statics: pd.DataFrame) -> None:
        t = statics["time_ms"].to_numpy(dtype=np.int64)
        order = np.argsort(t, kind="stable")  # ties keep their order: the last received still wins
        self._statics = statics.iloc[order].reset_index(drop=True)
        self._t = t[order]
        self._at = 0  # rows before this index are summarised in _summary
        self._summary = self._statics.iloc[:0]

    def for_day(self, d0: int, bound_ms: int) -> pd.DataFrame:
        """Latest length report per ship at ``d0``, then the statics of ``(d0, bound_ms)``."""
        upto = int(np.searchsorted(self._t, d0, side="right"))
        if upto > self._at:
            new = self._statics.iloc[self._at:upto]
            self._summary = latest_statics(
                new if self._summary.empty else pd.concat([self._summary, new], ignore_index=True))
            self._at = upto
        until = int(np.searchsorted(self._t, bound_ms, side="left"))
        day = self._statics.iloc[upto:until]
        if self._summary.empty:
            return day.reset_index(drop=True)
        if day.empty:
            return self._summary.reset_index(drop=True)
        return pd.concat([self._summary, day], ignore_index=True)


@dataclass
class _Day:
    """A submitted day: one task per area, the day's scattered inputs and its number of positions."""

    tasks: list[tuple[int, Partition, Any]]
    """(area index in the config's order, partition, future)."""
    inputs: list[Any]
    rows: int


@dataclass
class _Month:
    label: str
    m0: int
    m1: int
    results: dict[tuple[int, int], tuple[pd.DataFrame, pd.DataFrame]] = field(default_factory=dict)
    days_left: int = 0


def _concat(frames: list[pd.DataFrame], columns: dict[str, str]) -> pd.DataFrame:
    frames = [f for f in frames if not f.empty]
    return pd.concat(frames, ignore_index=True) if frames else empty_frame(columns)


def _month_frames(month: _Month) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The month's minutes and ships, in the order the single-process backfill writes them."""
    keys = sorted(month.results)  # (area index in the config's order, day)
    minutes = _concat([month.results[k][0] for k in keys], MINUTE_INPUT_COLUMNS)
    minutes = minutes.sort_values(["area", "minute"], kind="stable").reset_index(drop=True)
    ships = _concat([month.results[k][1] for k in keys], SHIP_COLUMNS)
    return minutes, ships


def backfill_distributed(
    settings: Settings,
    inputs: Sequence[str],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
    start: datetime | str | None = None,
    end: datetime | str | None = None,
    area_names: Sequence[str] | None = None,
    progress: bool = True,
    store: Store | None = None,
    on_month: Callable[[int, int], None] | None = None,
    deliver_alerts: bool = False,
) -> BackfillReport:
    """:func:`service.backfill.backfill` with the reading and computing on a Dask cluster.

    Parameters
    ----------
    settings : Settings
    inputs : sequence of str
        Files (NMEA logs, CSV/Parquet exports, compressed), directories, globs; the workers
        must see them at the same paths.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``) ...
    workers : int, optional
        ... or the number of worker processes of a local cluster started for this run.
    connect_timeout_s : float
        How long to wait for the scheduler and its first worker.
    start, end : datetime or ISO str, optional
        Only minutes in ``[start, end)`` (UTC when naive).
    area_names : sequence of str, optional
        Only these configured areas.
    progress : bool
        Progress bar on a terminal (files read, then partitions done), log lines otherwise.
    store : Store, optional
        Write here instead of the settings' store (left open).
    on_month : callable, optional
        Called with each written month's bounds (ms) after its checkpoint.
    deliver_alerts : bool
        Send the alert episodes found to the configured webhooks (as :func:`service.backfill.backfill`).

    Returns
    -------
    BackfillReport
        As the single-process run's; ``timings`` adds ``cluster_s`` (start-up or connection)
        and ``compute_s`` (wall time of the partitions); ``snapshots_s`` and ``engine_s`` are
        summed over the workers.

    Raises
    ------
    ConfigError
        Dask is not installed.
    SourceError
        The scheduler cannot be reached; an input cannot be read.
    DeciError
        A task failed: the message names its file or partition (area and day).
    """
    started = time.monotonic()
    files = expand_inputs(inputs)
    if not files:
        raise SourceError("backfill: no input files given")
    start_ms, end_ms = minute_range(start, end)
    own_store = store is None
    pipeline = Pipeline.open(settings, area_names=area_names, store=store)
    report = BackfillReport()
    try:
        t_cluster = time.perf_counter()
        with store_faults_explained(report), dask_client(scheduler, workers, connect_timeout_s) as client:
            report.timings["cluster_s"] = time.perf_counter() - t_cluster
            t_read = time.perf_counter()
            with Progress(None, unit="file", desc="reading", enabled=progress) as bar:
                positions, statics, stats = _read_on_cluster(client, files, settings, report,
                                                             explicit_inputs(inputs), bar)
            report.timings["read_s"] = time.perf_counter() - t_read
            if positions.empty:
                log.warning("backfill: the inputs hold no timed position report")
                return report
            with RiskMonitor(settings, pipeline.store, deliver=deliver_alerts).start() as monitor:
                run = BackfillRun.resume(pipeline, files, report, start_ms=start_ms, end_ms=end_ms,
                                         on_month=on_month, monitor=monitor)
                t_compute = time.perf_counter()
                _compute_and_write(client, run, positions, statics, stats, progress=progress)
                report.timings["compute_s"] = time.perf_counter() - t_compute
            report.warn_lengths()
        return report
    finally:
        report.seconds = time.monotonic() - started
        if own_store:
            pipeline.store.close()


def _plan(run: BackfillRun, t: np.ndarray) -> tuple[list[_Month], list[tuple[_Month, int, int, int, int]]]:
    """The months of ``run`` not yet done, and their days with reports: ``(month, d0, d1, a, b)``.

    ``t`` holds the positions' times in order; ``[a, b)`` are the rows a day needs (its history
    included). A day without a report (nor a held one) makes no snapshot and is left out;
    finished months are counted as skipped in the run's report.
    """
    params = run.pipeline.params
    back = history_ms(params)
    todo: list[_Month] = []
    plan: list[tuple[_Month, int, int, int, int]] = []
    for m0, m1 in run.months(t):
        if run.finished(m0):
            run.report.months_skipped += 1
            continue
        month = _Month(month_label(m0), m0, m1)
        todo.append(month)
        for d0, d1 in days_of(m0, m1):
            a, b = (int(i) for i in np.searchsorted(t, [d0 - back, d1], side="left"))
            if b == a or (params.hold_s <= 0 and t[b - 1] < d0):
                continue  # no report in the day (nor a held one): no snapshot
            plan.append((month, d0, d1, a, b))
            month.days_left += 1
    return todo, plan


def _compute_and_write(
    client: Any, run: BackfillRun, positions: pd.DataFrame, statics: pd.DataFrame, stats: pd.DataFrame, *,
    progress: bool = True,
) -> None:
    """Submit the partitions a few days ahead, collect them in order, write each month when complete."""
    areas = run.pipeline.areas
    params = run.pipeline.params
    noise_deg = position_noise_deg(run.pipeline.settings)
    report = run.report
    hold_ms = int(round(params.hold_s * 1000.0))
    t = positions["time_ms"].to_numpy(dtype=np.int64)
    by_day = _StaticsByDay(statics if not statics.empty else empty_frame(STATIC_COLUMNS))
    todo, plan = _plan(run, t)

    def submit(month: _Month, d0: int, d1: int, a: int, b: int) -> _Day:
        # Statics at exactly d1 decide the length of the day's last minute, as they do in the
        # single-process run, except at the month's end, where that run's statics stop.
        day_statics = by_day.for_day(d0, d1 + 1 if d1 < month.m1 else month.m1)
        st_f = client.scatter(day_statics, hash=False)
        day = positions.iloc[a:b]
        lon, lat = day["lon"].to_numpy(dtype=np.float64), day["lat"].to_numpy(dtype=np.float64)
        mmsi = day["mmsi"].to_numpy(dtype=np.int64)
        can_make_row = t[a:b] >= d0 - hold_ms  # in the day, or held into it (as build_snapshots picks them)
        tasks, inputs = [], [st_f]
        for area_index, area in enumerate(areas):
            inside = area.contains(lon, lat) & can_make_row
            if not inside.any():
                continue  # no ship of this area in the day: no row
            # Only the ships of the area matter, with all their reports (their intervals use them
            # wherever they are); a boolean mask keeps the order of ties.
            pos_f = client.scatter(day.iloc[np.flatnonzero(np.isin(mmsi, np.unique(mmsi[inside])))], hash=False)
            fut = client.submit(compute_partition, pos_f, st_f, area, params, d0, d1, noise_deg.get(area.name, 0.0),
                                key=f"deci-{area.name}-{d0 // DAY_MS}-{uuid.uuid4().hex[:12]}", pure=False)
            tasks.append((area_index, Partition(area.name, d0, d1), fut))
            inputs.append(pos_f)
        return _Day(tasks, inputs, b - a)  # the day keeps its inputs on the cluster until collected

    in_flight: deque[tuple[_Month, int, _Day]] = deque()
    window = DAYS_IN_FLIGHT_PER_THREAD * _worker_threads(client)
    upcoming = iter(plan)
    todo_left = deque(todo)
    with Progress(len(plan) * len(areas), unit="partition", desc="backfill", enabled=progress) as bar, \
            run.writing():

        def fill() -> None:
            while len(in_flight) < window:
                item = next(upcoming, None)
                if item is None:
                    return
                month, d0, d1, a, b = item
                in_flight.append((month, d0, submit(month, d0, d1, a, b)))

        def write_ready() -> None:
            while todo_left and todo_left[0].days_left == 0:
                month = todo_left.popleft()
                minutes, ships = _month_frames(month)
                month.results.clear()
                run.submit_month(month.m0, month.m1, minutes, ships, stats)

        fill()
        write_ready()  # months with no report at all are written (empty) and checkpointed too
        while in_flight:
            month, d0, day = in_flight.popleft()
            for area_index, part, fut in day.tasks:
                minutes, ships, timings = _result(fut, part.label)
                for k, v in timings.items():
                    report.timings[k] = report.timings.get(k, 0.0) + v
                month.results[(area_index, d0)] = (minutes, ships)
                bar.update(1, minutes=len(minutes))
            bar.update(len(areas) - len(day.tasks), rows=day.rows)  # the areas with no ship that day
            month.days_left -= 1
            fill()
            write_ready()
