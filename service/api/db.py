"""The API's read-only view of the SQL store (SQLAlchemy Core on ``service.store.schema``).

The API never writes: on SQLite its connections are ``query_only``. Times
are bound as aware UTC datetimes and come back as UTC (SQLite returns them
naive, :func:`service.api.params.utc` makes them aware).

:class:`StoreVersion` names the store's last write cheaply, so that
aggregate results can be cached until the store changes: on SQLite it is
``PRAGMA data_version`` of one long-lived connection (it changes whenever
another connection commits); elsewhere it is the store's write counter
(``deci_meta.writes``, bumped in every write transaction), looked up at
most once per ``refresh_s``.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from datetime import datetime
from typing import Any

import anyio
from sqlalchemy import Engine, create_engine, event, func, select

from service.store.schema import meta, minutes, ships
from service.store.sql import WRITES_KEY

MINUTE_COLUMNS = ("minute", "deci", "ln_deci", "n_ships", "n_moving")
SHIP_COLUMNS = (
    "mmsi",
    "lon",
    "lat",
    "x_deg",
    "y_deg",
    "sog_knots",
    "ship_class",
    "length_m",
    "interval_s",
    "d_min_deg",
    "radius_deg",
    "k",
    "entropy",
    "deci",
)


SQLITE_READERS = 8
"""SQLite connections of the API, all kept open (no overflow): see :func:`make_engine`."""


def make_engine(database_url: str) -> Engine:
    """A pooled engine for concurrent readers; SQLite connections are read-only.

    On SQLite the pool is fixed (``SQLITE_READERS`` connections, no overflow):
    while one connection of a process has a WAL database open, SQLite defers
    closing the file of every other one it closes (closing it would drop the
    process's POSIX locks), so overflow connections opened and closed under
    load would leave their descriptors open up to the peak. A request beyond
    the pool waits for a connection (reads take milliseconds).
    """
    if database_url.startswith("sqlite"):
        engine = create_engine(
            database_url,
            connect_args={"check_same_thread": False, "timeout": 30},
            pool_size=SQLITE_READERS,
            max_overflow=0,
        )

        @event.listens_for(engine, "connect")
        def _read_only(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA query_only = 1")
            cur.close()

        return engine
    return create_engine(database_url, pool_size=8, max_overflow=32, pool_pre_ping=True)


class StoreVersion:
    """A token that changes whenever the store has been written (see module doc)."""

    def __init__(self, engine: Engine, *, refresh_s: float = 1.0) -> None:
        self._engine = engine
        self._lock = threading.Lock()
        self._refresh_s = refresh_s
        self._sqlite = engine.dialect.name == "sqlite"
        self._raw: Any = None
        self._token: object = None
        self._checked = 0.0

    def current(self) -> object:
        with self._lock:
            if self._sqlite:
                if self._raw is None:
                    self._raw = self._engine.raw_connection()
                cur = self._raw.cursor()
                try:
                    cur.execute("PRAGMA data_version")
                    return cur.fetchone()[0]
                finally:
                    cur.close()
            now = time.monotonic()
            if self._token is None or now - self._checked >= self._refresh_s:
                # The store counts its writes in deci_meta (one key lookup, moved by every write,
                # upserts of existing rows included).
                with self._engine.connect() as conn:
                    self._token = conn.execute(
                        select(meta.c.value).where(meta.c.key == WRITES_KEY)).scalar_one_or_none()
                self._checked = now
            return self._token

    def close(self) -> None:
        with self._lock:
            if self._raw is not None:
                self._raw.close()
                self._raw = None


class ResultCache:
    """A small LRU of encoded responses, each valid for one :class:`StoreVersion` token.

    :meth:`get` is single-flight: when many requests miss the same key at
    once, one computes (in a worker thread) and the others wait for it. The
    cache is bounded by entries and by total bytes, and holds only values of
    the newest token: the token never comes back, so when it moves the
    entries of older ones are dropped (under a live worker the keys move too,
    e.g. each new minute's snapshot, and stale entries would fill the bounds).
    """

    def __init__(self, version: StoreVersion, *, size: int = 256, max_bytes: int = 64 << 20) -> None:
        self._version = version
        self._size = size
        self._max_bytes = max_bytes
        self._bytes = 0
        self._items: OrderedDict[tuple, tuple[object, Any]] = OrderedDict()
        self._locks: dict[tuple, asyncio.Lock] = {}
        self._token: object = None
        self.hits = 0
        self.misses = 0

    @staticmethod
    def _cost(value: Any) -> int:
        return len(value) if isinstance(value, (bytes, str)) else 1024

    def _lookup(self, key: tuple, token: object) -> Any:
        item = self._items.get(key)
        if item is not None and item[0] == token:
            self._items.move_to_end(key)
            self.hits += 1
            return item[1]
        return None

    def _drop_stale(self, token: object) -> None:
        """Forget the entries of every token but ``token`` (the current one)."""
        self._token = token
        for key in [k for k, (t, _) in self._items.items() if t != token]:
            self._bytes -= self._cost(self._items.pop(key)[1])

    def __len__(self) -> int:
        return len(self._items)

    async def get(self, key: tuple, compute: Callable[[], Any]) -> Any:
        """The cached value of ``key`` for the store's current version, else ``compute()`` (never None)."""
        token = self._version.current()
        found = self._lookup(key, token)
        if found is not None:
            return found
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
            if latest == token:  # a value computed across a write is served once, never cached
                self._items[key] = (token, value)
                self._bytes += self._cost(value)
            while self._items and (len(self._items) > self._size or self._bytes > self._max_bytes):
                _, (_, dropped) = self._items.popitem(last=False)
                self._bytes -= self._cost(dropped)
        if not lock.locked():
            self._locks.pop(key, None)  # at worst a later miss computes twice: never a wrong value
        return value


def area_span(engine: Engine, areas: list[str]) -> dict[str, tuple[datetime | None, datetime | None]]:
    """First and last stored minute of each area (two primary-key look-ups each)."""
    c = minutes.c
    out = {}
    with engine.connect() as conn:
        for area in areas:
            lo = conn.execute(select(func.min(c.minute)).where(c.area == area)).scalar()
            hi = conn.execute(select(func.max(c.minute)).where(c.area == area)).scalar()
            out[area] = (lo, hi)
    return out


def latest_minute(engine: Engine, area: str) -> dict[str, Any] | None:
    """The newest stored minute of ``area`` as a dict of :data:`MINUTE_COLUMNS`, or ``None``."""
    c = minutes.c
    stmt = (
        select(*(c[k] for k in MINUTE_COLUMNS), c.coord_mode)
        .where(c.area == area)
        .order_by(c.minute.desc())
        .limit(1)
    )
    with engine.connect() as conn:
        row = conn.execute(stmt).mappings().first()
    return dict(row) if row else None


def one_minute(engine: Engine, area: str, minute: datetime) -> dict[str, Any] | None:
    c = minutes.c
    stmt = select(*(c[k] for k in MINUTE_COLUMNS), c.coord_mode).where(c.area == area, c.minute == minute)
    with engine.connect() as conn:
        row = conn.execute(stmt).mappings().first()
    return dict(row) if row else None


def minute_ships(engine: Engine, area: str, minute: datetime) -> list[dict[str, Any]]:
    """The per-ship rows of one minute, by MMSI."""
    s = ships.c
    stmt = (
        select(*(s[k] for k in SHIP_COLUMNS))
        .where(s.area == area, s.minute == minute)
        .order_by(s.mmsi)
    )
    with engine.connect() as conn:
        return [dict(r) for r in conn.execute(stmt).mappings()]


def minutes_page(
    engine: Engine,
    area: str,
    *,
    start: datetime | None,
    end: datetime | None,
    after: datetime | None,
    limit: int,
) -> list[tuple]:
    """Up to ``limit`` minutes in ``[start, end)`` strictly after ``after``, in time order.

    Rows are tuples in :data:`MINUTE_COLUMNS` order (keyset pagination on the
    ``(area, minute)`` primary key).
    """
    c = minutes.c
    stmt = select(*(c[k] for k in MINUTE_COLUMNS)).where(c.area == area)
    if start is not None:
        stmt = stmt.where(c.minute >= start)
    if end is not None:
        stmt = stmt.where(c.minute < end)
    if after is not None:
        stmt = stmt.where(c.minute > after)
    stmt = stmt.order_by(c.minute).limit(limit)
    with engine.connect() as conn:
        return [tuple(r) for r in conn.execute(stmt)]


def iter_minutes(
    engine: Engine,
    area: str,
    *,
    start: datetime | None,
    end: datetime | None,
    after: datetime | None,
    chunk: int,
    limit: int | None = None,
) -> Iterator[tuple]:
    """Every minute of the range, fetched ``chunk`` rows at a time (bounded memory)."""
    sent = 0
    while limit is None or sent < limit:
        want = chunk if limit is None else min(chunk, limit - sent)
        rows = minutes_page(engine, area, start=start, end=end, after=after, limit=want)
        yield from rows
        sent += len(rows)
        if len(rows) < want:
            return
        after = rows[-1][0]
