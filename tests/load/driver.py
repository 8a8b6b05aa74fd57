"""One load run: a real ``deci serve`` and a real ``deci ingest`` on one SQLite store, under load.

Set-up: a store holding ``history_days`` days of minutes (the aggregates,
ranges and CSV have work to do); simulated traffic of ``ships`` ships, fed to
the worker over loopback TCP at ``rate_per_s`` lines a second; the feed's own
times lie hours in the past and run about 30 times faster than the clock, so
a minute closes every two seconds or so. Because of that, ``api.live_fresh_s``
is set to ten days: ``/readyz`` must answer 200 throughout, and any 5xx is a
failure.

Phases:

1. *warm-up* (``warmup_s``): the HTTP clients and a few subscribers, to fill
   the server's pools and caches; then every client disconnects and the
   server's resident memory and open file descriptors are the *baseline*;
2. *main* (``duration_s``): ``clients`` HTTP clients mixing every GET
   endpoint, ``sse`` SSE subscribers (staggered starts and ends, every other
   one disconnecting half-way and resuming with ``Last-Event-ID``) and ``ws``
   WebSocket subscribers; the server's memory, descriptors and
   ``deci_feed_clients`` are sampled every ``sample_every_s``;
3. *after*: all clients are gone; the driver waits (bounded) for
   ``deci_feed_clients`` to reach 0 and the descriptors to come back to the
   baseline.

:func:`problems` states every criterion and lists the ones a run fails.
"""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np

from service.store import Store
from tests.benchmarks.bench_api import AREA, TZ, _free_port, _minutes, start_server, stop_process
from tests.load.clients import (
    KINDS,
    FeedLog,
    MixPlan,
    MixResult,
    run_mix,
    sse_subscriber,
    ws_subscriber,
)
from tests.load.feeder import MINUTE_MS, TcpFeeder, make_traffic
from tests.load.probes import (
    ProcFigures,
    StoreWatcher,
    fd_kinds,
    process_figures,
    scrape,
    stored_minutes,
    tree_figures,
)

BBOX = (15.45, 37.90, 15.80, 38.35)
LATENESS_S = 5.0
"""``ingest.lateness_s`` (the default): a minute closes when the feed time passes its end plus this."""
POLL_S = 1.0
"""``api.stream_poll_s`` (the default): how often the server's feed looks at the store."""
DELIVERY_GRACE_S = POLL_S + 3.0
"""A minute stored this long before a subscriber leaves must have reached it."""
RSS_GROWTH_MAX = 0.10
"""Memory criterion: mean RSS of the main phase's second half <= 1.10 x the first half's."""
FD_SLACK = 3
"""Descriptor criterion: after the clients leave, open fds <= baseline + 3 (one pooled SQLite connection)."""
WORKER_BEHIND_MAX_MINUTES = 2
"""The worker keeps up: when the main phase ends, its newest stored minute is at most 2 behind the feed's time."""
RATE_TOLERANCE = 0.05
FD_SLACK_PER_WORKER = 16
"""With ``deci serve --workers N``, N - 1 more workers' worth of descriptor slack: each worker's pool opens its
SQLite connections on demand (two descriptors each, the file and its WAL) and maps the multiprocess metrics'
files as it first counts (a warm-up does not reach every worker alike)."""


def fd_slack(workers: int) -> int:
    """Descriptor slack of the after-the-clients criterion for a server of ``workers`` processes."""
    return FD_SLACK + (max(1, workers) - 1) * FD_SLACK_PER_WORKER


@dataclass(frozen=True)
class LoadConfig:
    duration_s: float = 25.0
    warmup_s: float = 3.0
    clients: int = 50
    sse: int = 20
    ws: int = 3
    rate_per_s: float = 2000.0
    ships: int = 500
    history_days: int = 30
    sample_every_s: float = 2.0
    max_requests: int = 0
    """Request budget of the main phase (a bound on the loop, not a target); 0 = 6,000 per second of
    ``duration_s``, three times what one server process answered in the fastest run so far."""
    settle_timeout_s: float = 15.0
    workers: int = 1
    """``deci serve --workers``: the server's figures are then those of its workers and supervisor, summed."""
    steady_feeds: bool = False
    """Every SSE subscriber connected for the whole main phase (the soak: descriptors flat by design);
    False: staggered starts and ends, every other one reconnecting half-way."""

    @property
    def request_budget(self) -> int:
        return self.max_requests or int(6000 * self.duration_s)


@dataclass(frozen=True)
class Sample:
    t_s: float
    phase: str
    server: ProcFigures
    worker: ProcFigures | None
    feed_clients: float
    wal_bytes: int = 0
    """Size of the SQLite ``-wal`` file."""


@dataclass
class LoadReport:
    config: LoadConfig
    warm: MixResult = field(default_factory=MixResult)
    mix: MixResult = field(default_factory=MixResult)
    feeds: list[FeedLog] = field(default_factory=list)
    samples: list[Sample] = field(default_factory=list)
    baseline: ProcFigures | None = None
    after: ProcFigures | None = None
    baseline_fds: dict[str, int] = field(default_factory=dict)
    after_fds: dict[str, int] = field(default_factory=dict)
    after_feed_clients: float = math.nan
    settle_s: float = math.nan
    main_s: tuple[float, float] = (0.0, 0.0)
    lines_sent: int = 0
    rate_main: float = 0.0
    rate_all: float = 0.0
    lines_per_sim_minute: float = 0.0
    worker: dict = field(default_factory=dict)
    worker_exit: int | None = None
    expected_newest: str = ""
    newest_at_end: str = ""
    stored: list[str] = field(default_factory=list)
    live_minutes: int = 0
    appeared_s: dict[str, float] = field(default_factory=dict)
    deci: dict[str, float] = field(default_factory=dict)
    server_statuses: dict[str, float] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)


class Sampler(threading.Thread):
    """Samples the server (and worker) every ``every_s`` under the driver's current phase name."""

    def __init__(self, base: str, server_pid: int, worker_pid: int, every_s: float, *,
                 wal: Path | None = None) -> None:
        super().__init__(name="load-sampler", daemon=True)
        self.base, self.server_pid, self.worker_pid, self.every_s = base, server_pid, worker_pid, every_s
        self.wal = wal
        self.phase = "warmup"
        self.samples: list[Sample] = []
        self.errors: list[str] = []
        self._halt = threading.Event()

    def stop(self) -> None:
        self._halt.set()

    def sample(self) -> Sample:
        server = tree_figures(self.server_pid)
        try:
            worker = process_figures(self.worker_pid)
        except OSError:
            worker = None
        try:
            wal = self.wal.stat().st_size if self.wal is not None else 0
        except OSError:  # checkpointed away
            wal = 0
        s = Sample(time.monotonic(), self.phase, server, worker, scrape(self.base).feed_clients, wal)
        self.samples.append(s)
        return s

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                self.sample()
            except Exception as exc:  # a failed sample is reported, the run goes on
                self.errors.append(f"sample: {type(exc).__name__}: {exc}"[:200])
            self._halt.wait(self.every_s)


def _write_history(folder: Path, url: str, end: datetime, days: int) -> None:
    n = days * 1440
    with Store.open(data_dir=folder, database_url=url, area_timezones={AREA: TZ}) as store:
        store.write(_minutes(end - timedelta(minutes=n), n, seed=1))


def _config(folder: Path, url: str) -> Path:
    path = folder / "load.toml"
    path.write_text(
        f'[store]\ndata_dir = "{folder}"\ndatabase_url = "{url}"\n'
        f"[api]\nlive_fresh_s = {10 * 86400}\nstream_poll_s = {POLL_S}\n"
        f"[ingest]\nlateness_s = {LATENESS_S}\n"
        f'[[areas]]\nname = "{AREA}"\nbbox = {list(BBOX)}\ntimezone = "{TZ}"\n',
        encoding="utf-8",
    )
    return path


def _wait(predicate, timeout_s: float, every_s: float = 0.2) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(every_s)
    return bool(predicate())


def _segments(cfg: LoadConfig, t0: float) -> list[list[tuple[float, float]]]:
    """Each SSE subscriber's connection windows: staggered over the first and last 15 % of the phase,
    every other one disconnecting half-way for 0.5 s and resuming."""
    d = cfg.duration_s
    out = []
    for i in range(cfg.sse):
        start = t0 + 0.15 * d * i / max(1, cfg.sse)
        end = t0 + d - 0.15 * d * (cfg.sse - 1 - i) / max(1, cfg.sse)
        if i % 2:
            mid = t0 + d * (0.45 + 0.1 * i / cfg.sse)
            out.append([(start, mid), (mid + 0.5, end)])
        else:
            out.append([(start, end)])
    return out


async def _phase(port: int, plan: MixPlan, cfg: LoadConfig, duration_s: float, n_sse: int, n_ws: int,
                 max_requests: int) -> tuple[MixResult, list[FeedLog]]:
    t0 = time.monotonic()
    logs = [FeedLog(f"sse-{i}") for i in range(n_sse)] + [FeedLog(f"ws-{i}") for i in range(n_ws)]
    if n_sse == cfg.sse and not cfg.steady_feeds:
        segments = _segments(cfg, t0)
    else:
        segments = [[(t0, t0 + duration_s)] for _ in range(n_sse)]
    tasks = [sse_subscriber(port, AREA, logs[i], segments[i]) for i in range(n_sse)]
    tasks += [ws_subscriber(port, AREA, logs[n_sse + i], t0 + duration_s) for i in range(n_ws)]
    mix, *_ = await asyncio.wait_for(
        asyncio.gather(run_mix(port, plan, clients=cfg.clients, duration_s=duration_s, max_requests=max_requests),
                       *tasks),
        duration_s + 60.0,
    )
    return mix, logs


def _worker_summary(path: Path) -> dict:
    """The JSON line ``deci ingest`` prints at its end (lines, positions, minutes_closed, ...)."""
    for line in reversed(path.read_text(encoding="utf-8", errors="replace").splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                continue
    return {}


def run_load(cfg: LoadConfig, *, folder: Path | None = None, log=print) -> LoadReport:
    """Run one load (see the module doc) and return its figures; the processes are always stopped."""
    if folder is None:
        with tempfile.TemporaryDirectory(prefix="deci-load-") as tmp:
            return run_load(cfg, folder=Path(tmp), log=log)
    report = LoadReport(cfg)
    db = folder / "deci.sqlite"
    url = f"sqlite:///{db}"
    n_lines = int(cfg.rate_per_s * (cfg.warmup_s + cfg.duration_s + 20))
    t = time.perf_counter()
    traffic = make_traffic(BBOX, n_lines=n_lines, ships=cfg.ships)
    report.lines_per_sim_minute = traffic.lines_per_minute
    first_minute = datetime.fromtimestamp(traffic.times_ms[0] // MINUTE_MS * 60, UTC)
    _write_history(folder, url, first_minute, cfg.history_days)
    log(f"set-up: {n_lines} lines of {cfg.ships} ships ({traffic.lines_per_minute:.0f} lines per simulated "
        f"minute) and {cfg.history_days} days of stored minutes in {time.perf_counter() - t:.1f} s")
    config = _config(folder, url)
    days = tuple((first_minute - timedelta(days=k)).date().isoformat() for k in range(2, min(cfg.history_days, 9)))
    months = sorted({d[:7] for d in days})
    plan = MixPlan(AREA, days, months[0], months[-1])

    feeder = TcpFeeder(traffic, cfg.rate_per_s)
    feeder.start()
    worker_err = folder / "worker.log"
    server_err = folder / "server.log"
    with worker_err.open("w") as werr, server_err.open("w") as serr:
        worker = subprocess.Popen(
            [sys.executable, "-m", "service", "ingest", "--config", str(config),
             "--source", f"tcp://127.0.0.1:{feeder.port}", "--status-every", "5"],
            stdout=subprocess.DEVNULL, stderr=werr)
        server = None
        watcher = StoreWatcher(db, AREA)
        sampler = None
        try:
            port = _free_port()
            server = start_server(config, port, stderr=serr, workers=cfg.workers)
            base = f"http://127.0.0.1:{port}"
            watcher.start()
            first_live = first_minute.isoformat()
            if not _wait(lambda: (watcher.newest() or "") >= first_live, 60.0):
                report.errors.append("the worker wrote no minute within 60 s")
                return report
            sampler = Sampler(base, server.pid, worker.pid, cfg.sample_every_s, wal=db.with_name(db.name + "-wal"))
            sampler.start()
            report.warm, _ = asyncio.run(_phase(port, plan, cfg, cfg.warmup_s, 2, 1, cfg.request_budget))
            _wait(lambda: scrape(base).feed_clients == 0, cfg.settle_timeout_s)
            time.sleep(1.0)
            report.baseline = tree_figures(server.pid)
            report.baseline_fds = dict(fd_kinds(server.pid))
            sampler.phase = "main"
            t0 = time.monotonic()
            report.mix, report.feeds = asyncio.run(
                _phase(port, plan, cfg, cfg.duration_s, cfg.sse, cfg.ws, cfg.request_budget))
            t1 = time.monotonic()
            report.main_s = (t0, t1)
            sampler.phase = "after"
            report.newest_at_end = watcher.newest() or ""
            sent = feeder.progress.sent_at(t1 - DELIVERY_GRACE_S)
            if sent:  # the newest minute the feed time DELIVERY_GRACE_S ago let the worker close
                closed_end_ms = (traffic.times_ms[sent - 1] - int(LATENESS_S * 1000)) // MINUTE_MS * MINUTE_MS
                report.expected_newest = datetime.fromtimestamp((closed_end_ms - MINUTE_MS) / 1000, UTC).isoformat()
            settle0 = time.monotonic()

            def settled() -> bool:
                report.after = tree_figures(server.pid)
                report.after_feed_clients = scrape(base).feed_clients
                return (report.after_feed_clients == 0
                        and report.after.fds <= report.baseline.fds + fd_slack(cfg.workers))

            _wait(settled, cfg.settle_timeout_s, every_s=0.5)
            report.settle_s = time.monotonic() - settle0
            report.after_fds = dict(fd_kinds(server.pid))
            report.server_statuses = scrape(base).requests_by_status
        finally:
            if sampler is not None:
                sampler.stop()
                sampler.join(30)
                report.samples = sampler.samples
                report.errors += sampler.errors
            feeder.stop()
            feeder.join(30)
            if feeder.error is not None:
                report.errors.append(f"feeder: {feeder.error}")
            time.sleep(2.0)  # the worker reads what is still in the socket
            report.worker_exit = stop_process(worker, timeout_s=30)
            if server is not None:
                stop_process(server)
            watcher.stop()
            watcher.join(30)
            if watcher.error is not None:
                report.errors.append(f"store watcher: {watcher.error}")
    report.worker = _worker_summary(worker_err)
    p = feeder.progress
    report.lines_sent = p.sent
    if p.mark_s:
        report.rate_all = (p.mark_sent[-1] - p.mark_sent[0]) / max(1e-9, p.mark_s[-1] - p.mark_s[0])
        report.rate_main = p.rate_between(*report.main_s)
    report.stored = stored_minutes(db, AREA)
    report.live_minutes = sum(m >= first_minute.isoformat() for m in report.stored)
    report.appeared_s, report.deci = watcher.appeared_s, watcher.deci
    for name in ("server.log", "worker.log"):
        text = (folder / name).read_text(encoding="utf-8", errors="replace")
        if "Traceback" in text:
            report.errors.append(f"{name} holds a traceback:\n{text[text.index('Traceback'):][:2000]}")
    return report


# --------------------------------------------------------------------------- criteria


def feed_problems(log: FeedLog, stored: list[str], appeared_s: dict[str, float], deci: dict[str, float]) -> list[str]:
    """A subscriber saw every minute closed while it was connected, in order, once, with the stored values.

    * the ids are strictly increasing (in order, no duplicate);
    * they are exactly the stored minutes from the first to the last id (no gap, also across a reconnect);
    * the first is at least the newest minute stored before it connected;
    * every minute stored while it was connected, up to ``DELIVERY_GRACE_S`` before it left, is among them
      (but for those older than its first event when that one was stored within ``DELIVERY_GRACE_S`` of
      connecting: the server starts from the newest minute when the request reaches it);
    * each event's deci is the stored one.
    """
    out = []
    name = log.name
    if log.errors:
        out.append(f"{name}: errors {log.errors[:3]}")
    ids = log.ids
    if not ids or not log.connections:
        return [*out, f"{name}: no event received"]
    if any(b <= a for a, b in zip(ids, ids[1:], strict=False)):
        out.append(f"{name}: events out of order or repeated")
    index = {m: i for i, m in enumerate(stored)}
    if ids[0] not in index or ids[-1] not in index:
        return [*out, f"{name}: received minutes the store does not hold ({ids[0]}, {ids[-1]})"]
    if ids != stored[index[ids[0]]: index[ids[-1]] + 1]:
        missing = sorted(set(stored[index[ids[0]]: index[ids[-1]] + 1]) - set(ids))
        out.append(f"{name}: {len(missing)} minutes missing between its first and last event: {missing[:3]}")
    opened, closed = log.connections[0][0], log.connections[-1][1]
    before = [m for m, t in appeared_s.items() if t < opened]
    if before and ids[0] < max(before):
        out.append(f"{name}: first event {ids[0]} older than the newest stored when it connected ({max(before)})")
    due = sorted(m for m, t in appeared_s.items() if opened <= t <= closed - DELIVERY_GRACE_S)
    first_seen = appeared_s.get(ids[0])
    if first_seen is not None and first_seen <= opened + DELIVERY_GRACE_S:
        # the server starts with the newest minute stored when its handler runs, which under load can be
        # a while after the connection opened; the worker also stores several minutes in one write: the
        # older minutes stored in that window are rightly never sent (the first event was stored in time)
        due = [m for m in due if m >= ids[0]]
    missed = sorted(set(due) - set(ids))
    if missed:
        out.append(f"{name}: {len(missed)} minutes stored while connected never received: {missed[:3]}")
    wrong = [m for m, d, _ in log.events if m in deci and d != deci[m]]
    if wrong:
        out.append(f"{name}: deci differs from the store's for {wrong[:3]}")
    return out


def _halves(values: list[float]) -> tuple[list[float], list[float]]:
    h = len(values) // 2
    return values[:h], values[h:]


def problems(report: LoadReport) -> list[str]:
    """Every failed criterion of a run (empty = the run passed). The criteria:

    1. no 5xx, indeed no status but 200, and no transport error or timeout, on any endpoint
       (client side), and no 5xx in the server's own ``deci_http_requests``;
    2. every endpoint of :data:`tests.load.clients.KINDS` was asked;
    3. the feeder achieved the target rate within 5 % over the main phase; the worker exited 0, read
       every line sent, closed as many minutes as the store holds live ones, and was at most
       ``WORKER_BEHIND_MAX_MINUTES`` behind the feed time when the main phase ended;
    4. each SSE / WebSocket subscriber passes :func:`feed_problems`;
    5. memory flat: mean server RSS of the main phase's second half <= (1 + RSS_GROWTH_MAX) x the first
       half's; open fds of the second half never above the first half's maximum + ``FD_SLACK``;
    6. after the clients leave: ``deci_feed_clients`` is 0 and the server's fds are <= baseline + FD_SLACK;
       while all subscribers were connected the gauge showed them all (its maximum = sse + ws).
    """
    cfg = report.config
    out = list(report.errors)
    for label, statuses in sorted(report.mix.statuses.items()):
        bad = {s: n for s, n in statuses.items() if s != 200}
        if bad:
            out.append(f"{label}: statuses other than 200: {bad}")
    for label, errors in sorted(report.mix.errors.items()):
        out.append(f"{label}: {len(errors)} transport errors, e.g. {errors[0]}")
    server_5xx = {s: n for s, n in report.server_statuses.items() if s.startswith("5")}
    if server_5xx:
        out.append(f"server counted 5xx responses: {server_5xx}")
    asked = {label.split(" (")[0] for label in report.mix.statuses}
    if set(KINDS) - asked:
        out.append(f"endpoints never answered: {sorted(set(KINDS) - asked)}")
    if report.rate_main < (1 - RATE_TOLERANCE) * cfg.rate_per_s:
        out.append(f"feed rate {report.rate_main:.0f} lines/s < {cfg.rate_per_s:.0f} - 5 %")
    if report.worker_exit != 0:
        out.append(f"deci ingest exited with {report.worker_exit}")
    if report.worker.get("lines") != report.lines_sent:
        out.append(f"worker read {report.worker.get('lines')} lines of {report.lines_sent} sent")
    if report.worker.get("minutes_closed") != report.live_minutes:
        out.append(f"worker closed {report.worker.get('minutes_closed')} minutes, the store holds "
                   f"{report.live_minutes} live ones")
    if report.expected_newest and report.newest_at_end:
        behind = (datetime.fromisoformat(report.expected_newest)
                  - datetime.fromisoformat(report.newest_at_end)).total_seconds() / 60
        if behind > WORKER_BEHIND_MAX_MINUTES:
            out.append(f"worker {behind:.0f} minutes behind the feed at the end of the main phase")
    if len(report.feeds) != cfg.sse + cfg.ws:
        out.append(f"{len(report.feeds)} subscribers ran, {cfg.sse + cfg.ws} planned")
    for log in report.feeds:
        out += feed_problems(log, report.stored, report.appeared_s, report.deci)
    main = [s for s in report.samples if s.phase == "main"]
    if len(main) < 4:
        out.append(f"only {len(main)} samples in the main phase")
    else:
        first, second = _halves([s.server.rss_kib for s in main])
        if np.mean(second) > (1 + RSS_GROWTH_MAX) * np.mean(first):
            out.append(f"server RSS grew: mean {np.mean(first) / 1024:.1f} MiB -> {np.mean(second) / 1024:.1f} MiB")
        f1, f2 = _halves([s.server.fds for s in main])
        if max(f2) > max(f1) + fd_slack(cfg.workers):
            out.append(f"server fds grew: max {max(f1)} in the first half, {max(f2)} in the second")
        if max(s.feed_clients for s in main) != cfg.sse + cfg.ws:
            out.append(f"deci_feed_clients peaked at {max(s.feed_clients for s in main):g}, "
                       f"{cfg.sse + cfg.ws} subscribers were connected")
    if report.after_feed_clients != 0:
        out.append(f"deci_feed_clients {report.after_feed_clients:g} after every subscriber left")
    if report.baseline is None or report.after is None:
        out.append("no baseline / after figures")
    elif report.after.fds > report.baseline.fds + fd_slack(cfg.workers):
        diff = {k: report.after_fds.get(k, 0) - report.baseline_fds.get(k, 0)
                for k in sorted(set(report.after_fds) | set(report.baseline_fds))}
        out.append(f"server fds {report.after.fds} after the clients left, baseline {report.baseline.fds}: "
                   f"{ {k: v for k, v in diff.items() if v} }")
    return out


# --------------------------------------------------------------------------- figures


def latency_table(mix: MixResult) -> list[dict]:
    """Per endpoint: requests, p50/p95/p99/max in ms."""
    rows = []
    for label in sorted(mix.latencies_s):
        lat = np.array(mix.latencies_s[label]) * 1000
        p50, p95, p99 = np.percentile(lat, [50, 95, 99])
        rows.append({"endpoint": label, "n": len(lat), "p50_ms": float(p50), "p95_ms": float(p95),
                     "p99_ms": float(p99), "max_ms": float(lat.max())})
    return rows


def feed_delays_s(report: LoadReport) -> np.ndarray:
    """Seconds from a minute's appearance in the SQLite file (the driver's watcher) to its SSE event.

    Live events only: a resumed subscriber's catch-up of older minutes is left out (received
    more than ``DELIVERY_GRACE_S`` after it appeared while not connected).
    """
    out = []
    for log in report.feeds:
        if not log.name.startswith("sse"):
            continue
        for minute, _, received in log.events:
            seen = report.appeared_s.get(minute)
            if seen is not None and any(a <= seen <= b for a, b in log.connections):
                out.append(received - seen)
    return np.array(out, dtype=float)


def request_rate(report: LoadReport) -> tuple[float, float, bool]:
    """``(requests a second, seconds, budget spent)`` of the main phase's HTTP clients: over the time from
    the phase's start to its last answer (a spent budget stops the clients before the phase ends)."""
    t0, t1 = report.main_s
    done = [t for times in report.mix.done_s.values() for t in times]
    span = max(1e-9, (max(done) if done else t1) - t0)
    return report.mix.requests / span, span, report.mix.requests >= report.config.request_budget


def summary(report: LoadReport) -> str:
    """The run's figures as text."""
    cfg = report.config
    t0, t1 = report.main_s
    span = max(1e-9, t1 - t0)
    rate, busy_s, spent = request_rate(report)
    lines = [
        f"main phase {span:.1f} s: {cfg.clients} HTTP clients, {cfg.sse} SSE + {cfg.ws} WebSocket subscribers; "
        f"{report.mix.requests} requests ({rate:.0f} req/s over {busy_s:.1f} s"
        + (f"; the budget of {cfg.request_budget} requests was spent: raise LoadConfig.max_requests)" if spent
           else ")"),
        f"feed: {report.lines_sent} lines sent, {report.rate_main:.0f} lines/s over the main phase "
        f"({report.rate_all:.0f} over the whole feed; target {cfg.rate_per_s:.0f}); worker read "
        f"{report.worker.get('lines')} lines, {report.worker.get('positions')} positions, closed "
        f"{report.worker.get('minutes_closed')} minutes (store: {report.live_minutes} live minutes)",
        f"worker at the end of the main phase: newest stored {report.newest_at_end or '-'}, "
        f"newest the feed time {DELIVERY_GRACE_S:g} s earlier let it close {report.expected_newest or '-'}",
    ]
    statuses: dict[int, int] = {}
    for c in report.mix.statuses.values():
        for s, n in c.items():
            statuses[s] = statuses.get(s, 0) + n
    n_err = sum(len(e) for e in report.mix.errors.values())
    lines.append(f"statuses {dict(sorted(statuses.items()))}, transport errors {n_err}; server counted "
                 f"{ {k: int(v) for k, v in sorted(report.server_statuses.items())} }")
    lines.append(f"  {'endpoint':18s} {'n':>6s} {'p50 ms':>8s} {'p95 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}")
    for r in latency_table(report.mix):
        lines.append(f"  {r['endpoint']:18s} {r['n']:6d} {r['p50_ms']:8.1f} {r['p95_ms']:8.1f} "
                     f"{r['p99_ms']:8.1f} {r['max_ms']:8.1f}")
    events = [len(f.events) for f in report.feeds if f.name.startswith("sse")]
    ws = [len(f.events) for f in report.feeds if f.name.startswith("ws")]
    if events:
        lines.append(f"SSE events per subscriber: min {min(events)}, max {max(events)}, total {sum(events)}; "
                     f"WebSocket: {ws}")
    main = [s for s in report.samples if s.phase == "main"]
    if main:
        first, second = _halves([s.server.rss_kib / 1024 for s in main])
        f1, f2 = _halves([s.server.fds for s in main])
        w = [s.worker.rss_kib / 1024 for s in main if s.worker]
        span_s = max(1e-9, main[-1].t_s - main[0].t_s)
        cpu = [(main[-1].server.cpu_s - main[0].server.cpu_s) / span_s]
        if main[0].worker and main[-1].worker:
            cpu.append((main[-1].worker.cpu_s - main[0].worker.cpu_s) / span_s)
        tenths = [main[min(len(main) - 1, k * len(main) // 10)] for k in range(10)] + [main[-1]]
        lines.append("server RSS MiB at each tenth of the main phase: "
                     + " ".join(f"{s.server.rss_kib / 1024:.0f}" for s in tenths)
                     + "; worker: " + " ".join(f"{s.worker.rss_kib / 1024:.0f}" for s in tenths if s.worker))
        lines.append("CPU over the main phase: server " + ", worker ".join(f"{100 * c:.0f} %" for c in cpu)
                     + " of one core")
        lines.append(f"server RSS mean {np.mean(first):.1f} -> {np.mean(second):.1f} MiB (first/second half, "
                     f"{len(main)} samples; growth {100 * (np.mean(second) / np.mean(first) - 1):+.1f} %), "
                     f"fds max {max(f1)} -> {max(f2)}; worker RSS {min(w):.0f}..{max(w):.0f} MiB")
    delays = feed_delays_s(report)
    if delays.size:
        p50, p95 = np.percentile(delays, [50, 95])
        lines.append(f"SSE delay, minute seen in the SQLite file -> event received: p50 {p50:.2f} s, "
                     f"p95 {p95:.2f} s, max {delays.max():.2f} s ({delays.size} events; the hub polls every "
                     f"{POLL_S:g} s)")
    if report.baseline and report.after:
        lines.append(f"baseline (after warm-up, no client): {report.baseline.fds} fds, "
                     f"{report.baseline.rss_kib / 1024:.1f} MiB; after the clients left: {report.after.fds} fds, "
                     f"{report.after.rss_kib / 1024:.1f} MiB, deci_feed_clients {report.after_feed_clients:g} "
                     f"(settled in {report.settle_s:.1f} s); peak deci_feed_clients "
                     f"{max((s.feed_clients for s in main), default=0):g}")
    return "\n".join(lines)
