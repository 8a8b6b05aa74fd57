"""One SQLAlchemy engine (one connection pool) per process and database, for the writer and the reader.

:func:`engine_for` makes the engine of a database URL on first use and hands
the same one to every later caller in the process (the store's writer,
:class:`service.store.sql.SqlStore`, and its read side,
:class:`service.store.read.Reader`), counting its users; :func:`release`
gives one back, and the last one disposes the pool. ``deci run`` (the live
worker and the API in one process) thus holds one pool on its database.

SQLite runs in WAL mode with ``synchronous=NORMAL`` and a busy timeout, so
readers never wait for the writer and never see ``database is locked``; every
transaction begins explicitly (``BEGIN DEFERRED``, or ``BEGIN IMMEDIATE`` for a
write: execution option ``sqlite_begin``). A connection used by the reader
(execution option :data:`READ_ONLY`) is ``PRAGMA query_only``; the pragma is
switched only when a pooled connection passes from reads to writes or back.
The pool is fixed (:data:`SQLITE_POOL_SIZE` connections, no overflow): while
one connection of a process has a WAL database open, SQLite defers closing
the file of every other one it closes (closing it would drop the process's
POSIX locks), so overflow connections opened and closed under load would
leave their descriptors open up to the peak. A request beyond the pool waits
for a connection (reads take milliseconds).

PostgreSQL is reached with ``postgresql+psycopg://`` URLs (psycopg 3), its
session time zone set to UTC and its ``lock_timeout`` to the busy timeout.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.engine import URL, make_url

from ingest.errors import ConfigError
from service.settings import redact_url

BUSY_TIMEOUT_MS = 60_000
"""How long a connection waits for another one's lock before giving up (default of ``store.busy_timeout_s``)."""

SQLITE_READERS = 8
"""SQLite connections the readers (the API's request threads) may hold at once."""

SQLITE_POOL_SIZE = SQLITE_READERS + 2
"""SQLite connections of the pool, all kept open (no overflow): the readers' and two for the writer."""

PG_POOL_SIZE = 8
PG_MAX_OVERFLOW = 32
"""PostgreSQL pool: connections kept open, and how many more may be opened under load."""

READ_ONLY = "deci_read_only"
"""Execution option of the reader's connections: on SQLite their transactions run ``query_only``."""

_SQLITE_BEGIN = {"DEFERRED": "BEGIN DEFERRED", "IMMEDIATE": "BEGIN IMMEDIATE", "EXCLUSIVE": "BEGIN EXCLUSIVE"}
"""The only transaction openings an execution option ``sqlite_begin`` may ask for."""


@dataclass
class _Shared:
    engine: Engine
    users: int


_lock = threading.Lock()
_engines: dict[tuple[str, int], _Shared] = {}
_pid = os.getpid()


def _this_process() -> None:
    """In a forked child, forget the parent's engines (their connections belong to the parent).

    Called with ``_lock`` held.
    """
    global _pid
    if os.getpid() != _pid:
        for shared in _engines.values():
            shared.engine.dispose(close=False)
        _engines.clear()
        _pid = os.getpid()


def check_url(url: str) -> URL:
    """``url`` parsed, if the store can use it.

    Raises
    ------
    ConfigError
        When it is not a SQLite file or a ``postgresql+psycopg://`` URL.
    """
    parsed = make_url(url)
    safe_url = redact_url(url)  # messages never carry the password
    dialect = parsed.get_backend_name()
    if dialect == "sqlite":
        database = parsed.database or ""
        if database in ("", ":memory:") or database.startswith("file:"):
            raise ConfigError(
                f"store.database_url {safe_url!r}: give a SQLite file (sqlite:///var/deci.sqlite); "
                "an in-memory database cannot be shared by the worker and the API"
            )
    elif dialect == "postgresql":
        if parsed.get_driver_name() != "psycopg":
            raise ConfigError(
                f"store.database_url {safe_url!r}: use the psycopg 3 driver, postgresql+psycopg://..."
            )
    else:
        raise ConfigError(
            f"store.database_url {safe_url!r}: only sqlite:/// and postgresql+psycopg:// are supported"
        )
    return parsed


def engine_for(url: str, *, busy_timeout_s: float = BUSY_TIMEOUT_MS / 1000) -> Engine:
    """The process's engine on ``url`` (made on first use), with one more user counted.

    Parameters
    ----------
    url : str
        SQLAlchemy URL (see :func:`check_url`).
    busy_timeout_s : float
        How long a statement waits for another connection's lock (SQLite
        ``busy_timeout``, PostgreSQL ``lock_timeout``); part of the key, so
        callers with the same settings share one engine.

    Returns
    -------
    Engine
        Give it back with :func:`release` (never ``dispose()`` it: others may use it).

    Raises
    ------
    ConfigError
        The URL is not one the store supports.
    """
    check_url(url)
    busy_ms = max(0, int(round(busy_timeout_s * 1000)))
    key = (url, busy_ms)
    with _lock:
        _this_process()
        shared = _engines.get(key)
        if shared is None:
            shared = _engines[key] = _Shared(_make_engine(url, busy_ms), 0)
        shared.users += 1
        return shared.engine


def release(engine: Engine) -> None:
    """One user of ``engine`` fewer; the last one disposes its pool (a later :func:`engine_for` makes a new one)."""
    with _lock:
        _this_process()
        for key, shared in _engines.items():
            if shared.engine is engine:
                shared.users -= 1
                if shared.users <= 0:
                    del _engines[key]
                    engine.dispose()
                return
    engine.dispose()  # not one of ours: its owner gave it up


def shared_engines() -> dict[str, list[int]]:
    """``{redacted url: [users of each open engine]}``: the pools this process holds, by database."""
    with _lock:
        _this_process()
        out: dict[str, list[int]] = {}
        for (url, _), shared in _engines.items():
            out.setdefault(redact_url(url), []).append(shared.users)
        return out


def _make_engine(url: str, busy_ms: int) -> Engine:
    if make_url(url).get_backend_name() == "sqlite":
        engine = create_engine(
            url,
            connect_args={"timeout": busy_ms / 1000, "check_same_thread": False},
            pool_size=SQLITE_POOL_SIZE,
            max_overflow=0,
        )
        _sqlite_events(engine, busy_ms)
        return engine
    return create_engine(
        url,
        connect_args={"options": f"-c TimeZone=UTC -c lock_timeout={max(1, busy_ms)}"},
        pool_size=PG_POOL_SIZE,
        max_overflow=PG_MAX_OVERFLOW,
        pool_pre_ping=True,
    )


def _sqlite_events(engine: Engine, busy_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # the driver stays out; transactions begin below
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout = {int(busy_ms)}")  # PRAGMA takes no bound parameter
        mode = cur.execute("PRAGMA journal_mode").fetchone()[0]
        if mode != "wal":
            cur.execute("PRAGMA journal_mode = WAL")
        cur.execute("PRAGMA synchronous = NORMAL")
        cur.execute("PRAGMA foreign_keys = ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        options = conn.get_execution_options()
        read_only = bool(options.get(READ_ONLY, False))
        info = conn.connection.info  # kept with the pooled DB-API connection
        if info.get("query_only", False) != read_only:
            conn.exec_driver_sql(f"PRAGMA query_only = {int(read_only)}")
            info["query_only"] = read_only
        conn.exec_driver_sql(_SQLITE_BEGIN[options.get("sqlite_begin", "DEFERRED")])
