"""The read side of the SQL store: every query the API, the reports and the metrics run.

A :class:`Reader` reads through the process's one engine on the database
(:func:`service.store.engines.engine_for`, shared with the writer
:class:`service.store.sql.SqlStore`); on SQLite its connections are
``query_only``. Each query is a named method that returns plain rows (tuples,
dicts, frames or the small records of :mod:`service.aggregates`), never a
connection: callers keep their own concerns (HTTP, caching, rendering).

Times are bound as aware UTC datetimes and come back as UTC (SQLite returns
them naive from aggregate functions, :func:`service.api.params.utc` makes
them aware).

Per-ship rows: SQL holds each area's recent ones (``store.sql_ships_days``),
the Parquet dataset all of them. Given the dataset's folder (``parquet_root``;
:meth:`Reader.from_settings` gives it), :meth:`Reader.minute_ships` and
:meth:`Reader.ship_counts` read what is older than SQL's oldest ship minute
from Parquet, so they answer the same whatever the window; without it they
read SQL only.

Adding a query: a method that opens ``with self.connect() as conn``, runs
SQLAlchemy Core on :mod:`service.store.schema` and returns plain values.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Iterator, Sequence
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import Connection, Engine, distinct, func, inspect, select, text

from ingest.errors import ConfigError
from service import aggregates
from service.store.engines import BUSY_TIMEOUT_MS, READ_ONLY, engine_for, release
from service.store.faults import guard
from service.store.parquet import ParquetStore
from service.store.schema import (
    EDITS_KEY,
    TIMEZONES_KEY,
    WRITES_KEY,
    alert_events,
    alerts,
    ingest_stats,
    meta,
    minutes,
    ships,
    utc_timestamp,
    webhook_outbox,
)

__all__ = ["ALERT_COLUMNS", "SERIES_COLUMNS", "SHIP_DETAIL_COLUMNS", "Reader", "Span"]

SERIES_COLUMNS = ("minute", "deci", "ln_deci", "n_ships", "n_moving", "n_no_length", "n_no_interval")
"""The per-minute series one area serves (``/minutes``, the live feed, the reports): a row of ``minutes``
without its area and local-time columns (``n_no_length``, ``n_no_interval``: the data-quality counts)."""

SHIP_DETAIL_COLUMNS = (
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
"""The per-ship detail of one minute: a row of ``ships`` without its key (area, minute)."""

ALERT_COLUMNS = (
    "id",
    "area",
    "rule",
    "state",
    "opened_minute",
    "closed_minute",
    "peak_minute",
    "peak_ln_deci",
    "peak_percentile",
    "top",
    "updated_at",
)
"""A row of ``alerts`` (``top`` is JSON text; :meth:`Reader.alerts_page` and :meth:`Reader.alert` decode it)."""

Span = tuple[datetime | None, datetime | None]
"""First and last stored minute of an area (``(None, None)`` when it has none)."""


class Reader:
    """Named read queries on the store's SQL database (see the module docstring).

    Parameters
    ----------
    engine : sqlalchemy.Engine
        The engine to read through. :meth:`open` takes the process's shared
        engine of a URL (and gives it back on :meth:`close`); an engine given
        here stays its caller's.
    parquet_root : path-like, optional
        The store's Parquet dataset (``<data_dir>/parquet``), where per-ship rows older than
        SQL's window are read; without it, per-ship reads see SQL only.
    """

    def __init__(
        self, engine: Engine, *, parquet_root: str | os.PathLike[str] | None = None, _shared: bool = False
    ) -> None:
        self.engine = engine
        self.parquet_root = None if parquet_root is None else Path(parquet_root)
        self._parquet: ParquetStore | None = None
        self.dialect = engine.dialect.name
        self._shared = _shared
        self._closed = False
        self._version_lock = threading.Lock()
        self._version_conn: Any = None

    @classmethod
    def open(
        cls, url: str, *, busy_timeout_s: float = BUSY_TIMEOUT_MS / 1000,
        parquet_root: str | os.PathLike[str] | None = None,
    ) -> Reader:
        """A reader on the process's engine of ``url`` (the one the writer of the same URL uses).

        Raises
        ------
        ConfigError
            The URL is not one the store supports.
        """
        return cls(engine_for(url, busy_timeout_s=busy_timeout_s), parquet_root=parquet_root, _shared=True)

    @classmethod
    def from_settings(cls, settings: Any) -> Reader:
        """:meth:`open` on ``store.database_url`` of a :class:`service.settings.Settings`, with its
        Parquet dataset (``<store.data_dir>/parquet``) for the older per-ship rows."""
        return cls.open(settings.store.database_url, busy_timeout_s=settings.store.busy_timeout_s,
                        parquet_root=Path(settings.data_dir) / "parquet")

    def connect(self) -> Connection:
        """A read-only connection (``query_only`` on SQLite); close it, or use it in a ``with`` block."""
        return self.engine.connect().execution_options(**{READ_ONLY: True})

    def close(self) -> None:
        """Close the :meth:`data_version` connection and give a shared engine back (once)."""
        self.close_data_version()
        if self._shared and not self._closed:
            release(self.engine)
        self._closed = True

    def __enter__(self) -> Reader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the store itself

    def ping(self) -> None:
        """Run ``SELECT 1``: raises the driver's error when the database does not answer."""
        with self.connect() as conn:
            conn.execute(text("SELECT 1"))

    def has_store(self) -> bool:
        """Whether the database holds the store's tables (``minutes``)."""
        with self.connect() as conn:
            return bool(inspect(conn).has_table(minutes.name))

    def meta(self, key: str) -> str | None:
        """A value of ``deci_meta`` (None when the key is absent)."""
        with self.connect() as conn:
            value: str | None = conn.execute(select(meta.c.value).where(meta.c.key == key)).scalar_one_or_none()
        return value

    def area_timezones(self) -> dict[str, str]:
        """``{area: time zone}`` the stored minutes were binned in (empty for a new store)."""
        recorded: dict[str, str] = json.loads(self.meta(TIMEZONES_KEY) or "{}")
        return recorded

    def write_count(self) -> str | None:
        """The store's write counter (``deci_meta.writes``): it moves on every committed write."""
        return self.meta(WRITES_KEY)

    def edit_count(self) -> str | None:
        """The store's count of writes that stored a minute at or before its area's newest one
        (``deci_meta.edits``; None before the first): while it stays, minutes are only added at the end."""
        return self.meta(EDITS_KEY)

    def settled_marks(self, area: str) -> tuple[str | None, datetime | None]:
        """``(edit_count(), newest stored minute of area)``, read in that order: a range of ``area``
        ending at or before that minute keeps its rows until the edit count moves."""
        edits = self.edit_count()
        return edits, self.newest_minutes([area])[area]

    def data_version(self) -> int:
        """SQLite's ``PRAGMA data_version`` of one long-lived connection: it changes whenever another
        connection commits (SQLite only)."""
        with self._version_lock:
            if self._version_conn is None:
                self._version_conn = self.engine.raw_connection()
            cur = self._version_conn.cursor()
            try:
                cur.execute("PRAGMA data_version")
                return int(cur.fetchone()[0])
            finally:
                cur.close()

    def close_data_version(self) -> None:
        """Give the :meth:`data_version` connection back to the pool (a later call opens another)."""
        with self._version_lock:
            if self._version_conn is not None:
                self._version_conn.close()
                self._version_conn = None

    # ------------------------------------------------------------------ minutes

    def stored_span(self, areas: Sequence[str]) -> dict[str, Span]:
        """First and last stored minute of each area (two primary-key look-ups each)."""
        c = minutes.c
        out: dict[str, Span] = {}
        with self.connect() as conn:
            for area in areas:
                lo = conn.execute(select(func.min(c.minute)).where(c.area == area)).scalar()
                hi = conn.execute(select(func.max(c.minute)).where(c.area == area)).scalar()
                out[area] = (lo, hi)
        return out

    def newest_minutes(self, areas: Sequence[str]) -> dict[str, datetime | None]:
        """The newest stored minute of each area (a primary-key look-up each; None when it has none)."""
        c = minutes.c
        with self.connect() as conn:
            return {
                area: conn.execute(select(func.max(c.minute)).where(c.area == area)).scalar()
                for area in areas
            }

    def newest_minute_of_every_area(self) -> list[tuple[str, datetime]]:
        """``(area, newest minute)`` of every area with a stored minute (a scan of the whole table)."""
        c = minutes.c
        with self.connect() as conn:
            return [(r[0], r[1]) for r in conn.execute(select(c.area, func.max(c.minute)).group_by(c.area))]

    def latest_minute(self, area: str) -> dict[str, Any] | None:
        """The newest stored minute of ``area`` (:data:`SERIES_COLUMNS` and ``coord_mode``), or None."""
        c = minutes.c
        stmt = (
            select(*(c[k] for k in SERIES_COLUMNS), c.coord_mode)
            .where(c.area == area)
            .order_by(c.minute.desc())
            .limit(1)
        )
        with self.connect() as conn:
            row = conn.execute(stmt).mappings().first()
        return dict(row) if row else None

    def minute(self, area: str, minute: datetime) -> dict[str, Any] | None:
        """One stored minute (:data:`SERIES_COLUMNS` and ``coord_mode``), or None."""
        c = minutes.c
        stmt = select(*(c[k] for k in SERIES_COLUMNS), c.coord_mode).where(c.area == area, c.minute == minute)
        with self.connect() as conn:
            row = conn.execute(stmt).mappings().first()
        return dict(row) if row else None

    def minutes_page(
        self,
        area: str,
        *,
        start: datetime | None,
        end: datetime | None,
        after: datetime | None,
        limit: int,
    ) -> list[tuple[Any, ...]]:
        """Up to ``limit`` minutes in ``[start, end)`` strictly after ``after``, in time order.

        Rows are tuples in :data:`SERIES_COLUMNS` order (keyset pagination on the
        ``(area, minute)`` primary key).
        """
        c = minutes.c
        stmt = select(*(c[k] for k in SERIES_COLUMNS)).where(c.area == area)
        if start is not None:
            stmt = stmt.where(c.minute >= start)
        if end is not None:
            stmt = stmt.where(c.minute < end)
        if after is not None:
            stmt = stmt.where(c.minute > after)
        stmt = stmt.order_by(c.minute).limit(limit)
        with self.connect() as conn:
            return [tuple(r) for r in conn.execute(stmt)]

    def iter_minutes(
        self,
        area: str,
        *,
        start: datetime | None,
        end: datetime | None,
        after: datetime | None,
        chunk: int,
        limit: int | None = None,
    ) -> Iterator[tuple[Any, ...]]:
        """Every minute of the range (as :meth:`minutes_page`), fetched ``chunk`` rows at a time."""
        sent = 0
        while limit is None or sent < limit:
            want = chunk if limit is None else min(chunk, limit - sent)
            rows = self.minutes_page(area, start=start, end=end, after=after, limit=want)
            yield from rows
            sent += len(rows)
            if len(rows) < want:
                return
            after = rows[-1][0]

    def minutes_after(self, area: str, after: datetime | None, *, limit: int) -> list[dict[str, Any]]:
        """Up to ``limit`` minutes after ``after`` (all when None), in time order, as
        dicts of :data:`SERIES_COLUMNS` and ``coord_mode``."""
        c = minutes.c
        stmt = select(*(c[k] for k in SERIES_COLUMNS), c.coord_mode).where(c.area == area)
        if after is not None:
            stmt = stmt.where(c.minute > after)
        stmt = stmt.order_by(c.minute).limit(limit)
        with self.connect() as conn:
            return [dict(r) for r in conn.execute(stmt).mappings()]

    # ------------------------------------------------------------------ ships

    def _snapshot(self) -> Connection:
        """A read-only connection whose statements all see one snapshot of the database (PostgreSQL:
        ``REPEATABLE READ``; SQLite's WAL gives a transaction one snapshot anyway)."""
        conn = self.connect()
        if self.dialect == "postgresql":
            conn = conn.execution_options(isolation_level="REPEATABLE READ")
        return conn

    @staticmethod
    def _oldest_ship(conn: Connection, area: str) -> pd.Timestamp | None:
        """The oldest ship minute SQL holds of ``area`` (a primary-key look-up), None when none."""
        s = ships.c
        oldest = conn.execute(select(func.min(s.minute)).where(s.area == area)).scalar()
        return None if oldest is None else utc_timestamp(oldest)

    def _parquet_ships(
        self, area: str, start: datetime | None, end: datetime | None, columns: Sequence[str] | None = None
    ) -> pd.DataFrame | None:
        """Ship rows from the Parquet dataset (None without one)."""
        if self.parquet_root is None:
            return None
        if self._parquet is None:
            try:
                self._parquet = ParquetStore(self.parquet_root, create=False)
            except ConfigError:  # no dataset (yet): nothing older than SQL's rows
                return None
        with guard("reading older ships from Parquet", self.parquet_root):  # one StoreError shape, as the store's
            return self._parquet.read("ships", area, start, end, columns=columns)

    def minute_ships(self, area: str, minute: datetime) -> list[dict[str, Any]]:
        """The per-ship rows of one minute (:data:`SHIP_DETAIL_COLUMNS`), by MMSI.

        From SQL when the minute is inside its window of ships, else from the Parquet dataset
        (with the same values: unknown floats as None).
        """
        s = ships.c
        stmt = (
            select(*(s[k] for k in SHIP_DETAIL_COLUMNS))
            .where(s.area == area, s.minute == minute)
            .order_by(s.mmsi)
        )
        with self._snapshot() as conn, conn.begin():
            oldest = self._oldest_ship(conn, area) if self.parquet_root is not None else None
            if self.parquet_root is None or (oldest is not None and utc_timestamp(minute) >= oldest):
                return [dict(r) for r in conn.execute(stmt).mappings()]
        at = utc_timestamp(minute)
        frame = self._parquet_ships(area, at, at + timedelta(microseconds=1), columns=SHIP_DETAIL_COLUMNS)
        if frame is None or frame.empty:
            return []
        values = []
        for name in SHIP_DETAIL_COLUMNS:
            col = frame[name]
            if col.dtype == np.float64:  # SQL gives NULL (an unknown) as None
                col = col.astype(object).where(col.notna(), None)
            values.append(col.tolist())
        return [dict(zip(SHIP_DETAIL_COLUMNS, row, strict=True)) for row in zip(*values, strict=True)]

    def ship_counts(self, area: str, start: datetime, end: datetime) -> tuple[int, int]:
        """``(distinct MMSIs, ship rows)`` of ``area`` with ``start <= minute < end``: counted in SQL, and
        over the Parquet dataset for the part older than the oldest ship minute SQL holds."""
        s = ships.c
        lo, hi = utc_timestamp(start), utc_timestamp(end)
        with self._snapshot() as conn, conn.begin():
            oldest = self._oldest_ship(conn, area) if self.parquet_root is not None else None
            if self.parquet_root is None or (oldest is not None and lo >= oldest):
                stmt = select(func.count(distinct(s.mmsi)), func.count()).where(
                    s.area == area, s.minute >= start, s.minute < end
                )
                n_distinct, n_rows = conn.execute(stmt).one()
                return int(n_distinct), int(n_rows)
            recent = np.empty(0, dtype=np.int64)
            if oldest is not None and oldest < hi:
                stmt = select(s.mmsi, func.count()).where(
                    s.area == area, s.minute >= oldest.to_pydatetime(), s.minute < end
                ).group_by(s.mmsi)
                rows = conn.execute(stmt).all()
                recent = np.array([r[0] for r in rows], dtype=np.int64)
                n_recent = sum(int(r[1]) for r in rows)
            else:
                n_recent = 0
        older = self._parquet_ships(area, start, hi if oldest is None else min(hi, oldest), columns=("mmsi",))
        mmsi = recent if older is None else np.concatenate([recent, older["mmsi"].to_numpy(np.int64)])
        return int(np.unique(mmsi).size), n_recent + (0 if older is None else len(older))

    # ------------------------------------------------------------------ aggregates (service.aggregates)

    def monthly(
        self, area: str, *, start_month: str | None = None, end_month: str | None = None, scale: str = "log"
    ) -> list[aggregates.MonthStats]:
        """Table 10: :func:`service.aggregates.monthly` of ``area``."""
        with self.connect() as conn:
            return aggregates.monthly(conn, area, start_month=start_month, end_month=end_month, scale=scale)

    def hourly(
        self, area: str, *, start_month: str | None = None, end_month: str | None = None, scale: str = "log"
    ) -> list[aggregates.HourStats]:
        """Figure 20: :func:`service.aggregates.hourly` of ``area``."""
        with self.connect() as conn:
            return aggregates.hourly(conn, area, start_month=start_month, end_month=end_month, scale=scale)

    def daily(self, area: str, local_date: str) -> list[aggregates.HourFirst]:
        """Figure 22: :func:`service.aggregates.daily` of ``area`` on one local date."""
        with self.connect() as conn:
            return aggregates.daily(conn, area, local_date)

    def daily_of_dates(self, area: str, local_dates: Sequence[str]) -> dict[str, list[aggregates.HourFirst]]:
        """:meth:`daily` of several local dates, on one connection."""
        with self.connect() as conn:
            return {d: aggregates.daily(conn, area, d) for d in local_dates}

    # ------------------------------------------------------------------ ingest counters

    def ingest_totals(self, since: datetime, until: datetime | None = None) -> list[tuple[str, int, int, int]]:
        """``(source, messages, positions, rejected)`` summed over the minutes from ``since`` (to before
        ``until`` when given), by source."""
        s = ingest_stats.c
        where = [s.minute >= since] if until is None else [s.minute >= since, s.minute < until]
        stmt = (
            select(s.source, func.sum(s.messages), func.sum(s.positions), func.sum(s.rejected))
            .where(*where)
            .group_by(s.source)
        )
        with self.connect() as conn:
            return [(str(src), int(m or 0), int(p or 0), int(r or 0)) for src, m, p, r in conn.execute(stmt)]

    def rejects_since(self, since: datetime, until: datetime | None = None) -> list[str]:
        """The ``rejects_json`` texts of the minutes from ``since`` (to before ``until``) that rejected anything."""
        s = ingest_stats.c
        where = [s.minute >= since, s.rejected > 0] + ([] if until is None else [s.minute < until])
        with self.connect() as conn:
            return list(conn.execute(select(s.rejects_json).where(*where)).scalars())

    # ------------------------------------------------------------------ context of minutes (service.risk.context)

    def minute_values(self, area: str, start: datetime, end: datetime) -> tuple[list[datetime], list[float]]:
        """``(minutes, ln_deci)`` of ``area`` with ``start <= minute < end``, in time order (the history a
        :func:`service.risk.context.context_frame` call needs)."""
        c = minutes.c
        stmt = (
            select(c.minute, c.ln_deci)
            .where(c.area == area, c.minute >= start, c.minute < end)
            .order_by(c.minute)
        )
        with self.connect() as conn:
            rows = conn.execute(stmt).all()
        return [r[0] for r in rows], [float(r[1]) for r in rows]

    def hour_values(
        self, area: str, local_hour: int, local_months: Sequence[str], *, after: datetime | None = None,
    ) -> list[tuple[datetime, float]]:
        """``(minute, ln_deci)`` of every stored minute of ``area`` with the stored ``local_hour`` in
        ``local_months`` (YYYY-MM), read by the ``(area, local_month, local_hour)`` index; with
        ``after``, only the minutes after it (the newest ones, whatever their month). Not in order.

        The stored ``local_hour`` is the wall-clock hour in the area's time zone (the one
        :mod:`service.risk.context` uses); by the index, a 28-day baseline reads an hour of each day
        rather than every minute of the window (40,000 rows). For a caller that keeps the rows
        across new minutes and then reads only what was added (:class:`service.api.risk.HourHistory`).
        """
        c = minutes.c
        # no bound on minute with the months: SQLite would take the key's range for it (every minute of the window)
        stmt = select(c.minute, c.ln_deci).where(c.area == area, c.local_hour == local_hour)
        if after is None:
            stmt = stmt.where(c.local_month.in_(list(local_months)))
        else:
            stmt = stmt.where(c.minute > after)
        with self.connect() as conn:
            return [(r[0], float(r[1])) for r in conn.execute(stmt)]

    def trend_values(self, area: str, minute: datetime, *, trend_start: datetime) -> list[tuple[datetime, float]]:
        """``(minute, ln_deci)`` of the stored minutes of ``area`` in ``[trend_start, minute)``, by the key."""
        c = minutes.c
        stmt = select(c.minute, c.ln_deci).where(c.area == area, c.minute >= trend_start, c.minute < minute)
        with self.connect() as conn:
            return [(r[0], float(r[1])) for r in conn.execute(stmt)]

    # ------------------------------------------------------------------ alerts

    @staticmethod
    def _alert_row(row: Any) -> dict[str, Any]:
        out = dict(row)
        try:
            out["top"] = json.loads(out["top"] or "[]")
        except ValueError:
            out["top"] = []
        return out

    def alerts_page(
        self,
        *,
        area: str | None = None,
        state: str | None = None,
        since: datetime | None = None,
        until: datetime | None = None,
        before: tuple[datetime, str] | None = None,
        limit: int,
    ) -> list[dict[str, Any]]:
        """Up to ``limit`` alerts, newest first (by ``opened_minute``, then ``id``), as dicts of
        :data:`ALERT_COLUMNS` with ``top`` decoded.

        ``since``/``until``: alerts that overlap ``[since, until)`` (opened before ``until``, and
        still open or closed at or after ``since``). ``before``: the ``(opened_minute, id)`` of the
        last alert of the previous page (keyset pagination).
        """
        c = alerts.c
        stmt = select(*(c[k] for k in ALERT_COLUMNS))
        if area is not None:
            stmt = stmt.where(c.area == area)
        if state is not None:
            stmt = stmt.where(c.state == state)
        if until is not None:
            stmt = stmt.where(c.opened_minute < until)
        if since is not None:
            stmt = stmt.where(c.closed_minute.is_(None) | (c.closed_minute >= since))
        if before is not None:
            at, ident = before
            stmt = stmt.where((c.opened_minute < at) | ((c.opened_minute == at) & (c.id < ident)))
        stmt = stmt.order_by(c.opened_minute.desc(), c.id.desc()).limit(limit)
        with self.connect() as conn:
            return [self._alert_row(r) for r in conn.execute(stmt).mappings()]

    def alerts_overlapping(self, area: str, start: datetime, end: datetime) -> list[dict[str, Any]]:
        """Every alert of ``area`` that overlaps ``[start, end)`` (opened before ``end``, and still open or
        closed at or after ``start``), oldest first (by ``opened_minute``, then ``id``), as dicts of
        :data:`ALERT_COLUMNS` with ``top`` decoded: the episodes of a report's period."""
        c = alerts.c
        stmt = (
            select(*(c[k] for k in ALERT_COLUMNS))
            .where(c.area == area, c.opened_minute < end, c.closed_minute.is_(None) | (c.closed_minute >= start))
            .order_by(c.opened_minute, c.id)
        )
        with self.connect() as conn:
            return [self._alert_row(r) for r in conn.execute(stmt).mappings()]

    def alert(self, alert_id: str) -> dict[str, Any] | None:
        """One alert (as :meth:`alerts_page` gives them), or None."""
        c = alerts.c
        with self.connect() as conn:
            row = conn.execute(select(*(c[k] for k in ALERT_COLUMNS)).where(c.id == alert_id)).mappings().first()
        return self._alert_row(row) if row else None

    def open_alert_counts(self) -> dict[tuple[str, str], int]:
        """``{(area, rule): open alerts}`` (only pairs with at least one open alert)."""
        c = alerts.c
        stmt = select(c.area, c.rule, func.count()).where(c.state == "open").group_by(c.area, c.rule)
        with self.connect() as conn:
            return {(str(a), str(r)): int(n) for a, r, n in conn.execute(stmt)}

    def alert_seq(self, area: str, *, upto: datetime | None = None) -> int:
        """The highest ``alert_events.seq`` of ``area`` (0 when none); with ``upto``, of the events
        whose minute is at or before it (where a feed resuming after that minute starts)."""
        c = alert_events.c
        stmt = select(func.max(c.seq)).where(c.area == area)
        if upto is not None:
            stmt = stmt.where(c.minute <= upto)
        with self.connect() as conn:
            value = conn.execute(stmt).scalar()
        return int(value or 0)

    def alert_seqs(self, areas: Sequence[str]) -> dict[str, int]:
        """:meth:`alert_seq` of several areas on one connection (an index look-up each)."""
        c = alert_events.c
        with self.connect() as conn:
            return {
                area: int(conn.execute(select(func.max(c.seq)).where(c.area == area)).scalar() or 0)
                for area in areas
            }

    def alert_events_after(self, area: str, seq: int, *, limit: int) -> list[dict[str, Any]]:
        """Up to ``limit`` alert events of ``area`` with ``seq`` above ``seq``, in ``seq`` order:
        dicts of ``seq``, ``event_id``, ``alert_id``, ``type``, ``minute`` and ``data`` (decoded JSON)."""
        c = alert_events.c
        stmt = (
            select(c.seq, c.event_id, c.alert_id, c.type, c.minute, c.data)
            .where(c.area == area, c.seq > seq)
            .order_by(c.seq)
            .limit(limit)
        )
        with self.connect() as conn:
            rows = [dict(r) for r in conn.execute(stmt).mappings()]
        for r in rows:
            try:
                r["data"] = json.loads(r["data"])
            except ValueError:
                r["data"] = {"unreadable": True}
        return rows

    # ------------------------------------------------------------------ webhook outbox

    def webhook_counts(self) -> dict[str, int]:
        """``{state: rows}`` of ``webhook_outbox`` (pending, delivered, failed; absent states are 0)."""
        c = webhook_outbox.c
        out = {"pending": 0, "delivered": 0, "failed": 0}
        with self.connect() as conn:
            for state, n in conn.execute(select(c.state, func.count()).group_by(c.state)):
                out[str(state)] = int(n)
        return out

    def webhook_last_error(self) -> dict[str, Any] | None:
        """The newest outbox row with an error: ``{url, state, attempts, error, created_at}``, or None."""
        c = webhook_outbox.c
        stmt = (
            select(c.url, c.state, c.attempts, c.last_error, c.created_at)
            .where(c.last_error.is_not(None))
            .order_by(c.seq.desc())
            .limit(1)
        )
        with self.connect() as conn:
            row = conn.execute(stmt).first()
        if row is None:
            return None
        return {"url": row[0], "state": row[1], "attempts": int(row[2]), "error": row[3], "created_at": row[4]}
