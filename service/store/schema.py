"""The stored tables, by name (users query them directly: extend, never rename).

SQL (SQLAlchemy Core; SQLite by default, PostgreSQL at scale) and the Parquet
dataset share these columns. Times are timezone-aware UTC; a minute is named
by its start. ``local_month``, ``local_date`` and ``local_hour`` are the
minute in its area's time zone, stored so that monthly, hour-of-day and daily
aggregates group in plain SQL on any database.
"""

from __future__ import annotations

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
)

SCHEMA_VERSION = 1
"""Bumped on every change of the tables below; a store of another version is refused."""

metadata = MetaData()

minutes = Table(
    "minutes",
    metadata,
    Column("area", String(64), primary_key=True),
    Column("minute", DateTime(timezone=True), primary_key=True),
    Column("deci", Float, nullable=False),
    Column("ln_deci", Float, nullable=False),
    Column("n_ships", Integer, nullable=False),
    Column("n_moving", Integer, nullable=False),
    Column("coord_mode", String(16), nullable=False),
    Column("local_month", String(7), nullable=False),   # YYYY-MM in the area's time zone
    Column("local_date", String(10), nullable=False),   # YYYY-MM-DD in the area's time zone
    Column("local_hour", SmallInteger, nullable=False),  # 0-23 in the area's time zone
    Index("ix_minutes_area_month", "area", "local_month"),
    Index("ix_minutes_area_date", "area", "local_date"),
)

ships = Table(
    "ships",
    metadata,
    Column("area", String(64), primary_key=True),
    Column("minute", DateTime(timezone=True), primary_key=True),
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
)

ingest_stats = Table(
    "ingest_stats",
    metadata,
    Column("source", String(255), primary_key=True),   # the input: a file name, or live:<url>
    Column("minute", DateTime(timezone=True), primary_key=True),
    Column("messages", Integer, nullable=False),
    Column("positions", Integer, nullable=False),
    Column("statics", Integer, nullable=False),
    Column("duplicates", Integer, nullable=False),
    Column("late", Integer, nullable=False),
    Column("rejected", Integer, nullable=False),
    Column("rejects_json", Text, nullable=False),     # {"reason": count, ...}
)

runs = Table(
    "runs",
    metadata,
    Column("run_id", String(64), primary_key=True),   # a backfill's input fingerprint, or live:<source>
    Column("kind", String(16), nullable=False),       # backfill | live
    Column("area", String(64), primary_key=True),
    Column("checkpoint", DateTime(timezone=True)),    # last minute (live) or month end (backfill) fully written
    Column("state", Text, nullable=False),            # JSON: finished months, counters
    Column("updated_at", DateTime(timezone=True), nullable=False),
)

meta = Table(
    "deci_meta",
    metadata,
    Column("key", String(64), primary_key=True),
    Column("value", Text, nullable=False),
)
