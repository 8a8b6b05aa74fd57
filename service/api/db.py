"""The API's caching over the store's read side (:class:`service.store.read.Reader`).

:class:`StoreVersion` names the store's last write cheaply, so that
aggregate results can be cached until the store changes: on SQLite it is
``PRAGMA data_version`` of one long-lived connection (it changes whenever
another connection commits); elsewhere it is the store's write counter
(``deci_meta.writes``, bumped in every write transaction), looked up at
most once per ``refresh_s``. :class:`ResultCache` keeps encoded responses
for one version (or, over :class:`Unversioned`, for a key that names its content).
:class:`SettledCache` keeps answers about ranges that end at or before the
newest stored minute across writes, until a write edits the past
(``deci_meta.edits``). :class:`StoreFacts` keeps what ``/readyz`` and ``/metrics``
read from the store, for one version and at most ``ttl_s``.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime, timedelta
from typing import Any

import anyio

from service.api.params import utc
from service.store.read import Reader


class StoreVersion:
    """A token that changes whenever the store has been written (see module doc)."""

    def __init__(self, reader: Reader, *, refresh_s: float = 1.0) -> None:
        self._reader = reader
        self._lock = threading.Lock()
        self._refresh_s = refresh_s
        self._sqlite = reader.dialect == "sqlite"
        self._token: object = None
        self._checked = 0.0

    def current(self) -> object:
        if self._sqlite:
            return self._reader.data_version()
        with self._lock:
            now = time.monotonic()
            if self._token is None or now - self._checked >= self._refresh_s:
                self._token = self._reader.write_count()
                self._checked = now
            return self._token

    def close(self) -> None:
        self._reader.close_data_version()


class Unversioned:
    """A :class:`StoreVersion` that never moves: a :class:`ResultCache` over it keys on content alone."""

    def current(self) -> object:
        return 0


class Coalesced:
    """``fn()`` in a worker thread, shared by the callers that arrive while it runs.

    A caller that comes while a call is running waits for that call's result
    instead of starting another; one that comes after it returned starts a new
    one. So every answer was computed during its caller's wait, never before
    it (``/metrics``: concurrent scrapes share one rendering of the counters;
    nothing is kept between scrapes).
    """

    def __init__(self, fn: Callable[[], Any]) -> None:
        self._fn = fn
        self._running: asyncio.Future[Any] | None = None

    async def _run(self) -> Any:
        try:
            return await anyio.to_thread.run_sync(self._fn)
        finally:
            self._running = None  # before the result is handed out: a later caller starts anew

    async def __call__(self) -> Any:
        if self._running is None:
            self._running = asyncio.ensure_future(self._run())
        return await asyncio.shield(self._running)  # a caller that goes away leaves the call to the others


STALE_WITHIN_S = 2.0
"""A ``stale_ok`` caller of :meth:`ResultCache.get` gets the version before's value only when that version
was seen current this recently (seconds)."""


class ResultCache:
    """A small LRU of encoded responses, each valid for one :class:`StoreVersion` token.

    :meth:`get` is single-flight: when many requests miss the same key at
    once, one computes (in a worker thread) and the others wait for it. The
    cache is bounded by entries and by total bytes, and holds only values of
    the newest token: the token never comes back, so when it moves the
    entries of older ones are dropped (under a live worker the keys move too,
    e.g. each new minute's snapshot, and stale entries would fill the bounds),
    each key's newest old value aside for ``stale_ok`` callers (below), until
    the key is computed again or the value is :data:`STALE_WITHIN_S` old.

    A caller that passes ``stale_ok`` and misses a key while another request
    computes it for the new version gets the key's value of the version
    before, instead of queueing behind the computation, when that version was
    still the current one :data:`STALE_WITHIN_S` ago or less (the answer of a
    moment ago; the store version itself is looked at only once per
    ``refresh_s``). The request that computes, and every request once it is
    done, gets the new value, so a client that asks one request at a time
    always gets the newest answer.
    """

    def __init__(self, version: StoreVersion | Unversioned, *, size: int = 256, max_bytes: int = 64 << 20) -> None:
        self._version = version
        self._size = size
        self._max_bytes = max_bytes
        self._bytes = 0
        self._items: OrderedDict[tuple, tuple[object, Any]] = OrderedDict()
        self._locks: dict[tuple, asyncio.Lock] = {}
        self._older: dict[tuple, tuple[Any, float]] = {}
        """For ``stale_ok`` callers: each key's newest value of an older version, with the (monotonic) time
        that version was last seen current; kept until recomputed or :data:`STALE_WITHIN_S` old."""
        self._seen_s = 0.0
        """When a lookup last found the token unchanged (monotonic)."""
        self._token: object = None
        self.hits = 0
        self.misses = 0
        self.stale_hits = 0

    @staticmethod
    def _cost(value: Any) -> int:
        if isinstance(value, (bytes, str)):
            return len(value)
        if isinstance(value, tuple):
            return sum(len(v) if isinstance(v, (bytes, str)) else 64 for v in value)
        return 1024

    def _lookup(self, key: tuple, token: object) -> Any:
        item = self._items.get(key)
        if item is not None and item[0] == token:
            self._items.move_to_end(key)
            self.hits += 1
            return item[1]
        return None

    def _drop_stale(self, token: object) -> None:
        """Forget the entries of every token but ``token`` (the current one), keeping them in ``_older``."""
        self._token = token
        now = time.monotonic()
        self._older = {k: v for k, v in self._older.items() if now - v[1] <= STALE_WITHIN_S}
        for key in [k for k, (t, _) in self._items.items() if t != token]:
            value = self._items.pop(key)[1]
            self._older[key] = (value, self._seen_s)
            self._bytes -= self._cost(value)
        self._seen_s = now

    def __len__(self) -> int:
        return len(self._items)

    def _current(self) -> object:
        """The store's current version token; when it moved, the entries of the one before go aside."""
        token = self._version.current()
        if token != self._token:
            self._drop_stale(token)
        else:
            self._seen_s = time.monotonic()
        return token

    def _keep(self, key: tuple, token: object, value: Any) -> None:
        self._items[key] = (token, value)
        self._bytes += self._cost(value)
        self._older.pop(key, None)
        while self._items and (len(self._items) > self._size or self._bytes > self._max_bytes):
            _, (_, dropped) = self._items.popitem(last=False)
            self._bytes -= self._cost(dropped)

    def holds(self, key: tuple) -> bool:
        """Whether ``key`` has a value of the store's current version (a look only: safe from a worker thread)."""
        item = self._items.get(key)
        return item is not None and item[0] == self._token

    def put_absent(self, key: tuple, value: Any) -> None:
        """Keep ``value`` for ``key`` under the current version unless it has one (a value computed
        elsewhere; called on the event loop)."""
        token = self._current()
        item = self._items.get(key)
        if item is None or item[0] != token:
            self._keep(key, token, value)

    async def get(self, key: tuple, compute: Callable[[], Any], *, stale_ok: bool = False) -> Any:
        """The cached value of ``key`` for the store's current version, else ``compute()`` (never None);
        ``stale_ok``: the version before's value while another request computes it (see the class)."""
        token = self._current()
        found = self._lookup(key, token)
        if found is not None:
            return found
        if stale_ok and (running := self._locks.get(key)) is not None and running.locked():
            older = self._older.get(key)
            if older is not None and time.monotonic() - older[1] <= STALE_WITHIN_S:
                self.stale_hits += 1
                return older[0]
        lock = self._locks.setdefault(key, asyncio.Lock())
        async with lock:
            token = self._version.current()
            found = self._lookup(key, token)
            if found is not None:
                return found
            value = await anyio.to_thread.run_sync(compute)
            self.misses += 1
            latest = self._version.current()  # a write may have landed during compute()
            if latest != self._token:
                self._drop_stale(latest)
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= self._cost(old[1])
            if latest == token:
                self._keep(key, token, value)
            else:  # computed across a write: served once, never cached; the answer of a moment ago
                self._older[key] = (value, time.monotonic())
        if not lock.locked():
            self._locks.pop(key, None)  # at worst a later miss computes twice: never a wrong value
        return value



SETTLED_ENTRIES = 4096
"""Answers a :class:`SettledCache` keeps at most (besides its bytes). The answers are small (a page
of /minutes some 15 kB, a day of CSV some 90 kB), and clients read history in turn: a dashboard
walking a month in pages asks for hundreds of them, one after another. An LRU holding fewer
answers than such a walk keeps none of them by the time they are asked again; the 32 MiB bound
is the one that holds memory."""


class SettledCache:
    """Answers about settled ranges, kept across writes until a write edits the past.

    Stored minutes change in two ways: a write adds minutes after its area's
    newest (the live worker, a backfill of new days), or it stores a minute at
    or before the newest (a replay, a backfill of old days, a gap filled); the
    second kind moves the store's edit count (``deci_meta.edits``, bumped in
    that write's transaction). A range ``[start, end)`` of an area is
    *settled* when ``end`` is at most one minute after the area's newest stored
    minute: adding minutes at the end leaves its rows as they are, so an answer
    computed from them holds until the edit count moves. A day of minutes as
    CSV or a page of a past range then costs a dictionary look-up while the
    live worker writes a minute every few seconds, where a
    :class:`ResultCache` entry lasts one write.

    :meth:`compute` (in a worker thread) reads the edit count and the newest
    minute, then the answer, then the edit count again, and keeps the answer
    only when the count did not move and the range is settled. :meth:`lookup`
    (on the event loop) reads the edit count once per :class:`StoreVersion`
    token, in a worker thread; entries of an older count are dropped. While that
    read runs, the other look-ups use the count read at the token before (seen
    current within :data:`STALE_WITHIN_S`), as :class:`ResultCache`'s
    ``stale_ok`` callers do. Bounded by bytes (32 MiB) and entries
    (:data:`SETTLED_ENTRIES`); thread-safe.
    """

    def __init__(self, reader: Reader, version: StoreVersion | Unversioned, *, size: int = SETTLED_ENTRIES,
                 max_bytes: int = 32 << 20) -> None:
        self._reader = reader
        self._version = version
        self._size = size
        self._max_bytes = max_bytes
        self._bytes = 0
        self._items: OrderedDict[tuple, tuple[str | None, Any]] = OrderedDict()
        self._guard = threading.Lock()
        self._seen: tuple[object, str | None] | None = None
        """(version token, edit count read at it)."""
        self._reading: asyncio.Lock | None = None
        self._seen_s = 0.0
        """When the token of ``_seen`` was last found current (monotonic)."""
        self.hits = 0

    async def _edits(self) -> str | None:
        token = self._version.current()
        seen = self._seen
        if seen is not None and seen[0] == token:
            self._seen_s = time.monotonic()
            return seen[1]
        if self._reading is None:
            self._reading = asyncio.Lock()
        if seen is not None and self._reading.locked() and time.monotonic() - self._seen_s <= STALE_WITHIN_S:
            return seen[1]  # being read for the new version: the count of a moment ago (as ResultCache's stale_ok)
        async with self._reading:
            seen = self._seen
            if seen is not None and seen[0] == token:
                return seen[1]
            edits = await anyio.to_thread.run_sync(self._reader.edit_count)
            self._seen, self._seen_s = (token, edits), time.monotonic()
            return edits

    async def lookup(self, key: tuple) -> Any:
        """The kept answer of ``key`` while the edit count is the one it was computed at, else None."""
        edits = await self._edits()
        with self._guard:
            item = self._items.get(key)
            if item is None:
                return None
            if item[0] != edits:
                self._drop(key)
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return item[1]

    def compute(self, key: tuple, area: str, end: datetime | None, compute: Callable[[], Any]) -> Any:
        """``compute()``, kept under ``key`` when the range ending at ``end`` (exclusive) is settled."""
        if end is None:
            return compute()
        edits, newest = self._reader.settled_marks(area)
        value = compute()
        if newest is not None and end <= utc(newest) + _MINUTE and self._reader.edit_count() == edits:
            self._put(key, edits, value)
        return value

    def _put(self, key: tuple, edits: str | None, value: Any) -> None:
        cost = ResultCache._cost(value)
        with self._guard:
            if key in self._items:
                self._drop(key)
            self._items[key] = (edits, value)
            self._bytes += cost
            while self._items and (len(self._items) > self._size or self._bytes > self._max_bytes):
                self._drop(next(iter(self._items)))

    def _drop(self, key: tuple) -> None:
        self._bytes -= ResultCache._cost(self._items.pop(key)[1])

    def __len__(self) -> int:
        return len(self._items)


_MINUTE = timedelta(minutes=1)


class StoreFacts:
    """What ``/readyz`` and ``/metrics`` read from the store, re-read only when it may have changed.

    :meth:`get` returns the value ``compute()`` gave for ``key`` while the
    store's :class:`StoreVersion` token is the same and it is younger than
    ``ttl_s`` (``api.stream_poll_s``: the live feed's own freshness; the TTL
    covers what moves without a write, such as a "last hour" window or a store
    that stopped answering). Otherwise it computes again, one caller at a time
    per key (others wait for that value). A failed ``compute()`` is never kept:
    the error reaches the caller, and the next call reads again. Synchronous
    (the routes call it from a worker thread) and thread-safe.
    """

    def __init__(self, version: StoreVersion, *, ttl_s: float) -> None:
        self._version = version
        self.ttl_s = float(ttl_s)
        self._items: dict[str, tuple[object, float, Any]] = {}
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()
        self._reading: Counter[str] = Counter()
        self.reads = 0

    def _token(self) -> object:
        try:
            return self._version.current()
        except Exception:  # the version itself unreadable: treat as changed (compute says why)
            return object()

    def peek(self, key: str) -> Any:
        """The kept value of ``key`` while it is valid (as :meth:`get` would return it), else None;
        never reads the store but for the version token (safe on the event loop)."""
        item = self._items.get(key)
        if item is None or time.monotonic() - item[1] >= self.ttl_s or item[0] != self._token():
            return None
        return item[2]

    @contextmanager
    def reading(self, key: str) -> Iterator[None]:
        """Marks ``key`` as being read again from the event loop, before the read reaches a worker thread
        (and :meth:`get`'s lock), for :meth:`while_read`."""
        self._reading[key] += 1
        try:
            yield
        finally:
            self._reading[key] -= 1

    def while_read(self, key: str) -> Any:
        """While ``key`` is being read again (:meth:`reading`, or :meth:`get` computing it), its value
        before, when that was valid :data:`STALE_WITHIN_S` ago or less (as :class:`ResultCache`'s
        ``stale_ok``), else None; safe on the event loop."""
        item, lock = self._items.get(key), self._locks.get(key)
        if item is None or not (self._reading[key] or (lock is not None and lock.locked())):
            return None
        return item[2] if time.monotonic() - item[1] <= self.ttl_s + STALE_WITHIN_S else None

    def get(self, key: str, compute: Callable[[], Any]) -> Any:
        with self._guard:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:
            token = self._token()
            item = self._items.get(key)
            now = time.monotonic()
            if item is not None and item[0] == token and now - item[1] < self.ttl_s:
                return item[2]
            value = compute()
            self.reads += 1
            self._items[key] = (token, now, value)
            return value
