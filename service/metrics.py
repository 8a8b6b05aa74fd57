"""Prometheus metrics of the service (``GET /metrics``).

Two kinds of figures:

* counted in this process: HTTP requests and latencies (the API middleware),
  and, when the worker runs in the same process, minutes computed, ingest
  messages and rejects by reason (the worker calls :func:`minute_computed`,
  :func:`ingest_counted`); the live feed sets its lag (:func:`feed_lag`);
* read from the store at scrape time, for a worker that runs elsewhere:
  :class:`StoreCollector` sums the ``ingest_stats`` of the last hour
  (``deci_store_ingest_*_last_hour``, rejects by reason) and gives each
  area's newest minute and its age (queries of :class:`service.store.read.Reader`); with the API's
  :class:`service.api.risk.RiskViews`, each area's newest ``ln_deci``, its percentile and level
  (``deci_area_ln_deci``, ``deci_area_percentile``, ``deci_area_level``: 0 normal, 1 elevated,
  2 high, -1 unknown); the open alerts by area and rule (``deci_alerts_open``) and the webhook
  outbox by state (``deci_webhook_deliveries_total{result}``), counted in the tables, so the
  figures are true whichever process delivers; :class:`StatusCollector` gives the state
  of every component (feed sources, the store writer) of :mod:`service.status`.

Everything is registered on :data:`REGISTRY` (not the process-global default
registry), exposed by :func:`render`. Counters and histograms carry no
``*_created`` series (prometheus_client's ``disable_created_metrics``): Prometheus
takes them as series of their own, nothing here reads them, and they were a
fifth of a scrape's lines and of its time.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import Counter as _Counter
from collections.abc import Iterator, Mapping, Sequence
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from service.store.read import Reader

log = logging.getLogger(__name__)

disable_created_metrics()  # see the module docstring
REGISTRY = CollectorRegistry(auto_describe=True)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
FUTURE_S = 300.0
"""Seconds ahead of the wall clock a minute may be and still count in the store's "last hour" gauges
(the live worker's own future tolerance: it rejects reports further ahead as ``future_time``)."""

HTTP_REQUESTS = Counter(
    "deci_http_requests",
    "HTTP requests answered, by method, route template and status",
    ["method", "route", "status"],
    registry=REGISTRY,
)
HTTP_LATENCY = Histogram(
    "deci_http_request_duration_seconds",
    "Time to answer an HTTP request (to the end of the body; streams excluded)",
    ["method", "route"],
    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0),
    registry=REGISTRY,
)
MINUTES_COMPUTED = Counter(
    "deci_minutes_computed", "Minutes computed and stored by the worker in this process (minutes rows written)",
    ["area"], registry=REGISTRY
)
INGEST_MESSAGES = Counter(
    "deci_ingest_messages", "Complete AIS messages (or export rows) of the ingest_stats rows the worker in this "
    "process stored: SUM(messages) of what it wrote (a two-line message is one)", ["source"],
    registry=REGISTRY,
)
INGEST_POSITIONS = Counter(
    "deci_ingest_positions", "Valid position reports of the ingest_stats rows the worker in this process stored",
    ["source"], registry=REGISTRY,
)
INGEST_REJECTS = Counter(
    "deci_ingest_rejects", "Rejected input by reason (ingest.records.Reason) of the ingest_stats rows the worker "
    "in this process stored (rejects_json, and late)", ["reason"],
    registry=REGISTRY,
)
INGEST_WARNINGS = Counter(
    "deci_ingest_field_warnings", "Reports kept with a field set to null (a COG or heading out of range), by "
    "reason, of the ingest_stats rows the worker in this process stored (warnings_json)", ["reason"],
    registry=REGISTRY,
)
FEED_LAG = Gauge(
    "deci_feed_lag_seconds",
    "Live feed: seconds from the newest minute's close to its delivery by the feed",
    ["area"],
    registry=REGISTRY,
    multiprocess_mode="livemax",  # deci serve --workers N: the largest of the live workers'
)
FEED_CLIENTS = Gauge("deci_feed_clients", "Open SSE / WebSocket feed connections", registry=REGISTRY,
                     multiprocess_mode="livesum")  # deci serve --workers N: the sum over the live workers


def minute_computed(area: str, n: int = 1) -> None:
    """The worker computed ``n`` minutes of ``area``."""
    MINUTES_COMPUTED.labels(area=area).inc(n)


def ingest_counted(source: str, *, messages: int, positions: int, rejects: Mapping[str, int],
                   warnings: Mapping[str, int] | None = None) -> None:
    """The worker stored ``messages`` more inputs of ``source``, ``positions`` valid, these rejects
    (``late`` included) and these field warnings (see :class:`service.pipeline.StoredMeter`)."""
    INGEST_MESSAGES.labels(source=source).inc(messages)
    INGEST_POSITIONS.labels(source=source).inc(positions)
    for reason, n in rejects.items():
        if n > 0:
            INGEST_REJECTS.labels(reason=str(reason)).inc(n)
    for reason, n in (warnings or {}).items():
        if n > 0:
            INGEST_WARNINGS.labels(reason=str(reason)).inc(n)


def feed_lag(area: str, lag_s: float) -> None:
    FEED_LAG.labels(area=area).set(lag_s)


_http_children: dict[tuple[str, str, int], tuple[Any, Any]] = {}


def http_observed(method: str, route: str, status: int, duration_s: float) -> None:
    """Count one answered request and its latency (label children looked up once per key)."""
    key = (method, route, status)
    children = _http_children.get(key)
    if children is None:
        children = (
            HTTP_REQUESTS.labels(method=method, route=route, status=str(status)),
            HTTP_LATENCY.labels(method=method, route=route),
        )
        _http_children[key] = children
    children[0].inc()
    children[1].observe(duration_s)


class StoreCollector(Collector):
    """Figures read from the store at scrape time (a worker in another process)."""

    def __init__(
        self,
        reader: Reader,
        *,
        window_s: float = 3600.0,
        areas: Sequence[str] | None = None,
        risk: Any = None,
        facts: Any = None,
    ) -> None:
        self.reader = reader
        # facts: a service.api.db.StoreFacts; the store is then read at most once per store version and
        # api.stream_poll_s, however often it is scraped (None: read at every scrape)
        self.facts = facts
        # risk: a service.api.risk.RiskViews (its context() of an area's minute, memoised); None = no area gauges
        self.risk = risk
        self.window_s = window_s
        # Areas whose newest minute is reported, one primary-key look-up each; None = every stored
        # area, found by a scan of the whole minutes table (tens of ms a year of minutes).
        self.areas = list(areas) if areas is not None else None

    def describe(self) -> Iterator[GaugeMetricFamily]:
        return iter(())

    def collect(self) -> Iterator[Metric]:
        now = datetime.now(UTC)
        try:
            if self.facts is not None:
                families, newest = self.facts.get("metrics", lambda: self._read(datetime.now(UTC)))
            else:
                families, newest = self._read(now)
        except Exception as exc:  # a scrape must not fail because the store is down
            log.warning("metrics: store unreadable: %s", exc)
            up = GaugeMetricFamily("deci_store_up", "1 when the store answered the scrape")
            up.add_metric([], 0)
            yield up
            return
        yield from families
        age = GaugeMetricFamily("deci_store_last_minute_age_seconds", "now - close of the newest stored minute",
                                labels=["area"])
        for area, minute in newest:  # from the clock of this scrape, whenever the minutes were read
            t = minute.replace(tzinfo=UTC) if minute.tzinfo is None else minute
            age.add_metric([area], max(0.0, now.timestamp() - t.timestamp() - 60.0))
        yield age

    def _read(self, now: datetime) -> tuple[list[Metric], list[tuple[Any, Any]]]:
        """Every family read from the store but the minutes' age, and the areas' newest minutes."""
        newest: list[tuple[Any, Any]] = []
        families = list(self._collect(now, newest))
        return families, newest

    def _collect(self, now: datetime, newest_out: list[tuple[Any, Any]]) -> Iterator[Metric]:
        # the last hour of the wall clock: minutes up to FUTURE_S ahead of it count (a live feed's clock
        # runs a little ahead), the minutes of a replay or a simulation run far ahead do not (a soak's
        # feed at 70x real time would otherwise make every scrape sum its whole run)
        since, until = now - timedelta(seconds=self.window_s), now + timedelta(seconds=FUTURE_S)
        reader = self.reader
        totals = reader.ingest_totals(since, until)
        reasons: _Counter[str] = _Counter()
        for text in reader.rejects_since(since, until):
            try:
                reasons.update({str(k): int(v) for k, v in json.loads(text).items()})
            except (ValueError, TypeError, AttributeError):
                reasons["unreadable_rejects_json"] += 1
        newest: list[tuple[Any, Any]]
        if self.areas is None:
            newest = list(reader.newest_minute_of_every_area())
        else:
            newest = [(a, t) for a, t in reader.newest_minutes(self.areas).items() if t is not None]
        up = GaugeMetricFamily("deci_store_up", "1 when the store answered the scrape")
        up.add_metric([], 1)
        yield up
        msgs = GaugeMetricFamily("deci_store_ingest_messages_last_hour", "ingest_stats messages, last hour",
                                 labels=["source"])
        pos = GaugeMetricFamily("deci_store_ingest_positions_last_hour", "ingest_stats positions, last hour",
                                labels=["source"])
        rej = GaugeMetricFamily("deci_store_ingest_rejected_last_hour", "ingest_stats rejected, last hour",
                                labels=["source"])
        for source, n_msg, n_pos, n_rej in totals:
            msgs.add_metric([source], float(n_msg or 0))
            pos.add_metric([source], float(n_pos or 0))
            rej.add_metric([source], float(n_rej or 0))
        yield msgs
        yield pos
        yield rej
        by_reason = GaugeMetricFamily("deci_store_ingest_rejects_last_hour", "ingest_stats rejects by reason, last hour",
                                      labels=["reason"])
        for reason, n in sorted(reasons.items()):
            by_reason.add_metric([reason], float(n))
        yield by_reason
        last = GaugeMetricFamily("deci_store_last_minute_timestamp_seconds", "newest stored minute (unix s)",
                                 labels=["area"])
        for area, minute in newest:
            t = minute.replace(tzinfo=UTC) if minute.tzinfo is None else minute
            last.add_metric([area], t.timestamp())
        yield last
        newest_out.extend(newest)
        yield from self._collect_risk(newest)

    def _collect_risk(self, newest: list[tuple[Any, Any]]) -> Iterator[Metric]:
        """The area gauges, the open alerts and the webhook outbox (each part skipped when unreadable,
        e.g. a store of an older schema: the scrape goes on)."""
        from service.risk.context import LEVEL_CODES

        reader = self.reader
        if self.risk is not None:
            ln = GaugeMetricFamily("deci_area_ln_deci", "ln DECI of the area's newest stored minute", labels=["area"])
            pct = GaugeMetricFamily("deci_area_percentile",
                                    "percentile of that minute among its baseline (same local hour, "
                                    "context.baseline_days); absent while the baseline is empty", labels=["area"])
            lvl = GaugeMetricFamily("deci_area_level", "level of that minute: 0 normal, 1 elevated, 2 high, -1 unknown",
                                    labels=["area"])
            try:
                for area, _ in newest:
                    if area not in self.risk.params:
                        continue  # stored but no longer configured: no context settings
                    row = reader.latest_minute(area)
                    if row is None:
                        continue
                    ctx = self.risk.context(area, row["minute"], float(row["ln_deci"]))
                    ln.add_metric([area], float(row["ln_deci"]))
                    if ctx.percentile is not None:
                        pct.add_metric([area], float(ctx.percentile))
                    lvl.add_metric([area], float(LEVEL_CODES[ctx.level]))
            except Exception as exc:
                log.warning("metrics: area context unreadable: %s", exc)
            yield ln
            yield pct
            yield lvl
        try:
            counts = reader.open_alert_counts()
        except Exception as exc:
            log.warning("metrics: alerts unreadable: %s", exc)
        else:
            opened = GaugeMetricFamily("deci_alerts_open", "alerts in state open, by area and rule",
                                       labels=["area", "rule"])
            for (area, rule), n in sorted(counts.items()):
                opened.add_metric([area, rule], float(n))
            yield opened
        try:
            states = reader.webhook_counts()
        except Exception as exc:
            log.warning("metrics: webhook outbox unreadable: %s", exc)
        else:
            hooks = CounterMetricFamily("deci_webhook_deliveries",
                                        "webhook deliveries in the outbox by result: delivered, failed (given up), "
                                        "pending (waiting or being retried)", labels=["result"])
            for state, n in sorted(states.items()):
                hooks.add_metric([state], float(n))
            yield hooks


SOURCE_FIGURES = {
    "reconnects": ("deci_source_reconnects", "Feed source: outages ended by a connection that delivered data"),
    "outages": ("deci_source_outages", "Feed source: times a working feed stopped delivering (dropped, silent)"),
    "outage_s": ("deci_source_outage_seconds",
                 "Feed source: seconds without data after it had worked, the current outage included"),
    "too_long": ("deci_source_lines_too_long", "Feed source: lines longer than ingest.max_line_bytes, dropped"),
}
"""Details of ``source:*`` components (:func:`service.live.source_details`) exported as counters
(``<name>_total{component}``): figures of a worker that may run in another process."""


class StatusCollector(Collector):
    """Components of :mod:`service.status` (this process and fresh heartbeat files) at scrape time."""

    def __init__(self, folder: Path | None) -> None:
        self.folder = folder

    def describe(self) -> Iterator[Metric]:
        return iter(())

    def collect(self) -> Iterator[Metric]:
        from service import status

        up = GaugeMetricFamily("deci_component_up", "1 ok, 0.5 degraded, 0 down, by component",
                               labels=["component", "state"])
        since = GaugeMetricFamily("deci_component_state_seconds", "seconds in the current state",
                                  labels=["component", "state"])
        now = time.time()
        figures = {key: CounterMetricFamily(metric, help_text, labels=["component"])
                   for key, (metric, help_text) in SOURCE_FIGURES.items()}
        for name, c in sorted(status.read_status(self.folder, status.board()).items()):
            up.add_metric([name, c.state], {"ok": 1.0, "degraded": 0.5}.get(c.state, 0.0))
            since.add_metric([name, c.state], max(0.0, now - c.since_s))
            if name.startswith("source:"):
                for key, family in figures.items():
                    value = c.details.get(key)
                    if isinstance(value, int | float):
                        family.add_metric([name], float(value))
        yield up
        yield since
        yield from figures.values()


_status_collector: StatusCollector | None = None


def attach_status(folder: Path | None) -> StatusCollector:
    """Register (once) a :class:`StatusCollector` reading ``folder``'s heartbeat files."""
    global _status_collector
    if _status_collector is None:
        _status_collector = StatusCollector(folder)
        REGISTRY.register(_status_collector)
    else:
        _status_collector.folder = folder
    return _status_collector


_store_collectors: dict[int, StoreCollector] = {}


def attach_store(reader: Reader, *, areas: Sequence[str] | None = None, risk: Any = None,
                 facts: Any = None) -> StoreCollector:
    """Register (once per reader) a :class:`StoreCollector` on :data:`REGISTRY` (``areas``, ``risk``, ``facts``:
    see it)."""
    key = id(reader)
    if key not in _store_collectors:
        for old in list(_store_collectors.values()):
            REGISTRY.unregister(old)
        _store_collectors.clear()
        coll = StoreCollector(reader, areas=areas, risk=risk, facts=facts)
        REGISTRY.register(coll)
        _store_collectors[key] = coll
    else:
        _store_collectors[key].areas = list(areas) if areas is not None else None
        _store_collectors[key].risk = risk
        _store_collectors[key].facts = facts
    return _store_collectors[key]


def multiprocess_dir() -> str | None:
    """``PROMETHEUS_MULTIPROC_DIR`` when this process is one of ``deci serve --workers N``'s, else None."""
    return os.environ.get("PROMETHEUS_MULTIPROC_DIR") or None


def render() -> bytes:
    """The Prometheus text exposition of :data:`REGISTRY`.

    In a worker of ``deci serve --workers N`` (prometheus_client's multiprocess
    mode, :func:`multiprocess_dir`), the figures counted in processes are those
    of every worker, summed by prometheus_client's ``MultiProcessCollector``
    (gauges: ``deci_feed_clients`` summed over the live workers,
    ``deci_feed_lag_seconds`` their largest), followed by this process's store
    and status collectors (the same figures in every worker: they are read
    from the store and the heartbeat files).
    """
    folder = multiprocess_dir()
    if folder is None:
        return generate_latest(REGISTRY)
    from prometheus_client import multiprocess

    counted = CollectorRegistry(auto_describe=False)
    multiprocess.MultiProcessCollector(counted, path=folder)
    read = CollectorRegistry(auto_describe=False)
    for coll in [_status_collector, *_store_collectors.values()]:
        if coll is not None:
            read.register(coll)
    return generate_latest(counted) + generate_latest(read)

