"""The stored tables, by name (users query them directly: extend, never rename).

SQL (SQLAlchemy Core; SQLite by default, PostgreSQL at scale) and the Parquet
dataset share these columns. Times are timezone-aware UTC; a minute is named
by its start. ``local_month``, ``local_date`` and ``local_hour`` are the
minute in its area's time zone, stored so that monthly, hour-of-day and daily
aggregates group in plain SQL on any database. ``hour_stats`` summarises the
minutes of each area's local hour (kept by every write of minutes,
:mod:`service.store.summary`); the aggregates read it.

Times in SQL: every time column is :class:`UTCDateTime`. On PostgreSQL that is
``timestamptz``; on SQLite it is the text ``YYYY-MM-DD HH:MM:SS.ffffff`` in UTC
(SQLAlchemy's own SQLite format, fixed width, so ``=``, ``<`` and ``ORDER BY``
compare times correctly in plain SQL too). Through SQLAlchemy a value reads
back as a timezone-aware UTC ``datetime``; a naive ``datetime`` given as a
parameter is taken as UTC.

NaN and nulls: a float column that may be null (``sog_knots``, ``length_m``,
``interval_s``, ``d_min_deg``) stores NaN as SQL ``NULL`` and reads it back as
NaN; ``+inf``/``-inf`` are stored as they are (``radius_deg`` may be ``inf``).
A NaN in a ``nullable=False`` float column is refused on write
(:class:`~ingest.errors.InputError`). Null strings (``ship_class``) are
``NULL`` and read back as ``None``.

``MINUTE_COLUMNS``, ``SHIP_COLUMNS`` and ``STATS_COLUMNS`` are the pandas
dtypes of the frames the store reads back (the Parquet schemas in
:mod:`service.store.parquet` hold the same columns).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from typing import overload

import pandas as pd
from sqlalchemy import (
    BigInteger,
    Column,
    DateTime,
    Float,
    Index,
    Integer,
    MetaData,
    SmallInteger,
    String,
    Table,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.engine import Dialect

from ingest.schema import RESULT_COLUMNS, SNAPSHOT_COLUMNS

SCHEMA_VERSION = 5
"""Bumped on every change of the tables below; a store of another version is refused.

History: 1 first tables; 2 ``minutes`` is a SQLite ``WITHOUT ROWID`` table; 3 a covering index for
the aggregates, and ``ships`` is ``WITHOUT ROWID`` too; 4 the ``alerts``, ``alert_events`` and
``webhook_outbox`` tables, the data-quality counts ``minutes.n_no_length`` and
``minutes.n_no_interval`` and the field warnings ``ingest_stats.warnings_json`` (a version-3 store is
migrated on open: the new tables are created and the new columns added, old rows getting 0 and ``{}``,
which means "not counted"; nothing else changes; see ``MIGRATIONS``); 5 the hour summary
``hour_stats``, kept by every write of ``minutes`` (a version-3 or 4 store is migrated on open: the
table is created and filled from the stored minutes).
"""


@dataclass(frozen=True)
class Migration:
    """What upgrading a store of one version in place does: tables it creates, columns it adds.

    ``columns`` are ``(table, column, statement)``: the statement is the whole constant
    ``ALTER TABLE table ADD COLUMN column type`` (the same text on SQLite and PostgreSQL),
    run when the column is missing; no SQL is assembled from parts.
    """

    tables: tuple[str, ...] = ()
    columns: tuple[tuple[str, str, str], ...] = ()
    rebuilds: tuple[str, ...] = ()
    """Tables derived from others, filled from them after the tables and columns above
    (``hour_stats``: :func:`service.store.summary.rebuild`)."""


MIGRATIONS: dict[int, Migration] = {
    3: Migration(
        tables=("alerts", "alert_events", "webhook_outbox"),
        columns=(
            ("minutes", "n_no_length", "ALTER TABLE minutes ADD COLUMN n_no_length INTEGER NOT NULL DEFAULT 0"),
            ("minutes", "n_no_interval", "ALTER TABLE minutes ADD COLUMN n_no_interval INTEGER NOT NULL DEFAULT 0"),
            ("ingest_stats", "warnings_json",
             "ALTER TABLE ingest_stats ADD COLUMN warnings_json TEXT NOT NULL DEFAULT '{}'"),
        ),
    ),
    4: Migration(tables=("hour_stats",), rebuilds=("hour_stats",)),
}
"""Versions the store upgrades in place on open: ``{old version: Migration}``; a store of version
``v`` runs the steps ``v``, ``v + 1``, ... up to :data:`SCHEMA_VERSION`, in one transaction."""


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC ``datetime`` on every database (see the module docstring)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        value = value.astimezone(UTC)
        # SQLite keeps the text of the naive UTC time; PostgreSQL gets the aware value.
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


@overload
def utc_timestamp(value: None) -> None: ...
@overload
def utc_timestamp(value: datetime | pd.Timestamp | str) -> pd.Timestamp: ...
def utc_timestamp(value: datetime | pd.Timestamp | str | None) -> pd.Timestamp | None:
    """``value`` as a UTC ``pandas.Timestamp`` (naive values are taken as UTC); ``None`` stays ``None``."""
    if value is None:
        return None
    ts = pd.Timestamp(value)
    return ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")


SQLITE_TIME_FORMAT = "%Y-%m-%d %H:%M:%S.%f"
"""How SQLite stores a UTC time (the text SQLAlchemy's SQLite ``DateTime`` writes)."""

metadata = MetaData()

minutes = Table(
    "minutes",
    metadata,
    Column("area", String(64), primary_key=True),
    Column("minute", UTCDateTime(), primary_key=True),
    Column("deci", Float, nullable=False),
    Column("ln_deci", Float, nullable=False),
    Column("n_ships", Integer, nullable=False),
    Column("n_moving", Integer, nullable=False),
    Column("coord_mode", String(16), nullable=False),
    Column("local_month", String(7), nullable=False),  # YYYY-MM in the area's time zone
    Column("local_date", String(10), nullable=False),  # YYYY-MM-DD in the area's time zone
    Column("local_hour", SmallInteger, nullable=False),  # 0-23 in the area's time zone
    # Data quality (last, where a migrated store's ALTER TABLE puts them; 0 in rows migrated from version 3):
    Column("n_no_length", Integer, nullable=False, server_default="0"),  # ships of unknown length, no default
    Column("n_no_interval", Integer, nullable=False, server_default="0"),  # ships with no report interval
    # Covers the monthly and hour-of-day aggregates: they read the index, never the table.
    Index("ix_minutes_area_month", "area", "local_month", "local_hour", "ln_deci", "deci"),
    Index("ix_minutes_area_date", "area", "local_date"),
    sqlite_with_rowid=False,  # clustered on (area, minute): faster range reads and upserts
)

hour_stats = Table(
    "hour_stats",
    metadata,
    # One row per (area, local date, local hour) with at least one stored minute: the minutes of that
    # hour of the area's wall clock (the night clocks go back, its repeated hour holds both passes).
    # Kept by every write of ``minutes`` in the same transaction (service.store.summary); read by the
    # monthly, hour-of-day and daily aggregates (service.aggregates).
    Column("area", String(64), primary_key=True),
    Column("local_date", String(10), primary_key=True),  # YYYY-MM-DD in the area's time zone
    Column("local_hour", SmallInteger, primary_key=True),  # 0-23 in the area's time zone
    Column("local_month", String(7), nullable=False),  # YYYY-MM, the first 7 characters of local_date
    Column("minutes", Integer, nullable=False),  # stored minutes in the hour
    Column("sum_ln_deci", Float, nullable=False),
    Column("min_ln_deci", Float, nullable=False),
    Column("max_ln_deci", Float, nullable=False),
    Column("sum_deci", Float, nullable=False),
    Column("min_deci", Float, nullable=False),
    Column("max_deci", Float, nullable=False),
    Column("sum_n_ships", BigInteger, nullable=False),
    Column("sum_n_moving", BigInteger, nullable=False),
    # the hour's first stored minute and its values (Figure 22)
    Column("first_minute", UTCDateTime(), nullable=False),
    Column("first_ln_deci", Float, nullable=False),
    Column("first_deci", Float, nullable=False),
    Column("first_n_ships", Integer, nullable=False),
    Column("first_n_moving", Integer, nullable=False),
    # no index on local_month: the aggregates read an area's rows in key order (by date, a month's
    # rows together), faster than an index that sends each row to a look-up of the table
    sqlite_with_rowid=False,
)

ships = Table(
    "ships",
    metadata,
    Column("area", String(64), primary_key=True),
    Column("minute", UTCDateTime(), primary_key=True),
    Column("mmsi", BigInteger, primary_key=True),
    Column("lon", Float, nullable=False),
    Column("lat", Float, nullable=False),
    Column("x_deg", Float, nullable=False),
    Column("y_deg", Float, nullable=False),
    Column("sog_knots", Float),
    Column("ship_class", String(1)),
    Column("length_m", Float),
    Column("interval_s", Float),
    Column("d_min_deg", Float),
    Column("radius_deg", Float, nullable=False),
    Column("k", Integer, nullable=False),
    Column("entropy", Float, nullable=False),
    Column("deci", Float, nullable=False),
    sqlite_with_rowid=False,  # one B-tree keyed (area, minute, mmsi) instead of a table plus its key index
)

ingest_stats = Table(
    "ingest_stats",
    metadata,
    Column("source", String(255), primary_key=True),  # the input: a file name, or live:<url>
    Column("minute", UTCDateTime(), primary_key=True),
    Column("messages", Integer, nullable=False),
    Column("positions", Integer, nullable=False),
    Column("statics", Integer, nullable=False),
    Column("duplicates", Integer, nullable=False),
    Column("late", Integer, nullable=False),
    Column("rejected", Integer, nullable=False),
    Column("rejects_json", Text, nullable=False),  # {"reason": count, ...}
    # field warnings: reports kept with a field set to null, {"reason": count, ...} (not in rejected)
    Column("warnings_json", Text, nullable=False, server_default="{}"),
)

runs = Table(
    "runs",
    metadata,
    Column(
        "run_id", String(64), primary_key=True
    ),  # a backfill's input fingerprint, or live:<source>
    Column("kind", String(16), nullable=False),  # backfill | live
    Column("area", String(64), primary_key=True),
    Column("checkpoint", UTCDateTime()),  # last minute (live) or month end (backfill) fully written
    Column("state", Text, nullable=False),  # JSON: finished months, counters
    Column("updated_at", UTCDateTime(), nullable=False),
)

alerts = Table(
    "alerts",
    metadata,
    # "al_" + hex of sha256("area:rule:opened_minute"): the same episode has the same id in every run
    Column("id", String(40), primary_key=True),
    Column("area", String(64), nullable=False),
    Column("rule", String(64), nullable=False),
    Column("state", String(8), nullable=False),  # open | closed
    Column("opened_minute", UTCDateTime(), nullable=False),  # first minute of the run that opened it
    Column("closed_minute", UTCDateTime()),  # null while open
    Column("peak_minute", UTCDateTime(), nullable=False),
    Column("peak_ln_deci", Float, nullable=False),
    Column("peak_percentile", Float),  # null when the baseline was too short
    Column("top", Text, nullable=False),  # JSON: the peak minute's top contributors
    Column("updated_at", UTCDateTime(), nullable=False),
    Index("ix_alerts_area_opened", "area", "opened_minute"),
    Index("ix_alerts_state", "state", "area"),
)

alert_events = Table(
    "alert_events",
    metadata,
    Column("seq", Integer, primary_key=True, autoincrement=True),  # the order of state changes
    Column("event_id", String(64), nullable=False, unique=True),  # the webhook-id: one per state change
    Column("alert_id", String(40), nullable=False),
    Column("area", String(64), nullable=False),
    Column("type", String(16), nullable=False),  # alert.opened | alert.peak | alert.closed
    Column("minute", UTCDateTime(), nullable=False),  # the stored minute that caused it
    Column("data", Text, nullable=False),  # JSON: the alert as of this change (with its id)
    Column("created_at", UTCDateTime(), nullable=False),
    Index("ix_alert_events_area_seq", "area", "seq"),
)

webhook_outbox = Table(
    "webhook_outbox",
    metadata,
    Column("seq", Integer, primary_key=True, autoincrement=True),
    Column("event_id", String(64), nullable=False),  # the webhook-id
    Column("url", Text, nullable=False),
    Column("body", Text, nullable=False),  # the JSON body as signed and sent
    Column("state", String(10), nullable=False),  # pending | delivered | failed (given up)
    Column("attempts", Integer, nullable=False),
    Column("next_attempt_s", Float, nullable=False),  # Unix seconds
    Column("last_error", Text),
    Column("created_at", UTCDateTime(), nullable=False),
    Column("delivered_at", UTCDateTime()),
    UniqueConstraint("event_id", "url", name="uq_webhook_outbox_event_url"),
    Index("ix_webhook_outbox_state_seq", "state", "seq"),
)

ALERT_STATE_KEY = "alert_state"
"""The ``deci_meta`` key holding the alert engine's state (JSON) as of the last evaluated minute."""

meta = Table(
    "deci_meta",
    metadata,
    Column("key", String(64), primary_key=True),
    Column("value", Text, nullable=False),
)

WRITES_KEY = "writes"
"""The ``deci_meta`` key counting committed writes (readers watch it to see that the store changed)."""

EDITS_KEY = "edits"
"""The ``deci_meta`` key counting writes that stored a minute at or before its area's newest stored
minute (a replay, a backfill, a gap filled), bumped in their transaction: while it stays, stored
minutes only ever grow at the end, so a range ending at or before the newest minute is settled
(the API keeps such answers across writes; :class:`service.api.db.SettledCache`)."""

TIMEZONES_KEY = "area_timezones"
"""The ``deci_meta`` key recording the time zone each area's minutes were binned in (JSON object)."""


# ---------------------------------------------------------------- frame dtypes

MINUTE_INPUT_COLUMNS: dict[str, str] = {
    "area": "object",
    "minute": "datetime64[ns, UTC]",
    "deci": "float64",
    "ln_deci": "float64",
    "n_ships": "int64",
    "n_moving": "int64",
    "n_no_length": "int64",  # ships whose length is unknown (no static, no snapshot.default_length_m)
    "n_no_interval": "int64",  # ships with no report interval (fewer than two reports in the window)
    "coord_mode": "object",
}
"""The per-minute frame given to ``Store.write`` (the engine's output)."""

MINUTE_COLUMNS: dict[str, str] = {
    **MINUTE_INPUT_COLUMNS,
    "local_month": "object",  # YYYY-MM in the area's time zone
    "local_date": "object",  # YYYY-MM-DD
    "local_hour": "int64",  # 0-23
}
"""The stored per-minute rows: the input plus the store's local-time columns."""

SHIP_COLUMNS: dict[str, str] = {**SNAPSHOT_COLUMNS, **RESULT_COLUMNS}
"""The stored per-ship rows: a snapshot's columns plus the engine's ``k``, ``entropy``, ``deci``."""

STATS_COLUMNS: dict[str, str] = {
    "source": "object",
    "minute": "datetime64[ns, UTC]",
    "messages": "int64",
    "positions": "int64",
    "statics": "int64",
    "duplicates": "int64",
    "late": "int64",
    "rejected": "int64",
    "rejects_json": "object",  # JSON object {"reason": count}
    "warnings_json": "object",  # JSON object {"reason": count}: field warnings, the reports kept
}
"""The stored ingest counters, one row per (source, minute)."""

KEYS: dict[str, tuple[str, ...]] = {
    "minutes": ("area", "minute"),
    "ships": ("area", "minute", "mmsi"),
    "ingest_stats": ("source", "minute"),
}
"""The primary key of each bulk table (upserts replace by it)."""
