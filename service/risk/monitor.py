"""The risk monitor: context, alerts and webhooks of every minute the pipeline stores.

:class:`RiskMonitor` is the one object the live worker and the backfill call
after each write of minutes, ``monitor.observe(minutes, ships, until=...)``.
For each newly stored minute of an area, in time order, it

1. computes the minute's context (:mod:`service.risk.context`): from the
   area's in-memory :class:`~service.risk.context.ContextWindow` for a short
   batch (the live case), or with :func:`~service.risk.context.context_frame`
   over the stored minutes of the baseline before the batch for a long one
   (a backfill's month: seconds, not minutes; the numbers are the same);
2. for a minute at or above some rule's threshold, takes its top contributors
   from its ships (:func:`~service.risk.explain.explain_ships`; ``[]`` when
   the ships are not given);
3. steps the :class:`~service.risk.alerts.AlertEngine` (a minute with no ships
   is below; minutes not stored are below);

then closes, with :meth:`~service.risk.alerts.AlertEngine.advance`, what the
minutes before ``until`` that had nothing stored close, and writes the changed
episodes, their events, the webhook messages (when delivering) and the
engine's state in one transaction
(:meth:`service.store.Store.record_alert_changes`). A
:class:`~service.risk.webhooks.WebhookDeliverer` thread of its own delivers
the messages: a dead or hanging receiver never slows :meth:`observe`.

Events are stored in the order ``(minute, area, rule)``, whatever the batches
were: a live run fed minute by minute and a backfill of the same minutes in
one batch store the same ``alerts`` and ``alert_events`` rows.

Restarts: the state saved with each write carries, per area, the last
evaluated minute (``through_ms``). :meth:`start` loads it and evaluates the
stored minutes after it (written before a crash, never evaluated); with no
saved state it rebuilds the engine from the stored episodes and the last
minutes (:meth:`~service.risk.alerts.AlertEngine.rebuild`) and goes on from
the newest stored minute. Either way it seeds each area's context window
with the stored minutes of the last ``baseline_days`` (one query per area).

Failures: :meth:`observe` never raises for an alert-side problem except a
:class:`~ingest.errors.StoreError` (the store could not be read or written):
anything else is logged and counted (``counters``), and the batch is left
unevaluated. After a ``StoreError`` the engine is back as it was before the
call, and the next call first evaluates the stored minutes it missed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ingest.errors import ConfigError, StoreError
from ingest.units import MINUTE_MS
from service.risk.alerts import AlertEngine, AlertEvent, AlertMinute, AlertRule, Episode
from service.risk.context import (
    ContextParams,
    ContextWindow,
    MinuteContext,
    context_frame,
    minute_context,
    windows_from_settings,
)
from service.risk.explain import explain_ships
from service.risk.webhooks import Webhook, WebhookDeliverer, outbox_messages

if TYPE_CHECKING:
    from service.settings import Settings
    from service.store import Store

__all__ = ["LONG_BATCH_MINUTES", "MonitorCounters", "RiskMonitor"]

log = logging.getLogger(__name__)

LONG_BATCH_MINUTES = 60
"""An area's batch longer than this is placed in context with one ``context_frame`` over the store."""

TopFn = Callable[[int], list[dict[str, Any]]]


@dataclass
class MonitorCounters:
    """What the monitor did, for ``/metrics`` and ``/readyz``."""

    minutes: int = 0
    """Stored minutes evaluated."""
    events: int = 0
    """Alert state changes stored."""
    ignored: int = 0
    """Minutes at or before an area's last evaluated minute (a replay, or a backfill of the past): skipped."""
    errors: int = 0
    """Alert-side failures logged (the batch was left unevaluated)."""
    store_errors: int = 0
    last_error: str | None = None
    last_error_at_s: float | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {
                "minutes": self.minutes,
                "events": self.events,
                "ignored": self.ignored,
                "errors": self.errors,
                "store_errors": self.store_errors,
                "last_error": self.last_error,
                "last_error_at_s": self.last_error_at_s,
            }


@dataclass(frozen=True)
class _Latest:
    minute_ms: int
    ln_deci: float
    n_ships: int
    context: MinuteContext


def _minute_ms(values: Any) -> np.ndarray:
    """Epoch milliseconds of a column of UTC datetimes (or of int64 milliseconds)."""
    series = pd.Series(values)
    if pd.api.types.is_integer_dtype(series):
        return series.to_numpy(dtype=np.int64)
    return np.asarray(pd.DatetimeIndex(series).tz_convert("UTC").as_unit("ms").asi8, dtype=np.int64)


def _until_ms(until: datetime | pd.Timestamp | int | None) -> int | None:
    if until is None:
        return None
    if isinstance(until, int | np.integer):
        return int(until)
    ts = pd.Timestamp(until)
    ts = ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")
    return int(ts.value // 1_000_000)


def _opt(x: float) -> float | None:
    return None if np.isnan(x) else float(x)


class _Ships:
    """The ships of one batch, looked up by area and minute (sorted once per area on first use)."""

    def __init__(self, ships: pd.DataFrame | None) -> None:
        self.ships = ships
        self._by_area: dict[str, tuple[pd.DataFrame, np.ndarray]] = {}

    def of(self, area: str, minute_ms: int) -> pd.DataFrame | None:
        if self.ships is None or self.ships.empty:
            return None
        if area not in self._by_area:
            part = self.ships.loc[self.ships["area"].to_numpy() == area]
            ms = _minute_ms(part["minute"])
            order = np.argsort(ms, kind="stable")
            self._by_area[area] = (part.iloc[order], ms[order])
        part, ms = self._by_area[area]
        lo, hi = np.searchsorted(ms, [minute_ms, minute_ms + 1])
        return part.iloc[int(lo) : int(hi)] if hi > lo else None


class RiskMonitor:
    """Context, alerts and webhooks of the minutes written to a store (module docstring).

    Parameters
    ----------
    settings : Settings
        ``[[areas]]``, ``[context]`` and ``[alerts]``.
    store : Store
        The store the minutes are written to; the alerts go to the same one.
    deliver : bool
        Queue webhook messages for the state changes (and run the deliverer).
        ``True`` for the live worker; a backfill passes ``False`` unless
        ``--deliver-alerts`` is given (its episodes are stored either way).
    poll_s : float
        How often the deliverer looks at the outbox when not woken.
    long_batch_minutes : int
        Batches of an area longer than this take the vectorised context path.

    Examples
    --------
    >>> monitor = RiskMonitor(settings, store).start()          # doctest: +SKIP
    >>> store.write(minutes, ships, stats)                      # doctest: +SKIP
    >>> monitor.observe(minutes, ships, until=end_ms)           # doctest: +SKIP
    >>> monitor.stop()                                          # doctest: +SKIP
    """

    def __init__(
        self,
        settings: Settings,
        store: Store,
        *,
        deliver: bool = True,
        poll_s: float = 1.0,
        long_batch_minutes: int = LONG_BATCH_MINUTES,
    ) -> None:
        self.settings = settings
        self.store = store
        self.rules = tuple(AlertRule.from_settings(r) for r in settings.alerts.rules)
        self._rule_index = {r.name: i for i, r in enumerate(self.rules)}
        self.areas = tuple(a.name for a in settings.areas)
        self.windows: dict[str, ContextWindow] = windows_from_settings(settings)
        self.webhooks = tuple(Webhook.from_settings(h) for h in settings.alerts.webhooks)
        self.deliver = bool(deliver)
        self.long_batch_minutes = int(long_batch_minutes)
        self.engine = AlertEngine(self.rules)
        self.counters = MonitorCounters()
        self.deliverer: WebhookDeliverer | None = None
        if self.deliver and self.webhooks:
            self.deliverer = WebhookDeliverer.from_settings(store.outbox(), settings, poll_s=poll_s)
        self._through: dict[str, int] = {}
        self._latest: dict[str, _Latest] = {}
        self._lock = threading.RLock()
        self._started = False
        self._needs_replay = False

    # ------------------------------------------------------------------ lifetime

    def start(self, *, _batch_first_ms: Mapping[str, int] | None = None) -> RiskMonitor:
        """Restore (or rebuild) the alert state, seed the context windows, evaluate what a crash left.

        Call it before the first write of minutes: with no saved state, the
        monitor goes on from the newest stored minute of each area. (Started
        by the first :meth:`observe` instead, it goes on from the newest minute
        before that call's minutes.)

        Raises
        ------
        StoreError
            The store cannot be read or the replayed changes cannot be written.
        """
        with self._lock:
            if not self._started:
                self._restore(_batch_first_ms or {})
                self._started = True
            if self.deliverer is not None:
                self.deliverer.start()
                self.deliverer.wake()  # messages left pending by an earlier run
        return self

    def stop(self, timeout_s: float | None = None) -> bool:
        """Stop the deliverer thread (pending messages stay in the outbox); True when it ended."""
        if self.deliverer is None:
            return True
        return self.deliverer.stop(timeout_s)

    def __enter__(self) -> RiskMonitor:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ restoring

    def _params(self, area: str) -> ContextParams:
        return self.windows[area].params

    def _history_ms(self) -> int:
        return self.engine.history_minutes() * MINUTE_MS

    def _restore(self, batch_first_ms: Mapping[str, int]) -> None:
        state = self.store.alert_state()
        through: dict[str, int] = {}
        engine: AlertEngine | None = None
        if state is not None:
            try:
                engine = AlertEngine.restored(self.rules, state)
                through = {str(a): int(m) for a, m in dict(state.get("through_ms") or {}).items()}
            except (ConfigError, KeyError, TypeError, ValueError) as exc:
                log.warning("alert state not usable (%s): rebuilding it from the stored alerts", exc)
                engine, through = None, {}
        recent: dict[str, list[AlertMinute]] = {}
        rebuild_through: dict[str, int] = {}
        replay: list[tuple[str, pd.DataFrame]] = []
        for area in self.areas:
            newest = self.store.newest_minute_ms(area)
            if newest is None:
                continue
            params = self._params(area)
            known = through.get(area)
            if known is None:  # no saved state, or an area new to it: go on from the newest stored minute
                before = batch_first_ms.get(area)
                known = newest if before is None else self.store.newest_minute_ms(area, before)
                if known is None:  # nothing stored before the first batch: all of it is new
                    through[area] = before - MINUTE_MS  # type: ignore[operator]
                    continue
                rebuild_through[area] = known
            start_ms = min(known, newest) - params.baseline_ms - self._history_ms()
            rows = self.store.read_minutes(area, start=pd.Timestamp(start_ms, unit="ms", tz="UTC"))
            if rows.empty:
                continue
            rows = rows.assign(minute_ms=_minute_ms(rows["minute"]))
            self._reseed(area, rows)
            if area in rebuild_through:
                recent_rows = rows.loc[rows["minute_ms"].to_numpy() > known - self._history_ms()]
                recent[area] = self._alert_minutes(area, rows, recent_rows, self._stored_top(area))
            elif newest > known:
                replay.append((area, rows))
            through[area] = known
        if engine is None:
            engine = AlertEngine.rebuild(self.rules, self.store.latest_alerts(), recent, rebuild_through)
            log.info("alert state rebuilt from the stored alerts (areas: %s)", ", ".join(sorted(rebuild_through)) or "none")
        elif rebuild_through:  # areas the saved state did not know yet
            stored = self.store.latest_alerts()
            for area, last in rebuild_through.items():
                fresh = AlertEngine.rebuild(self.rules, [e for e in stored if e.area == area],
                                            {area: recent.get(area, [])}, {area: last})
                _merge_tracks(engine, fresh, area)
        self.engine = engine
        self._through = through
        events: list[AlertEvent] = []
        for area, rows in replay:
            after = rows.loc[rows["minute_ms"].to_numpy() > through[area]]
            log.warning("evaluating %d stored minute(s) of %s written after the last alert state", len(after), area)
            events.extend(self._evaluate_frame(area, rows, after, self._stored_top(area)))
        if replay or rebuild_through or state is None:
            self._record(events)

    def _reseed(self, area: str, rows: pd.DataFrame) -> None:
        """A fresh window of ``area`` holding the stored rows of the ``baseline_days`` before the newest.

        ``rows`` (``minute_ms``, ``ln_deci``, ``n_ships``) hold at least those
        days; the newest row also becomes the area's latest context.
        """
        old = self.windows[area]
        ms = rows["minute_ms"].to_numpy(dtype=np.int64)
        if ms.size == 0:
            return
        values = rows["ln_deci"].to_numpy(dtype=np.float64)
        newest = int(np.argmax(ms))
        keep = ms >= int(ms[newest]) - old.params.baseline_ms
        window = ContextWindow(old.tz, old.params)
        window.seed(ms[keep], values[keep])
        self.windows[area] = window
        ctx = minute_context(int(ms[newest]), float(values[newest]), ms[keep], values[keep], old.tz, old.params)
        self._set_latest(area, _Latest(int(ms[newest]), float(values[newest]), int(rows["n_ships"].iloc[newest]), ctx))

    def _stored_top(self, area: str) -> TopFn:
        def top(minute_ms: int) -> list[dict[str, Any]]:
            ships = self.store.read_ships(area, pd.Timestamp(minute_ms, unit="ms", tz="UTC"))
            return self._top_of(ships)

        return top

    # ------------------------------------------------------------------ evaluating

    def _top_of(self, ships: pd.DataFrame | None) -> list[dict[str, Any]]:
        if ships is None or ships.empty:
            return []
        try:
            return explain_ships(ships, top_only=True).top()  # the neighbours of the top ships only
        except Exception as exc:  # a malformed ships frame costs the explanation, never the alert
            self._count_error(f"explaining a minute: {type(exc).__name__}: {exc}")
            return []

    def _above_any(self, area: str, minute: AlertMinute) -> bool:
        return any(r.applies_to(area) and r.is_above(minute) for r in self.rules)

    def _alert_minutes(self, area: str, history: pd.DataFrame, rows: pd.DataFrame, top: TopFn) -> list[AlertMinute]:
        """:class:`AlertMinute` of ``rows`` (stored minutes of ``area``), their context taken over ``history``."""
        if rows.empty:
            return []
        params = self._params(area)
        first = int(rows["minute_ms"].min())
        frame = history[["minute_ms", "ln_deci"]].rename(columns={"minute_ms": "minute"})
        ctx = context_frame(frame, self.windows[area].tz, params, since=pd.Timestamp(first, unit="ms", tz="UTC"))
        ctx_ms = _minute_ms(ctx["minute"])
        at = {m: i for i, m in enumerate(ctx_ms.tolist())}
        pct = ctx["percentile"].to_numpy(dtype=np.float64)
        levels = ctx["level"].tolist()
        out = []
        ordered = rows.sort_values("minute_ms", kind="stable")
        for m, x, n in zip(ordered["minute_ms"].tolist(), ordered["ln_deci"].tolist(), ordered["n_ships"].tolist(),
                           strict=True):
            i = at[int(m)]
            am = AlertMinute(int(m), float(x), int(n), str(levels[i]), _opt(float(pct[i])))
            if self._above_any(area, am):
                am = replace(am, top=tuple(top(int(m))))
            out.append(am)
        return out

    def _evaluate_frame(self, area: str, history: pd.DataFrame, rows: pd.DataFrame, top: TopFn) -> list[AlertEvent]:
        """Step the engine over ``rows`` (after the area's last evaluated minute), contexts by ``context_frame``."""
        events: list[AlertEvent] = []
        minutes = self._alert_minutes(area, history, rows, top)
        for am in minutes:
            events.extend(self.engine.step(area, am))
        if minutes:
            self._count(minutes=len(minutes))
            last = minutes[-1]
            self._through[area] = max(self._through.get(area, last.minute_ms), last.minute_ms)
            window = self.windows[area]
            if window.newest_ms is None or last.minute_ms >= window.newest_ms:
                self._reseed(area, history)
        return events

    def _evaluate_window(self, area: str, rows: pd.DataFrame, ships: _Ships) -> list[AlertEvent]:
        """Step the engine over ``rows`` one by one, contexts from the area's window (the live path)."""
        events: list[AlertEvent] = []
        window = self.windows[area]
        n_done = 0
        for m, x, n in zip(rows["minute_ms"].tolist(), rows["ln_deci"].tolist(), rows["n_ships"].tolist(), strict=True):
            ctx = window.observe(int(m), float(x))
            am = AlertMinute.of(int(m), float(x), int(n), ctx)
            if self._above_any(area, am):
                am = replace(am, top=tuple(self._top_of(ships.of(area, int(m)))))
            events.extend(self.engine.step(area, am))
            self._through[area] = max(self._through.get(area, int(m)), int(m))
            self._set_latest(area, _Latest(int(m), float(x), int(n), ctx))
            n_done += 1
        self._count(minutes=n_done)
        return events

    def _evaluate_batch(self, area: str, rows: pd.DataFrame, ships: _Ships) -> list[AlertEvent]:
        rows = rows.sort_values("minute_ms", kind="stable").drop_duplicates("minute_ms", keep="last")
        last = self._through.get(area)
        if last is not None:
            old = rows["minute_ms"].to_numpy() <= last
            if old.any():
                self._count(ignored=int(old.sum()))
                log.info("%d minute(s) of %s at or before its last evaluated minute %s: not evaluated again",
                         int(old.sum()), area, pd.Timestamp(last, unit="ms", tz="UTC").isoformat())
                rows = rows.loc[~old]
        if rows.empty:
            return []
        window = self.windows[area]
        first = int(rows["minute_ms"].iloc[0])
        in_order = window.newest_ms is None or first > window.newest_ms
        if in_order and len(rows) <= self.long_batch_minutes:
            return self._evaluate_window(area, rows, ships)
        # Long (or out of order): the stored baseline before the batch, plus the batch, at once.
        params = self._params(area)
        stored = self.store.read_minutes(area, start=pd.Timestamp(first - params.baseline_ms, unit="ms", tz="UTC"))
        stored = stored.assign(minute_ms=_minute_ms(stored["minute"]))[["minute_ms", "ln_deci", "n_ships"]]
        history = (
            pd.concat([stored, rows[["minute_ms", "ln_deci", "n_ships"]]], ignore_index=True)
            .drop_duplicates("minute_ms", keep="last")
            .sort_values("minute_ms", kind="stable")
            .reset_index(drop=True)
        )

        def top(minute_ms: int) -> list[dict[str, Any]]:
            return self._top_of(ships.of(area, minute_ms))

        return self._evaluate_frame(area, history, rows, top)

    def _replay_missed(self) -> list[AlertEvent]:
        """After a failed write: evaluate the stored minutes after each area's last evaluated one."""
        events: list[AlertEvent] = []
        for area in self.areas:
            last = self._through.get(area)
            if last is None:
                continue
            params = self._params(area)
            history = self.store.read_minutes(area, start=pd.Timestamp(last - params.baseline_ms, unit="ms", tz="UTC"))
            if history.empty:
                continue
            history = history.assign(minute_ms=_minute_ms(history["minute"]))
            after = history.loc[history["minute_ms"].to_numpy() > last]
            if not after.empty:
                events.extend(self._evaluate_frame(area, history, after, self._stored_top(area)))
        return events

    def _advance(self, until_ms: int, areas: Iterable[str]) -> list[AlertEvent]:
        events: list[AlertEvent] = []
        last = until_ms - MINUTE_MS
        for area in areas:
            if area not in self.windows:
                continue
            known = self._through.get(area)
            if known is not None and last <= known:
                continue
            events.extend(self.engine.advance(area, last))
            self._through[area] = last
        return events

    def _order(self, events: list[AlertEvent]) -> list[AlertEvent]:
        return sorted(
            events, key=lambda e: (e.minute_ms, e.episode.area, self._rule_index.get(e.episode.rule, len(self.rules)))
        )

    def _state(self) -> dict[str, Any]:
        return {**self.engine.state(), "through_ms": dict(sorted(self._through.items()))}

    def _record(self, events: list[AlertEvent]) -> list[AlertEvent]:
        ordered = self._order(events)
        episodes: dict[str, Episode] = {}
        for ev in ordered:
            episodes[ev.episode.id] = ev.episode
        rows = outbox_messages(ordered, self.webhooks) if self.deliver and self.webhooks else []
        self.store.record_alert_changes(list(episodes.values()), ordered, rows, self._state())
        self._count(events=len(ordered))
        if rows and self.deliverer is not None:
            self.deliverer.wake()
        return ordered

    # ------------------------------------------------------------------ the one call

    def observe(
        self,
        minutes: pd.DataFrame | None,
        ships: pd.DataFrame | None = None,
        *,
        until: datetime | pd.Timestamp | int | None = None,
        areas: Sequence[str] | None = None,
    ) -> list[AlertEvent]:
        """Evaluate the minutes just written to the store; the alert state changes it stored, in order.

        Parameters
        ----------
        minutes : DataFrame or None
            The minutes of the write (``area``, ``minute``, ``ln_deci``, ``n_ships``), any order.
        ships : DataFrame, optional
            Their ships (the stored ``ships`` columns), for the top contributors; ``None``: none.
        until : datetime or int (epoch ms), optional
            Every minute of ``areas`` before it is final (the end of the closed
            minutes, or of the backfilled month): the minutes with nothing
            stored close what they close now.
        areas : sequence of str, optional
            The areas ``until`` speaks for (default: every configured area).

        Raises
        ------
        StoreError
            The store could not be read or written (nothing of this call is
            kept; the next call evaluates these minutes again from the store).
        """
        with self._lock:
            snapshot = self.engine.state()
            through = dict(self._through)
            latest = dict(self._latest)
            try:
                frame = None
                if minutes is not None and not minutes.empty:
                    frame = minutes.assign(minute_ms=_minute_ms(minutes["minute"]))
                if not self._started:
                    firsts = {} if frame is None else frame.groupby("area")["minute_ms"].min().to_dict()
                    self.start(_batch_first_ms={str(a): int(m) for a, m in firsts.items()})
                events: list[AlertEvent] = []
                if self._needs_replay:
                    events.extend(self._replay_missed())
                if frame is not None:
                    batch_ships = _Ships(ships)
                    for area in pd.unique(frame["area"].to_numpy()).tolist():
                        if area not in self.windows:
                            self._count_error(f"minutes of area {area!r}, which is not configured: skipped")
                            continue
                        rows = frame.loc[frame["area"].to_numpy() == area, ["minute_ms", "ln_deci", "n_ships"]]
                        events.extend(self._evaluate_batch(str(area), rows, batch_ships))
                until_ms = _until_ms(until)
                if until_ms is not None:
                    events.extend(self._advance(until_ms, self.areas if areas is None else areas))
                changed = self._through != through or bool(events) or self._needs_replay
                stored = self._record(events) if changed else []
                self._needs_replay = False
                return stored
            except StoreError as exc:
                self._rollback(snapshot, through, latest)
                self._needs_replay = self._started
                with self.counters._lock:
                    self.counters.store_errors += 1
                    self.counters.last_error = f"store: {exc.message}"
                    self.counters.last_error_at_s = time.time()
                raise
            except Exception as exc:  # an alert-side bug must never stop the pipeline
                self._rollback(snapshot, through, latest)
                log.exception("evaluating alerts failed; the batch is left unevaluated")
                self._count_error(f"{type(exc).__name__}: {exc}")
                return []

    def _rollback(self, snapshot: Mapping[str, Any], through: dict[str, int], latest: dict[str, _Latest]) -> None:
        self.engine.load(snapshot)
        self._through = through
        self._latest = latest

    # ------------------------------------------------------------------ views (any thread)

    def _set_latest(self, area: str, latest: _Latest) -> None:
        old = self._latest.get(area)
        if old is None or latest.minute_ms >= old.minute_ms:
            self._latest[area] = latest

    def latest_context(self, area: str) -> tuple[int, float, MinuteContext] | None:
        """``(minute_ms, ln_deci, context)`` of the newest evaluated minute of ``area``."""
        item = self._latest.get(area)
        return None if item is None else (item.minute_ms, item.ln_deci, item.context)

    def contexts(self) -> dict[str, dict[str, Any]]:
        """Per area with a stored minute: ``minute_ms``, ``ln_deci``, ``n_ships`` and the context (with ``level_code``)."""
        out = {}
        for area, item in sorted(dict(self._latest).items()):
            out[area] = {
                "minute_ms": item.minute_ms,
                "ln_deci": item.ln_deci,
                "n_ships": item.n_ships,
                **item.context.as_dict(),
                "level_code": item.context.level_code,
            }
        return out

    def open_counts(self) -> dict[tuple[str, str], int]:
        """Open episodes per ``(area, rule)``, 0 for every rule that applies to an area (``deci_alerts_open``)."""
        with self._lock:
            episodes = self.engine.open_episodes()
        out = {(a, r.name): 0 for a in self.areas for r in self.rules if r.applies_to(a)}
        for ep in episodes:
            out[(ep.area, ep.rule)] = out.get((ep.area, ep.rule), 0) + 1
        return out

    def open_by_area(self) -> dict[str, int]:
        """Open episodes per area (the overview's ``open_alerts``)."""
        out = dict.fromkeys(self.areas, 0)
        for (area, _rule), n in self.open_counts().items():
            out[area] = out.get(area, 0) + n
        return out

    def delivery(self) -> dict[str, Any]:
        """``deci_webhook_deliveries_total{result}`` counts and the last error (zeros when not delivering)."""
        if self.deliverer is None:
            return {"delivered": 0, "retried": 0, "failed": 0, "last_error": None, "last_error_at_s": None}
        return self.deliverer.counters.snapshot()

    def status(self) -> dict[str, Any]:
        """Everything above in one JSON-able dict (the worker's status file and ``/readyz`` details)."""
        return {
            "contexts": self.contexts(),
            "open_alerts": self.open_by_area(),
            "monitor": self.counters.snapshot(),
            "webhooks": {"enabled": self.deliverer is not None, **self.delivery()},
        }

    # ------------------------------------------------------------------ counting

    def _count(self, *, minutes: int = 0, events: int = 0, ignored: int = 0) -> None:
        with self.counters._lock:
            self.counters.minutes += minutes
            self.counters.events += events
            self.counters.ignored += ignored

    def _count_error(self, message: str) -> None:
        log.warning("risk monitor: %s", message)
        with self.counters._lock:
            self.counters.errors += 1
            self.counters.last_error = message
            self.counters.last_error_at_s = time.time()


def _merge_tracks(engine: AlertEngine, other: AlertEngine, area: str) -> None:
    """Give ``engine`` the tracks of ``area`` that ``other`` rebuilt (an area new to a saved state)."""
    state = engine.state()
    extra = [t for t in other.state()["tracks"] if t["area"] == area]
    known = {(t["rule"], t["area"]) for t in state["tracks"]}
    state["tracks"].extend(t for t in extra if (t["rule"], t["area"]) not in known)
    engine.load(state)
