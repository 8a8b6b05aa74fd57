"""The SQL half of the store: SQLAlchemy 2, SQLite by default, PostgreSQL by URL.

The engine is the process's one engine on the database
(:func:`service.store.engines.engine_for`, shared with the read side
:class:`service.store.read.Reader`): SQLite in WAL mode with a busy timeout,
PostgreSQL through psycopg 3 with its session time zone set to UTC. Every
write takes the write lock up front (``BEGIN IMMEDIATE``), so a writer never
has to upgrade a read snapshot (which the busy timeout cannot help with).

Bulk writes are upserts: the dialect's ``INSERT ... ON CONFLICT (key) DO
UPDATE`` compiled once per table and run through the driver's
``executemany`` in batches (on PostgreSQL a large frame is ``COPY``-ed into a
temporary table instead and upserted from it by one ``INSERT ... SELECT``),
all tables of one :meth:`SqlStore.write` in one transaction (a reader sees all
of a write or none of it), with the hour summary ``hour_stats`` that a write of
minutes keeps (:mod:`service.store.summary`). The values are converted column by column (times
formatted once per distinct minute, then ``tolist`` per column), never by
SQLAlchemy's per-row type processing nor a Python loop over rows.

Per-ship rows in SQL are a recent window (``ships_days``, the setting
``store.sql_ships_days``): a write keeps in ``ships`` only the rows of each
area whose minute is less than ``ships_days`` days before that area's newest
ship minute (the newest of the rows written, the rows already stored and the
end a running backfill announced with :meth:`SqlStore.expect_until`), and
deletes the older ones in the same transaction. The Parquet dataset keeps
every row; :class:`service.store.Store` and :class:`service.store.read.Reader`
read the older ones from there, so the answers do not depend on the window.

Versioned schema: ``deci_meta`` holds ``schema_version``. A fresh database is
created; a database of another version (or with our tables but no version)
is refused with a :class:`~ingest.errors.ConfigError` that says what to do.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import re
import sqlite3
from collections.abc import Iterable, Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv
from sqlalchemy import (
    BigInteger,
    Column,
    Integer,
    SmallInteger,
    Table,
    Text,
    bindparam,
    cast,
    delete,
    func,
    inspect,
    select,
)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Connection
from sqlalchemy.exc import DBAPIError

from ingest.errors import ConfigError, InputError
from service.settings import redact_url
from service.store import schema, summary
from service.store.engines import BUSY_TIMEOUT_MS, check_url, engine_for, release
from service.store.schema import (
    EDITS_KEY,
    KEYS,
    SCHEMA_VERSION,
    SQLITE_TIME_FORMAT,
    WRITES_KEY,
    utc_timestamp,
)

if TYPE_CHECKING:
    from service.store.alerts import AlertStore, SqlOutbox

__all__ = ["BATCH_ROWS", "BUSY_TIMEOUT_MS", "WRITES_KEY", "SqlStore", "run_key"]

BATCH_ROWS = 50_000
"""Rows per ``executemany`` call."""

SQLITE_ROWS_PER_INSERT = 200
"""Rows per multi-row ``INSERT ... VALUES (...), (...)`` on SQLite (fewer when the build's
bound-parameter limit is lower): one statement step per 200 rows instead of one per row. For a
backlog's ship rows (16 columns) it took a third less time than ``executemany`` of one row each,
and the row tuples are not built (the values are cut from one array per batch)."""

COPY_MIN_ROWS = 2_000
"""On PostgreSQL, frames of at least this many rows are written by ``COPY`` (smaller ones, such as
one live minute, by ``executemany``: a temporary table costs more than it saves for them)."""

_DAY_NS = 86_400 * 10**9

_TABLES: dict[str, Table] = {
    "minutes": schema.minutes,
    "ships": schema.ships,
    "ingest_stats": schema.ingest_stats,
}
_DTYPES: dict[str, dict[str, str]] = {
    "minutes": schema.MINUTE_COLUMNS,
    "ships": schema.SHIP_COLUMNS,
    "ingest_stats": schema.STATS_COLUMNS,
}
_PG_ADVISORY_KEY = 0x0DEC1  # serialises schema creation between processes on PostgreSQL


class SqlStore:
    """The SQL tables of :mod:`service.store.schema` behind one engine.

    Parameters
    ----------
    url : str
        SQLAlchemy URL: ``sqlite:///path.sqlite`` (the folder is created) or
        ``postgresql+psycopg://user:pass@host:port/db``.
    create : bool
        Create the tables in a database that has none.
    busy_timeout_s : float
        How long a write waits for another connection's lock before it fails with
        "database is locked" (SQLite ``busy_timeout``; PostgreSQL ``lock_timeout``).
    ships_days : float, optional
        Days of per-ship rows kept in ``ships`` back from each area's newest one (see the
        module docstring); 0 keeps none, ``None`` (or ``inf``) keeps every row.

    Raises
    ------
    ConfigError
        When the URL is not SQLite or PostgreSQL, or the database holds
        another schema version.
    """

    def __init__(
        self, url: str, *, create: bool = True, busy_timeout_s: float = BUSY_TIMEOUT_MS / 1000,
        ships_days: float | None = None,
    ) -> None:
        parsed = check_url(url)
        if ships_days is not None and not ships_days >= 0:
            raise ConfigError(f"store.sql_ships_days: {ships_days} is not a number of days >= 0")
        self.ships_days = None if ships_days is None or np.isinf(ships_days) else float(ships_days)
        self._ships_until_ns: int | None = None
        self.url = url
        self.safe_url = redact_url(url)  # messages never carry the password
        self.dialect = parsed.get_backend_name()
        if self.dialect == "sqlite":
            Path(parsed.database or "").parent.mkdir(parents=True, exist_ok=True)
            self._insert = sqlite.insert
        else:
            self._insert = postgresql.insert  # type: ignore[assignment]
        self.engine = engine_for(url, busy_timeout_s=busy_timeout_s)
        self._released = False
        self._alerts: AlertStore | None = None
        self._upserts = {name: self._compile_upsert(table) for name, table in _TABLES.items()}
        # ``deci_meta.writes`` counts committed writes: readers (the API's cache) watch one row
        # instead of scanning tables, and an upsert that rewrites existing rows still moves it.
        self._bump_writes = self._bump(WRITES_KEY)
        self._bump_edits = self._bump(EDITS_KEY)  # a write that did not only add minutes at the end
        try:
            self._check_schema(create)
        except BaseException:
            self.close()
            raise

    def _bump(self, key: str) -> Any:
        """The statement adding 1 to the ``deci_meta`` counter ``key`` (created at 1)."""
        ins = self._insert(schema.meta).values(key=key, value="1")
        return ins.on_conflict_do_update(
            index_elements=["key"],
            set_={"value": cast(cast(schema.meta.c.value, BigInteger) + 1, Text)},
        )

    # ------------------------------------------------------------------ schema

    def _writer(self) -> Connection:
        """A connection whose transactions take the write lock at once (SQLite)."""
        return self.engine.connect().execution_options(sqlite_begin="IMMEDIATE")

    def _check_schema(self, create: bool) -> None:
        safe_url = self.safe_url
        with self._writer() as conn, conn.begin():
            if self.dialect == "postgresql":
                conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({_PG_ADVISORY_KEY})")
            names = set(inspect(conn).get_table_names())
            ours = {t.name for t in schema.metadata.sorted_tables}
            if schema.meta.name in names:
                row = conn.execute(
                    select(schema.meta.c.value).where(schema.meta.c.key == "schema_version")
                ).first()
                found = None if row is None else row[0]
                if found is not None and found.isdigit() and int(found) in schema.MIGRATIONS:
                    self._migrate(conn, int(found))
                    found = str(SCHEMA_VERSION)
                if found != str(SCHEMA_VERSION):
                    raise ConfigError(
                        f"database {safe_url} holds DECI store schema version {found}, this program needs "
                        f"version {SCHEMA_VERSION}: point store.database_url at a new empty database "
                        f"(it is created on start), or migrate this one to version {SCHEMA_VERSION}",
                        details={"found": found, "expected": SCHEMA_VERSION},
                    )
                return
            if names & ours:
                raise ConfigError(
                    f"database {safe_url} has tables {', '.join(sorted(names & ours))} but no deci_meta "
                    f"schema version: it is not a DECI store of version {SCHEMA_VERSION}; point "
                    "store.database_url at a new empty database, or migrate this one"
                )
            if not create:
                raise ConfigError(
                    f"database {safe_url} has no DECI store: open it with create=True to make one"
                )
            schema.metadata.create_all(conn)
            conn.execute(
                schema.meta.insert().values(key="schema_version", value=str(SCHEMA_VERSION))
            )

    def _migrate(self, conn: Connection, found: int) -> None:
        """Upgrade a store of version ``found`` in place (same transaction), one step of
        ``schema.MIGRATIONS`` per version up to the current one: create the tables added since, add the
        new columns to the old tables (``ALTER TABLE ... ADD COLUMN``, with their default for the rows
        already there; a column already there is left as it is), and fill the derived tables from the
        stored rows (``hour_stats`` from ``minutes``)."""
        for version in range(found, SCHEMA_VERSION):
            step = schema.MIGRATIONS[version]
            tables = [t for t in schema.metadata.sorted_tables if t.name in step.tables]
            schema.metadata.create_all(conn, tables=tables)
            insp = inspect(conn)
            for table, column, statement in step.columns:
                if column in {c["name"] for c in insp.get_columns(table)}:
                    continue
                conn.exec_driver_sql(statement)
            if "hour_stats" in step.rebuilds:
                summary.rebuild(conn)
        conn.execute(
            schema.meta.update()
            .where(schema.meta.c.key == "schema_version")
            .values(value=str(SCHEMA_VERSION))
        )

    def get_meta(self, key: str) -> str | None:
        """A value of ``deci_meta`` (None when the key is absent)."""
        with self.engine.connect() as conn:
            return conn.execute(select(schema.meta.c.value).where(schema.meta.c.key == key)).scalar_one_or_none()

    def set_meta(self, key: str, value: str) -> None:
        """Set a value of ``deci_meta``."""
        stmt = self._insert(schema.meta).values(key=key, value=value)
        stmt = stmt.on_conflict_do_update(index_elements=["key"], set_={"value": stmt.excluded.value})
        with self._writer() as conn, conn.begin():
            conn.execute(stmt)

    def schema_version(self) -> int:
        """The version recorded in ``deci_meta``."""
        with self.engine.connect() as conn:
            value = conn.execute(
                select(schema.meta.c.value).where(schema.meta.c.key == "schema_version")
            ).scalar_one()
        return int(value)

    # ------------------------------------------------------------------ writes

    def _compile_upsert(self, table: Table) -> tuple[str, list[str]]:
        stmt = self._insert(table)
        key = [c.name for c in table.primary_key.columns]
        stmt = stmt.on_conflict_do_update(
            index_elements=key,
            set_={c.name: stmt.excluded[c.name] for c in table.columns if not c.primary_key},
        )
        if self.dialect == "postgresql":
            compiled = stmt.compile(dialect=postgresql.psycopg.dialect(paramstyle="format"))  # type: ignore[no-untyped-call]
        else:
            compiled = stmt.compile(dialect=self.engine.dialect)
        return str(compiled), list(compiled.positiontup or [])

    def write(self, frames: dict[str, pd.DataFrame], *, checked: bool = False) -> None:
        """Upsert frames (``{"minutes": df, "ships": df, "ingest_stats": df}``) in one transaction.

        Each frame has the stored columns of its table (``schema.MINUTE_COLUMNS``
        etc.); a later row with the same key replaces an earlier one. ``checked``: the
        frames already passed :meth:`validate` (which is then not run again).

        Raises
        ------
        InputError
            When a column that must not be null holds NaN or null.
        """
        work = [
            (name, frame) for name, frame in frames.items() if frame is not None and not frame.empty
        ]
        if not work:
            return
        if not checked:
            self.validate(dict(work))
        minute_rows = dict(work).get("minutes")
        with self._writer() as conn, conn.begin():
            # the hour summary (service.store.summary): which written minutes are stored already, before
            # their upsert; the hours added or recomputed after it, in the same transaction
            hours = summary.plan(conn, minute_rows) if minute_rows is not None else None
            edits = minute_rows is not None and self._edits_history(conn, minute_rows)
            for name, frame in work:
                if name == "ships" and self.ships_days is not None:
                    frame = self._ships_window(conn, frame)
                    if frame.empty:
                        continue
                if self.dialect == "postgresql" and len(frame) >= COPY_MIN_ROWS:
                    self._copy_upsert(conn, _TABLES[name], frame)
                    continue
                sql, columns = self._upserts[name]
                dbapi = conn.connection.dbapi_connection
                assert dbapi is not None  # a checked-out connection has its DB-API connection
                cursor = dbapi.cursor()  # the driver's prepared statements, no per-row SQLAlchemy step
                driver_error = conn.dialect.loaded_dbapi.Error
                try:
                    if self.dialect == "sqlite":
                        limit = dbapi.getlimit(sqlite3.SQLITE_LIMIT_VARIABLE_NUMBER)
                        per = max(1, min(SQLITE_ROWS_PER_INSERT, limit // len(columns)))
                        for values in self._value_batches(_TABLES[name], frame, columns, per):
                            cursor.execute(_multirow(sql, len(values) // len(columns)), values)
                    else:
                        for rows in self._row_batches(_TABLES[name], frame, columns):
                            cursor.executemany(sql, rows)
                except driver_error as exc:  # as SQLAlchemy raises it, so the store's guard names the fault
                    raise DBAPIError.instance(sql, None, exc, driver_error, hide_parameters=True,
                                              dialect=conn.dialect) from exc
                finally:
                    cursor.close()
            if hours is not None:
                summary.apply(conn, hours)
            if edits:
                conn.execute(self._bump_edits)
            conn.execute(self._bump_writes)

    @staticmethod
    def _edits_history(conn: Connection, minute_rows: pd.DataFrame) -> bool:
        """Whether the write stores a minute at or before its area's newest stored minute (read before
        the upsert, in its transaction: one primary-key look-up per area), i.e. whether it can change
        a range that ended there (see ``schema.EDITS_KEY``)."""
        c = schema.minutes.c
        first = minute_rows.groupby("area", sort=False)["minute"].min()
        for area, minute in first.items():
            newest = conn.execute(select(func.max(c.minute)).where(c.area == area)).scalar()
            if newest is not None and utc_timestamp(minute) <= utc_timestamp(newest):
                return True
        return False

    def expect_until(self, minute: datetime | pd.Timestamp | None) -> None:
        """Announce the newest minute the writes to come will reach (a backfill's last minute), or
        ``None`` to forget it: ship rows older than ``ships_days`` before it then go to Parquet only,
        instead of being inserted now and deleted by a later write of the same run."""
        self._ships_until_ns = None if minute is None else int(utc_timestamp(minute).value)

    def _ships_window(self, conn: Connection, frame: pd.DataFrame) -> pd.DataFrame:
        """The rows of ``frame`` inside each area's window; older rows of those areas deleted from SQL.

        Runs in the write's transaction. An area's window ends at its newest ship minute: the
        newest of ``frame``'s, the stored ones' and :meth:`expect_until`'s; it holds the minutes
        less than ``ships_days`` days before that end (none when ``ships_days`` is 0).
        """
        assert self.ships_days is not None
        t = schema.ships.c
        minute_ns = pd.DatetimeIndex(frame["minute"]).asi8
        codes, areas = pd.factorize(frame["area"])
        keep = np.zeros(len(frame), dtype=bool)
        days_ns = int(round(self.ships_days * _DAY_NS / 1000)) * 1000  # whole microseconds, as SQL stores times
        for code, area in enumerate(areas):
            rows = codes == code
            newest = int(minute_ns[rows].max())
            stored = conn.execute(select(func.max(t.minute)).where(t.area == area)).scalar()
            if stored is not None:
                newest = max(newest, int(utc_timestamp(stored).value))
            if self._ships_until_ns is not None:
                newest = max(newest, self._ships_until_ns)
            cutoff_ns = newest - days_ns  # kept: minute > cutoff (nothing when ships_days is 0)
            keep[rows] = minute_ns[rows] > cutoff_ns
            if stored is not None:
                cutoff = pd.Timestamp(cutoff_ns, tz="UTC").to_pydatetime()
                conn.execute(delete(schema.ships).where(t.area == area, t.minute <= cutoff))
        return frame if keep.all() else frame[keep]

    def _copy_upsert(self, conn: Connection, table: Table, frame: pd.DataFrame) -> None:
        """PostgreSQL: ``COPY`` the rows into a temporary table, then one ``INSERT ... SELECT ... ON
        CONFLICT DO UPDATE`` from it (the last of several rows with one key wins, as with executemany)."""
        names = [c.name for c in table.columns]
        key = [c.name for c in table.primary_key.columns]
        from psycopg import sql as psql  # only on PostgreSQL

        stage = psql.Identifier(f"deci_stage_{table.name}")
        target = psql.Identifier(table.name)
        cols = psql.SQL(", ").join(map(psql.Identifier, names))
        keys = psql.SQL(", ").join(map(psql.Identifier, key))
        updates = psql.SQL(", ").join(
            psql.SQL("{} = EXCLUDED.{}").format(psql.Identifier(n), psql.Identifier(n)) for n in names if n not in key)
        # Columnar to COPY's CSV by Arrow (NaN -> NULL, floats in shortest round-trip form, inf as inf)
        data = pa.Table.from_pandas(frame[names], preserve_index=False)
        data = data.append_column("deci_seq", pa.array(np.arange(len(frame), dtype=np.int64)))
        dbapi = conn.connection.dbapi_connection
        assert dbapi is not None  # a checked-out connection has its DB-API connection
        cursor = dbapi.cursor()
        # identifiers quoted by psycopg's sql composition (Identifier): no SQL text assembled from strings
        create = psql.SQL("CREATE TEMP TABLE IF NOT EXISTS {} (LIKE {}, deci_seq bigint) "
                          "ON COMMIT DELETE ROWS").format(stage, target)
        truncate = psql.SQL("TRUNCATE {}").format(stage)  # rows of a rolled-back write of this connection
        copy_in = psql.SQL("COPY {} ({}, deci_seq) FROM STDIN (FORMAT csv)").format(stage, cols)
        upsert = psql.SQL("INSERT INTO {target} ({cols}) SELECT DISTINCT ON ({keys}) {cols} FROM {stage} "
                          "ORDER BY {keys}, deci_seq DESC ON CONFLICT ({keys}) DO UPDATE SET {updates}").format(
            target=target, cols=cols, keys=keys, stage=stage, updates=updates)
        try:
            cursor.execute(create)
            cursor.execute(truncate)
            with cursor.copy(copy_in) as copy:
                for lo in range(0, len(frame), 4 * BATCH_ROWS):
                    buf = io.BytesIO()
                    pa_csv.write_csv(data.slice(lo, 4 * BATCH_ROWS), buf,
                                     pa_csv.WriteOptions(include_header=False))
                    copy.write(buf.getbuffer())
            cursor.execute(upsert)
        finally:
            cursor.close()

    def validate(self, frames: dict[str, pd.DataFrame | None]) -> None:
        """Refuse frames with a missing column, NaN/null where the table forbids it, or an
        integer outside its column's range (the same on SQLite as on PostgreSQL).

        Raises
        ------
        InputError
            Naming the table, the column and the number of bad rows.
        """
        for name, frame in frames.items():
            if frame is not None and not frame.empty:
                _check_not_null(_TABLES[name], frame, self._upserts[name][1])

    def _row_batches(
        self, table: Table, frame: pd.DataFrame, columns: Sequence[str]
    ) -> Iterator[list[tuple[Any, ...]]]:
        converted = [self._column_values(table.c[name], frame[name]) for name in columns]
        n = len(frame)
        for lo in range(0, n, BATCH_ROWS):
            hi = min(lo + BATCH_ROWS, n)
            yield list(zip(*(col[lo:hi].tolist() for col in converted), strict=True))

    def _value_batches(
        self, table: Table, frame: pd.DataFrame, columns: Sequence[str], rows_per_batch: int
    ) -> Iterator[list[Any]]:
        """The values of ``rows_per_batch`` rows at a time, row after row, as one flat list."""
        converted = [self._column_values(table.c[name], frame[name]) for name in columns]
        n = len(frame)
        for lo in range(0, n, BATCH_ROWS):  # at most BATCH_ROWS rows as Python values at a time
            block = np.empty((min(lo + BATCH_ROWS, n) - lo, len(columns)), dtype=object)
            for j, col in enumerate(converted):
                block[:, j] = col[lo : lo + len(block)]  # numpy integers and floats become Python ones
            for a in range(0, len(block), rows_per_batch):
                yield block[a : a + rows_per_batch].ravel().tolist()

    def _column_values(self, column: Column[Any], series: pd.Series) -> npt.NDArray[Any]:
        """One column as an array of driver values (None for SQL NULL)."""
        if isinstance(column.type, schema.UTCDateTime):
            return self._time_values(series)
        python_type = column.type.python_type
        if python_type is float:
            floats: npt.NDArray[np.float64] = series.to_numpy(dtype=np.float64)
            nan = np.isnan(floats)
            if nan.any():
                out = floats.astype(object)
                out[nan] = None
                return out
            return floats
        if python_type is int:
            ints: npt.NDArray[np.int64] = series.to_numpy(dtype=np.int64)
            return ints
        values: npt.NDArray[np.object_] = series.to_numpy(dtype=object, copy=True)
        values[pd.isna(values)] = None
        return values

    def _time_values(self, series: pd.Series) -> npt.NDArray[np.object_]:
        codes, uniques = pd.factorize(series.astype("datetime64[ns, UTC]"))
        if self.dialect == "sqlite":  # SQLITE_TIME_FORMAT, built by numpy
            iso = np.datetime_as_string(
                pd.DatetimeIndex(uniques).tz_localize(None).to_numpy("datetime64[us]"), unit="us"
            )
            texts = np.array([t.replace("T", " ") for t in iso.tolist()], dtype=object)
        else:
            texts = np.asarray(pd.DatetimeIndex(uniques).to_pydatetime(), dtype=object)
        picked: npt.NDArray[np.object_] = texts[codes]
        return picked

    # ------------------------------------------------------------------ reads

    def read(
        self,
        table: str,
        *,
        where: dict[str, Any] | None = None,
        start: datetime | None = None,
        end: datetime | None = None,
    ) -> pd.DataFrame:
        """Rows of ``table`` with ``column == value`` for each of ``where`` and
        ``start <= minute < end``, sorted by key, with the dtypes of ``schema``."""
        with self.engine.connect() as conn, conn.begin():
            return self._read_on(conn, table, where=where, start=start, end=end)

    def read_recent_ships(
        self, area: str, start: datetime | None = None, end: datetime | None = None
    ) -> tuple[pd.Timestamp | None, pd.DataFrame]:
        """``(first, rows)`` of one snapshot of the database: the oldest ship minute SQL holds of
        ``area`` (``None`` when it holds none) and its ship rows with ``max(start, first) <= minute <
        end``. Rows before ``first`` are not in SQL (the window, ``ships_days``): read them from Parquet."""
        t = schema.ships.c
        conn = self.engine.connect()
        if self.dialect == "postgresql":  # both statements see the same snapshot (a prune may commit between)
            conn = conn.execution_options(isolation_level="REPEATABLE READ")
        with conn, conn.begin():
            oldest = conn.execute(select(func.min(t.minute)).where(t.area == area)).scalar()
            first = None if oldest is None else utc_timestamp(oldest)
            if first is None or (end is not None and first >= utc_timestamp(end)):
                return first, _frame([], _DTYPES["ships"])
            lo = first if start is None else max(first, utc_timestamp(start))
            return first, self._read_on(conn, "ships", where={"area": area}, start=lo, end=end)

    def _read_on(
        self,
        conn: Connection,
        table: str,
        *,
        where: dict[str, Any] | None = None,
        start: datetime | None = None,
        end: datetime | None = None,
    ) -> pd.DataFrame:
        t = _TABLES[table]
        dtypes = _DTYPES[table]
        conditions, params = [], {}
        for i, (name, value) in enumerate((where or {}).items()):
            conditions.append(t.c[name] == bindparam(f"w{i}"))
            params[f"w{i}"] = self._time_param(value) if name == "minute" else value
        if start is not None:
            conditions.append(t.c.minute >= bindparam("lo"))
            params["lo"] = self._time_param(start)
        if end is not None:
            conditions.append(t.c.minute < bindparam("hi"))
            params["hi"] = self._time_param(end)
        stmt = select(*(t.c[name] for name in dtypes)).where(*conditions).order_by(*(t.c[k] for k in KEYS[table]))
        # compiled to the driver's own SQL and bound parameters, run on the raw cursor (no row processing)
        compiled = stmt.compile(dialect=self.engine.dialect)
        sql = str(compiled)
        args: Any = [params[n] for n in compiled.positiontup or ()] if compiled.positional else params
        dbapi = conn.connection.dbapi_connection
        assert dbapi is not None  # a checked-out connection has its DB-API connection
        cursor = dbapi.cursor()
        try:
            cursor.execute(sql, args)
            rows = cursor.fetchall()
        finally:
            cursor.close()
        return _frame(list(rows), dtypes)

    def _time_param(self, value: datetime | pd.Timestamp | str) -> str | datetime:
        ts = utc_timestamp(value)
        if self.dialect == "sqlite":
            text: str = ts.strftime(SQLITE_TIME_FORMAT)
            return text
        moment: datetime = ts.to_pydatetime()
        return moment

    # ------------------------------------------------------------------ checkpoints

    def get_checkpoint(self, run_id: str, area: str) -> tuple[datetime | None, dict[str, Any]]:
        runs = schema.runs
        key = run_key(run_id)
        # A SQLite store written before names were cut holds a long name as it was.
        keys = [key] if key == run_id else [key, run_id]
        with self.engine.connect() as conn:
            row = None
            for k in keys:
                row = conn.execute(
                    select(runs.c.checkpoint, runs.c.state).where(runs.c.run_id == k, runs.c.area == area)
                ).first()
                if row is not None:
                    break
        if row is None:
            return None, {}
        return row.checkpoint, json.loads(row.state)

    def set_checkpoint(
        self, run_id: str, kind: str, area: str, checkpoint: datetime | None, state: dict[str, Any]
    ) -> None:
        runs = schema.runs
        values = {
            "run_id": run_key(run_id),
            "kind": kind,
            "area": area,
            "checkpoint": None if checkpoint is None else utc_timestamp(checkpoint).to_pydatetime(),
            "state": json.dumps(state, sort_keys=True, default=str),
            "updated_at": datetime.now(UTC),
        }
        stmt = self._insert(runs).values(**values)
        stmt = stmt.on_conflict_do_update(
            index_elements=["run_id", "area"],
            set_={k: stmt.excluded[k] for k in ("kind", "checkpoint", "state", "updated_at")},
        )
        with self._writer() as conn, conn.begin():
            conn.execute(stmt)

    # ------------------------------------------------------------------ alerts

    @property
    def alerts(self) -> AlertStore:
        """The alert tables and their writer (:class:`service.store.alerts.AlertStore`), on this engine."""
        if self._alerts is None:
            from service.store.alerts import AlertStore

            self._alerts = AlertStore(self.engine)
        return self._alerts

    def outbox(self) -> SqlOutbox:
        """The webhook outbox on this engine (:class:`service.store.alerts.SqlOutbox`)."""
        from service.store.alerts import SqlOutbox

        return SqlOutbox(self.engine)

    def reset(self) -> None:
        """Drop the pooled connections (after a fault: a connection opened while the file was
        read-only, or to a server that restarted, would keep failing)."""
        self.engine.dispose()

    def close(self) -> None:
        """Give the engine back (its pool closes with its last user)."""
        if not self._released:
            self._released = True
            release(self.engine)


def run_key(run_id: str) -> str:
    """``run_id`` as stored in ``runs.run_id``: unchanged when it fits the column, else cut and hashed.

    A live run is named after its source (``live:replay:/a/long/path?speed=60``),
    which may be longer than the column; PostgreSQL refuses such a value
    (SQLite does not check lengths). A longer name keeps its first characters
    and ends with 16 hex digits of its SHA-256, so distinct names stay distinct.
    """
    width: int = getattr(schema.runs.c.run_id.type, "length", None) or 0
    if len(run_id) <= width:
        return run_id
    digest = hashlib.sha256(run_id.encode("utf-8")).hexdigest()[:16]
    return f"{run_id[: width - len(digest) - 1]}~{digest}"


def _check_not_null(table: Table, frame: pd.DataFrame, columns: Iterable[str]) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise InputError(
            f"{table.name}: missing columns {', '.join(missing)}; give every column of the table"
        )
    for name in columns:
        col = table.c[name]
        series = frame[name]
        kind = series.dtype.kind if isinstance(series.dtype, np.dtype) else ""
        bounds = _int_bounds(col.type)
        if bounds is not None and len(frame):
            lo, hi = bounds
            if kind in ("i", "u"):  # numpy integers: no nulls, and the extremes say it
                ints = series.to_numpy()
                outside = 0 if lo <= ints.min() and ints.max() <= hi else int(((ints < lo) | (ints > hi)).sum())
            else:
                values = series.dropna()
                outside = int(((values < lo) | (values > hi)).sum()) if len(values) else 0
            if outside:
                raise InputError(
                    f"{table.name}.{name}: {outside} row(s) outside the column's integer range "
                    f"[{lo}, {hi}]; fix the producer",
                    details={"table": table.name, "column": name, "rows": outside},
                )
        if col.nullable:
            continue
        if kind in ("i", "u", "b"):
            bad = 0
        elif kind == "f":
            bad = int(np.isnan(series.to_numpy()).sum())
        else:
            bad = int(series.isna().sum())
        if bad:
            raise InputError(
                f"{table.name}.{name}: {bad} row(s) hold NaN or null, which this column does not allow; "
                "fix the producer (only sog_knots, ship_class, length_m, interval_s, d_min_deg may be unknown)",
                details={"table": table.name, "column": name, "rows": bad},
            )


def _int_bounds(kind: object) -> tuple[int, int] | None:
    """The value range of an integer column type (as PostgreSQL enforces it), else None."""
    if isinstance(kind, SmallInteger):
        return -(2**15), 2**15 - 1
    if isinstance(kind, BigInteger):
        return -(2**63), 2**63 - 1
    if isinstance(kind, Integer):
        return -(2**31), 2**31 - 1
    return None


def _frame(rows: list[Any], dtypes: dict[str, str]) -> pd.DataFrame:
    """Driver rows to a frame with ``dtypes`` (NULL floats become NaN, NULL strings stay None)."""
    names = list(dtypes)
    table = np.array(rows, dtype=object).reshape(len(rows), len(names))
    data = {}
    for j, (name, dtype) in enumerate(dtypes.items()):
        values = table[:, j]
        if dtype.startswith("datetime64"):
            codes, uniques = pd.factorize(values)  # parse each distinct time once
            parsed = pd.to_datetime(pd.Series(uniques, dtype=object), utc=True, format="ISO8601")
            data[name] = pd.Series(pd.DatetimeIndex(parsed).take(codes)).astype(dtype)
        elif dtype == "float64":
            null = values == None  # noqa: E711 - elementwise test for SQL NULL
            data[name] = pd.Series(np.where(null, np.nan, values).astype(np.float64))
        elif dtype == "int64":
            data[name] = pd.Series(values.astype(np.int64))
        else:
            data[name] = pd.Series(values, dtype=object)
    return pd.DataFrame(data, columns=names)


_VALUES = re.compile(r"^(?P<head>INSERT INTO .+?) VALUES (?P<row>\([?, ]+\))(?P<tail> ON CONFLICT .+)$", re.DOTALL)


@functools.lru_cache(maxsize=64)
def _multirow(upsert: str, n_rows: int) -> str:
    """The SQLite upsert ``upsert`` (one row of ``?``) for ``n_rows`` rows: ``VALUES (...), (...)``."""
    m = _VALUES.match(upsert)
    if m is None:
        raise AssertionError(f"not a one-row upsert: {upsert[:80]}")
    return f"{m['head']} VALUES {', '.join([m['row']] * n_rows)}{m['tail']}"
