"""The store against a real PostgreSQL server (started by tests.pgserver): the same
round trips, upserts, version check and checkpoints as on SQLite."""

from __future__ import annotations

import itertools
import json
from datetime import UTC, datetime

import numpy as np
import pandas as pd
import psycopg
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy.engine import make_url

from ingest.errors import ConfigError
from service.store.schema import MINUTE_COLUMNS, SCHEMA_VERSION, SHIP_COLUMNS, STATS_COLUMNS
from service.store.sql import SqlStore
from tests.pgserver import create_database, postgres_url  # noqa: F401
from tests.unit.test_store_roundtrip import (
    BIG_MMSI,
    SHIP_ROW,
    assert_same_rows,
    expected_local,
    minutes_frame,
    open_store,
    ships_frame,
    stats_frame,
)

pytestmark = pytest.mark.postgres


@pytest.fixture
def pg_url(postgres_url):  # noqa: F811 - the fixture imported above
    return create_database(postgres_url)


@pytest.fixture
def store(tmp_path, pg_url):
    with open_store(tmp_path, pg_url) as s:
        yield s


def _psql(url: str, sql: str, params: tuple = ()) -> list[tuple]:
    u = make_url(url)
    with psycopg.connect(
        host=u.host, port=u.port, user=u.username, dbname=u.database, autocommit=True
    ) as conn:
        cur = conn.execute(sql, params)
        return cur.fetchall() if cur.description else []


def test_minutes_round_trip_and_local_time(store):
    frame = pd.concat(
        [
            minutes_frame("messina", "2018-10-27 23:00", 300, seed=5),
            minutes_frame("socal", "2018-11-04 07:00", 200),
        ],
        ignore_index=True,
    )
    store.write(frame)
    for area in ("messina", "socal"):
        got = store.read_minutes(area)
        assert_same_rows(
            got, expected_local(frame[frame["area"] == area]), MINUTE_COLUMNS, ["minute"]
        )
        pd.testing.assert_frame_equal(got, store.read_minutes(area, source="parquet"))


def test_ships_round_trip_nan_null_inf_big_mmsi(store, pg_url):
    mins = minutes_frame("messina", "2018-01-01", 3)
    ships = ships_frame("messina", mins["minute"], 7, seed=8)
    store.write(mins, ships)
    got = store.read_ships("messina", start=mins["minute"].iloc[0])
    assert_same_rows(got, ships, SHIP_COLUMNS, ["minute", "mmsi"])
    assert got["mmsi"].max() == BIG_MMSI
    nulls = _psql(
        pg_url,
        "SELECT count(*) FILTER (WHERE sog_knots IS NULL), count(*) FILTER "
        "(WHERE radius_deg = 'Infinity'::float8), count(*) FILTER (WHERE entropy = '-Infinity') FROM ships",
    )
    assert nulls[0] == (
        int(ships["sog_knots"].isna().sum()),
        int(np.isposinf(ships["radius_deg"]).sum()),
        int(np.isneginf(ships["entropy"]).sum()),
    )


def test_stats_round_trip(store):
    mins = minutes_frame("messina", "2018-01-01", 4)
    stats = stats_frame("live:tcp://127.0.0.1:4001", mins["minute"])
    store.write(mins, stats=stats)
    want = stats.assign(rejects_json=[json.dumps(d, sort_keys=True) for d in stats["rejects_json"]],
                        warnings_json=[json.dumps(d, sort_keys=True) for d in stats["warnings_json"]])
    assert_same_rows(store.read_stats("live:tcp://127.0.0.1:4001"), want, STATS_COLUMNS, ["minute"])


def test_upserts_are_idempotent_and_later_writes_replace(store, pg_url):
    first = minutes_frame("messina", "2018-01-01", 300, seed=1)
    store.write(first, ships_frame("messina", first["minute"], 3))
    store.write(first, ships_frame("messina", first["minute"], 3))
    second = minutes_frame("messina", "2018-01-01 04:00", 300, seed=2)
    store.write(second)
    assert _psql(pg_url, "SELECT count(*), count(DISTINCT minute) FROM minutes") == [(540, 540)]
    assert _psql(pg_url, "SELECT count(*) FROM ships") == [(900,)]
    got = store.read_minutes("messina", start=second["minute"].iloc[0])
    assert np.array_equal(got["deci"].to_numpy(), second["deci"].to_numpy())
    pd.testing.assert_frame_equal(
        store.read_minutes("messina"), store.read_minutes("messina", source="parquet")
    )


def test_times_are_timestamptz_in_utc(store, pg_url):
    store.write(minutes_frame("messina", "2018-07-01 10:00", 2))
    kinds = _psql(
        pg_url,
        "SELECT data_type FROM information_schema.columns WHERE table_name = 'minutes' AND column_name = 'minute'",
    )
    assert kinds == [("timestamp with time zone",)]
    first = _psql(pg_url, "SELECT min(minute) FROM minutes")[0][0]
    assert first == datetime(2018, 7, 1, 10, 0, tzinfo=UTC)


def test_another_schema_version_is_refused(pg_url):
    SqlStore(pg_url).close()
    _psql(
        pg_url,
        "UPDATE deci_meta SET value = %s WHERE key = 'schema_version'",
        (str(SCHEMA_VERSION + 1),),
    )
    with pytest.raises(ConfigError, match=r"schema version .*new empty database.*migrate"):
        SqlStore(pg_url)


def test_a_version_3_store_is_migrated_keeping_its_rows_with_0_data_quality_counts(tmp_path, pg_url):
    with open_store(tmp_path, pg_url) as s:
        s.write(minutes_frame("messina", datetime(2026, 1, 1, tzinfo=UTC), 4),
                stats=stats_frame("file:a.nmea", pd.date_range("2026-01-01", periods=2, freq="min", tz="UTC")))
    for name in ("alerts", "alert_events", "webhook_outbox", "hour_stats"):  # what a version-3 program left
        _psql(pg_url, f"DROP TABLE {name}")
    for column in ("n_no_length", "n_no_interval"):
        _psql(pg_url, f"ALTER TABLE minutes DROP COLUMN {column}")
    _psql(pg_url, "ALTER TABLE ingest_stats DROP COLUMN warnings_json")
    _psql(pg_url, "UPDATE deci_meta SET value = '3' WHERE key = 'schema_version'")
    before = _psql(pg_url, "SELECT area, minute, deci, n_ships, n_moving FROM minutes ORDER BY minute")
    SqlStore(pg_url).close()
    after = _psql(pg_url, "SELECT area, minute, deci, n_ships, n_moving, n_no_length, n_no_interval FROM minutes "
                          "ORDER BY minute")
    assert [r[:5] for r in after] == before and len(before) == 4 and {r[5:] for r in after} == {(0, 0)}
    assert _psql(pg_url, "SELECT DISTINCT warnings_json FROM ingest_stats") == [("{}",)]
    assert _psql(pg_url, "SELECT value FROM deci_meta WHERE key = 'schema_version'") == [(str(SCHEMA_VERSION),)]
    names = {r[0] for r in _psql(pg_url, "SELECT tablename FROM pg_tables WHERE schemaname = 'public'")}
    assert {"alerts", "alert_events", "webhook_outbox", "hour_stats"} <= names


def test_checkpoints(store):
    assert store.get_checkpoint("live:tcp://x", "messina") == (None, {})
    store.set_checkpoint(
        "live:tcp://x", "live", "messina", datetime(2018, 1, 1, 0, 5, tzinfo=UTC), {"late": 3}
    )
    store.set_checkpoint(
        "live:tcp://x", "live", "messina", datetime(2018, 1, 1, 0, 6, tzinfo=UTC), {"late": 4}
    )
    assert store.get_checkpoint("live:tcp://x", "messina") == (
        datetime(2018, 1, 1, 0, 6, tzinfo=UTC),
        {"late": 4},
    )


def test_a_run_named_longer_than_its_column_keeps_its_checkpoint(store, pg_url):
    # a live run is named after its source; a replayed file's path is easily longer than runs.run_id
    width = _psql(pg_url, "SELECT character_maximum_length FROM information_schema.columns "
                          "WHERE table_name = 'runs' AND column_name = 'run_id'")[0][0]
    long_a = "live:replay:/" + "deep/" * 20 + "feed-a.nmea?speed=60"
    long_b = long_a.replace("feed-a", "feed-b")
    assert len(long_a) > width and long_a[:width] == long_b[:width]
    at = datetime(2018, 1, 1, 0, 5, tzinfo=UTC)
    store.set_checkpoint(long_a, "live", "messina", at, {"lines": 1})
    store.set_checkpoint(long_b, "live", "messina", at.replace(minute=9), {"lines": 2})
    assert store.get_checkpoint(long_a, "messina") == (at, {"lines": 1})
    assert store.get_checkpoint(long_b, "messina") == (at.replace(minute=9), {"lines": 2})
    stored = _psql(pg_url, "SELECT run_id FROM runs ORDER BY run_id")
    assert len(stored) == 2 and all(len(r[0]) <= width for r in stored)


_examples = itertools.count()


@settings(
    max_examples=20,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(rows=st.lists(SHIP_ROW, min_size=1, max_size=20))
def test_property_any_ship_rows_round_trip_through_postgres(store, rows):
    # one store for all examples: each example writes to an area of its own
    area = f"prop-{next(_examples)}"
    frame = pd.DataFrame(rows).assign(area=area)
    frame["minute"] = pd.Timestamp("2017-12-31 23:00", tz="UTC") + pd.to_timedelta(
        frame.pop("minute_index"), unit="min"
    )
    frame = frame[list(SHIP_COLUMNS)]
    store.write(minutes_frame("messina", "2018-01-01", 1), frame)
    for source in ("sql", "parquet"):
        got = store.read_ships(area, start=pd.Timestamp("2017-01-01", tz="UTC"), source=source)
        assert_same_rows(got, frame, SHIP_COLUMNS, ["minute", "mmsi"])
