"""The live per-minute feed: it follows the store, and the worker may also push.

The worker may run in another process or on another machine, so the feed's
source of truth is the ``minutes`` table. A :class:`FeedHub` (one per app)
polls each area's newest minute every ``api.stream_poll_s`` seconds (an index
look-up), and at once when the store's version token moves (looked at every
``VERSION_TICK_S``: on SQLite ``PRAGMA data_version``, one statement on a
connection of its own), and wakes the clients of that area when it moves. A worker running in
the same process may call :func:`publish` right after it writes a minute: the
clients wake at once and the pushed row is sent even before the store shows it.

Each client keeps the last minute it was sent and asks only for minutes after
it, so every minute goes out exactly once and in time order; a client that
resumes with ``Last-Event-ID`` (SSE) or ``?after=`` (WebSocket) is first
served every stored minute after that one, in batches, then follows live.
A minute written later than a newer one (a backfill filling an old gap) is not
sent by the live feed: ``/minutes`` has it.

When an area's newest minute moves, the hub's poll also reads the minutes
stored after the previous newest, once for all the area's clients, and keeps
the last ``RECENT_STORED`` of them: a client that is following live takes its
next minutes from there, without a query and without waiting for a worker
thread behind the API's requests; a client further behind (a resume, a new
client) reads the store itself.

Alerts: the hub also polls each area's newest ``alert_events.seq`` (written by
the worker's alert monitor on every open, new peak and close; in the same
worker thread as the minutes, one hop per tick) and wakes the area's clients
when it moves. Each client keeps the last ``seq`` it was sent and reads the
events after it, only when the hub's newest ``seq`` is above it (so a wake-up
for a minute costs each client one query, not two), in ``seq`` order, each right after the minute
that caused it (an event whose minute is not stored, a close after a gap, comes
after the minutes of its batch). A new client starts after the newest event; a
client resuming after a minute first gets the events of the minutes after it.

Every loop is bounded: clients end when the hub stops (server shutdown,
:meth:`FeedHub.stop` / :meth:`FeedHub.stop_threadsafe`), and between minutes
they wake every ``keepalive_s`` to send a keep-alive.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import weakref
from collections import deque
from collections.abc import AsyncGenerator, Mapping
from datetime import UTC, datetime, timedelta
from typing import Any

import anyio
from sqlalchemy.exc import SQLAlchemyError

from service import metrics
from service.api.params import utc
from service.store.read import Reader

log = logging.getLogger(__name__)

KEEPALIVE_S = 15.0
CATCH_UP_BATCH = 1000
RECENT_PUSHED = 256
RECENT_STORED = 256
"""Stored minutes per area the hub keeps after reading them once for every client (see :class:`FeedHub`)."""
STOP_TIMEOUT_S = 5.0
VERSION_TICK_S = 0.1
"""With a store version (see :class:`FeedHub`), how often the hub looks at it between full polls."""

_HUBS: weakref.WeakSet[FeedHub] = weakref.WeakSet()
_HUBS_LOCK = threading.Lock()


def live_dict(area: str, row: Mapping[str, Any], *, now: datetime | None = None) -> dict[str, Any]:
    """The ``/live`` JSON object of one minute row (without ``ships``)."""
    minute = utc(row["minute"])
    now = now or datetime.now(UTC)
    return {
        "area": area,
        "minute": minute.isoformat(),
        "deci": float(row["deci"]),
        "ln_deci": float(row["ln_deci"]),
        "n_ships": int(row["n_ships"]),
        "n_moving": int(row["n_moving"]),
        "n_no_length": int(row["n_no_length"]),
        "n_no_interval": int(row["n_no_interval"]),
        "coord_mode": str(row.get("coord_mode") or ""),
        "age_s": round((now - minute - timedelta(seconds=60)).total_seconds(), 3),
    }


def sse_event(area: str, row: Mapping[str, Any]) -> str:
    """One SSE ``minute`` event: ``id`` = the minute, ``data`` = the ``/live`` JSON."""
    payload = live_dict(area, row)
    return f"id: {payload['minute']}\nevent: minute\ndata: {json.dumps(payload)}\n\n"


ALERT_EVENT = "alert"
"""The ``event`` of an alert item yielded by :meth:`FeedHub.follow` (and the SSE event name)."""


def alert_payload(event: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON of an SSE ``alert`` event: the event row's ``data`` (the alert as of the change) and its ``type``."""
    data = event["data"]
    payload = dict(data) if isinstance(data, Mapping) else {"data": data}
    payload["type"] = event["type"]
    return payload


def sse_alert_event(event: Mapping[str, Any]) -> str:
    """One SSE ``alert`` event (no ``id``: a reconnecting client's Last-Event-ID stays its last minute)."""
    return f"event: {ALERT_EVENT}\ndata: {json.dumps(alert_payload(event))}\n\n"


def publish(area: str, minute_row: Mapping[str, Any]) -> None:
    """Push a just-written minute to every live feed of this process (thread-safe).

    Parameters
    ----------
    area : str
        The area's name.
    minute_row : mapping
        At least ``minute`` (aware UTC datetime), ``deci``, ``ln_deci``,
        ``n_ships``, ``n_moving``, ``n_no_length``, ``n_no_interval``; ``coord_mode`` optional.
    """
    with _HUBS_LOCK:
        hubs = list(_HUBS)
    for hub in hubs:
        hub.publish(area, minute_row)


class FeedHub:
    """Wakes the feed clients of each area when its newest stored minute moves."""

    def __init__(
        self,
        reader: Reader,
        areas: list[str],
        *,
        poll_s: float,
        keepalive_s: float = KEEPALIVE_S,
        version: Any = None,
    ) -> None:
        self.reader = reader
        # a service.api.db.StoreVersion: polled every VERSION_TICK_S (on SQLite one PRAGMA on a connection
        # of its own); a change triggers the full poll at once instead of up to poll_s later
        self.version = version
        self.areas = list(areas)
        self.poll_s = poll_s
        self.keepalive_s = keepalive_s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._events: dict[str, asyncio.Event] = {}
        self._newest: dict[str, datetime | None] = {}
        self._alert_seq: dict[str, int] = {}
        self._pushed: dict[str, deque[dict[str, Any]]] = {a: deque(maxlen=RECENT_PUSHED) for a in self.areas}
        # The minutes the poll found after the previous newest, read once for all clients: _recent[area]
        # holds every stored minute after _recent_from[area] up to _newest[area] (None: nothing held)
        self._recent: dict[str, deque[dict[str, Any]]] = {a: deque() for a in self.areas}
        self._recent_from: dict[str, datetime | None] = {a: None for a in self.areas}
        self._stop: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self.clients = 0

    # ------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._events = {a: asyncio.Event() for a in self.areas}
        self._task = asyncio.create_task(self._poll(), name="deci-feed-poll")
        with _HUBS_LOCK:
            _HUBS.add(self)

    async def stop(self) -> None:
        with _HUBS_LOCK:
            _HUBS.discard(self)
        if self._stop is not None:
            self._stop.set()
        if self._task is not None:
            # let a poll in flight finish (its connection goes back to the pool), then give up waiting
            done, _ = await asyncio.wait({self._task}, timeout=STOP_TIMEOUT_S)
            if not done:
                self._task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await self._task
            self._task = None

    def stop_threadsafe(self) -> None:
        """Stop every client from any thread (a signal handler, uvicorn's exit hook)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(stop.set)

    @property
    def stopped(self) -> bool:
        return self._stop is None or self._stop.is_set()

    # ------------------------------------------------------------ producers

    def publish(self, area: str, minute_row: Mapping[str, Any]) -> None:
        if area not in self._pushed or self._loop is None or self._loop.is_closed():
            return
        row = dict(minute_row)
        row["minute"] = utc(row["minute"])

        def _push() -> None:
            self._pushed[area].append(row)
            self._wake(area)

        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is self._loop:
            _push()
        else:
            self._loop.call_soon_threadsafe(_push)

    def _wake(self, area: str) -> None:
        old = self._events.get(area)
        self._events[area] = asyncio.Event()
        if old is not None:
            old.set()

    async def _poll(self) -> None:
        assert self._stop is not None
        # The poll's own thread budget: it never queues behind the API's requests for one of the default
        # limiter's threads; and a fixed schedule, so a slow poll does not stretch the period.
        limiter = anyio.CapacityLimiter(1)
        loop = asyncio.get_running_loop()
        due = loop.time()
        token: object = None
        while not self._stop.is_set():
            if self.version is not None and loop.time() < due:  # between full polls: has the store changed?
                now_token = await anyio.to_thread.run_sync(self._version_token, limiter=limiter)
                if now_token is None or now_token == token:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self._stop.wait(),
                                               timeout=max(0.0, min(VERSION_TICK_S, due - loop.time())))
                    continue
                token = now_token
            elif self.version is not None:
                token = await anyio.to_thread.run_sync(self._version_token, limiter=limiter)
            newest, seqs, fresh = await anyio.to_thread.run_sync(self._poll_store, limiter=limiter)
            for area, minute in newest.items():
                if minute is not None and minute != self._newest.get(area):
                    self._keep_recent(area, self._newest.get(area), minute, fresh.get(area))
                    self._newest[area] = minute
                    self._wake(area)
            for area, seq in seqs.items():
                if seq != self._alert_seq.get(area, 0):
                    self._alert_seq[area] = seq
                    self._wake(area)
            due = max(due + self.poll_s, loop.time())
            if self.version is None:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), timeout=max(0.0, due - loop.time()))

    def _version_token(self) -> object:
        """The store's version token, or None when unreadable (the full poll then comes at its time)."""
        try:
            token: object = self.version.current()
        except Exception as exc:
            log.debug("live feed: store version unreadable: %s", exc)
            return None
        return token

    def _poll_store(
        self,
    ) -> tuple[dict[str, datetime | None], dict[str, int], dict[str, list[dict[str, Any]] | None]]:
        """The areas' newest minutes, newest alert ``seq`` (each ``{}`` when unreadable), and for each area
        whose newest minute moved, the stored minutes after the previous newest (None when unreadable)."""
        try:
            newest = self._newest_minutes()
        except Exception as exc:  # the store may be briefly unavailable: keep polling
            log.warning("live feed: store poll failed: %s", exc)
            newest = {}
        fresh: dict[str, list[dict[str, Any]] | None] = {}
        for area, minute in newest.items():
            before = self._newest.get(area)
            if minute is not None and before is not None and minute > before:
                try:
                    fresh[area] = self._after(area, before)
                except Exception as exc:
                    log.warning("live feed: new minutes unreadable: %s", exc)
                    fresh[area] = None
        return newest, self._alert_seqs(), fresh

    def _keep_recent(self, area: str, before: datetime | None, newest: datetime,
                     rows: list[dict[str, Any]] | None) -> None:
        """Keep ``rows`` (every stored minute in ``(before, newest]``) for the clients; on the event loop."""
        recent = self._recent[area]
        if rows is not None:  # minutes stored after the poll read ``newest`` come with the next poll
            rows = [r for r in rows if r["minute"] <= newest]
        complete = (rows is not None and len(rows) < CATCH_UP_BATCH and before is not None
                    and all(r["minute"] > before for r in rows))
        if not complete:  # the first poll, a gap the hub did not read, or the newest minute went back
            recent.clear()
            self._recent_from[area] = newest  # from here on the hub holds every minute it sees
            return
        assert rows is not None
        if self._recent_from[area] is None:
            self._recent_from[area] = before
        recent.extend(rows)
        while len(recent) > RECENT_STORED:
            self._recent_from[area] = recent.popleft()["minute"]

    def _held(self, area: str, last: datetime | None) -> list[dict[str, Any]] | None:
        """The stored minutes after ``last`` when the hub holds all of them (then no query), else None."""
        since = self._recent_from[area]
        if last is None or since is None or last < since:
            return None
        return [r for r in self._recent[area] if r["minute"] > last]

    def _alert_seqs(self) -> dict[str, int]:
        try:
            return self.reader.alert_seqs(self.areas)
        except SQLAlchemyError as exc:  # an old store without alert_events, or briefly unavailable
            log.debug("live feed: alert poll failed: %s", exc)
            return {}

    def _first_alert_seq(self, area: str, after: datetime | None) -> int:
        try:
            return self.reader.alert_seq(area, upto=after)
        except SQLAlchemyError:
            return 0

    def _alerts_after(self, area: str, seq: int) -> list[dict[str, Any]]:
        try:
            events = self.reader.alert_events_after(area, seq, limit=CATCH_UP_BATCH)
        except SQLAlchemyError as exc:
            log.debug("live feed: alert events unreadable: %s", exc)
            return []
        for e in events:
            e["minute"] = utc(e["minute"])
            e["event"] = ALERT_EVENT
        return events

    def _newest_minutes(self) -> dict[str, datetime | None]:
        newest = self.reader.newest_minutes(self.areas)
        return {area: utc(value) if value is not None else None for area, value in newest.items()}

    # ------------------------------------------------------------ consumers

    async def follow(self, area: str, after: datetime | None) -> AsyncGenerator[dict[str, Any] | None, None]:
        """Minute rows of ``area`` after ``after`` in order, then live ones; ``None`` = keep-alive.

        Alert events come among them as dicts with ``event = "alert"`` (see the
        module docstring; :func:`alert_payload` gives their JSON). With
        ``after=None`` the newest stored minute comes first. Ends when the hub
        stops.
        """
        assert self._stop is not None, "FeedHub.start() first"
        stop = self._stop
        alert_seq = await anyio.to_thread.run_sync(self._first_alert_seq, area, after)
        if after is None:
            latest = await anyio.to_thread.run_sync(self.reader.latest_minute, area)
            if latest is not None:
                latest["minute"] = utc(latest["minute"])
                after = latest["minute"] - timedelta(microseconds=1)
        last = utc(after) if after is not None else None
        self.clients += 1
        metrics.FEED_CLIENTS.inc()
        try:
            while not stop.is_set():
                woken = self._events[area]
                held = self._held(area, last)  # a live client: what the hub's poll read for everyone
                rows = held if held is not None else await anyio.to_thread.run_sync(self._after, area, last)
                full = len(rows) >= CATCH_UP_BATCH
                if not full:
                    rows = self._merge_pushed(area, last, rows)
                # a client following live (rows the hub held) reads alert events only when the hub's poll
                # saw newer ones (it wakes the area then): no query per client and wake-up otherwise; one
                # that read the store itself (a new client, a resume, behind) reads the events beside them,
                # so each comes right after its minute even before the hub's first poll
                if held is None or self._alert_seq.get(area, 0) > alert_seq:
                    events = deque(await anyio.to_thread.run_sync(self._alerts_after, area, alert_seq))
                else:
                    events = deque()
                had_events = bool(events)
                for row in rows:
                    if stop.is_set():
                        return
                    while events and events[0]["minute"] < row["minute"]:  # events of earlier minutes, late
                        event = events.popleft()
                        alert_seq = event["seq"]
                        yield event
                    last = row["minute"]
                    metrics.feed_lag(area, (datetime.now(UTC) - last).total_seconds() - 60.0)
                    yield row
                    while events and events[0]["minute"] <= last:  # the events this minute caused
                        event = events.popleft()
                        alert_seq = event["seq"]
                        yield event
                if not full:  # the rest: events of minutes not stored (a close after a gap) or not yet seen
                    while events:
                        if stop.is_set():
                            return
                        event = events.popleft()
                        alert_seq = event["seq"]
                        yield event
                if full:
                    continue
                if not rows and not had_events:
                    waiter = asyncio.ensure_future(woken.wait())
                    stopper = asyncio.ensure_future(stop.wait())
                    try:
                        done, _ = await asyncio.wait(
                            {waiter, stopper}, timeout=self.keepalive_s, return_when=asyncio.FIRST_COMPLETED
                        )
                    finally:
                        waiter.cancel()
                        stopper.cancel()
                    if not done:
                        yield None
        finally:
            self.clients -= 1
            metrics.FEED_CLIENTS.dec()

    def _after(self, area: str, last: datetime | None) -> list[dict[str, Any]]:
        rows = self.reader.minutes_after(area, last, limit=CATCH_UP_BATCH)
        for r in rows:
            r["minute"] = utc(r["minute"])
        return rows

    def _merge_pushed(self, area: str, last: datetime | None, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        pushed = [r for r in self._pushed[area] if last is None or r["minute"] > last]
        if not pushed:
            return rows
        by_minute = {r["minute"]: r for r in pushed}
        by_minute.update({r["minute"]: r for r in rows})  # the stored row wins
        return [by_minute[m] for m in sorted(by_minute)]

