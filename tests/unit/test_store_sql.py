"""The SQL backend on a real SQLite file: pragmas, upserts, time text, NaN as NULL, schema version."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime, timedelta, timezone

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import create_engine, inspect, select

from ingest.errors import ConfigError
from service.settings import load_settings
from service.store import Store, open_store
from service.store import schema as tables
from service.store.schema import SCHEMA_VERSION
from service.store.sql import SqlStore
from tests.unit.test_store_roundtrip import minutes_frame, ships_frame
from tests.unit.test_store_roundtrip import open_store as open_test_store


@pytest.fixture
def db(tmp_path):
    return tmp_path / "deci.sqlite"


def test_sqlite_runs_in_wal_with_normal_sync_and_a_busy_timeout(tmp_path, db):
    with open_test_store(tmp_path) as s, s.sql.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 10_000
    raw = sqlite3.connect(db)  # WAL is a property of the file, seen by any client
    assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    raw.close()


def test_the_tables_the_api_queries_exist_with_their_columns(tmp_path):
    with open_test_store(tmp_path) as s:
        insp = inspect(s.sql.engine)
        assert set(insp.get_table_names()) >= {
            "minutes",
            "ships",
            "ingest_stats",
            "runs",
            "deci_meta",
        }
        cols = [c["name"] for c in insp.get_columns("minutes")]
        assert cols[:10] == [
            "area",
            "minute",
            "deci",
            "ln_deci",
            "n_ships",
            "n_moving",
            "coord_mode",
            "local_month",
            "local_date",
            "local_hour",
        ]
        assert insp.get_pk_constraint("ships")["constrained_columns"] == ["area", "minute", "mmsi"]


def test_writing_twice_gives_the_same_rows_and_overlaps_replace(tmp_path, db):
    first = minutes_frame("messina", "2018-01-01", 200, seed=1)
    with open_test_store(tmp_path) as s:
        s.write(first, ships_frame("messina", first["minute"], 4))
        s.write(first, ships_frame("messina", first["minute"], 4))
        second = minutes_frame("messina", "2018-01-01 02:00", 200, seed=2)  # 80 minutes overlap
        s.write(second)
    raw = sqlite3.connect(db)
    assert raw.execute("SELECT count(*), count(DISTINCT minute) FROM minutes").fetchone() == (
        320,
        320,
    )
    assert raw.execute("SELECT count(*) FROM ships").fetchone() == (800,)
    stored = dict(
        raw.execute("SELECT minute, deci FROM minutes WHERE minute >= '2018-01-01 02:00:00'")
    )
    raw.close()
    want = {
        m.strftime("%Y-%m-%d %H:%M:%S.%f"): d
        for m, d in zip(second["minute"], second["deci"], strict=True)
    }
    assert stored == want


def test_times_are_fixed_width_utc_text_that_sorts_and_compares(tmp_path, db):
    # minutes written out of order, across a year end; plain SQL must order and filter them right
    frame = minutes_frame("messina", "2017-12-31 23:57", 6).sample(frac=1.0, random_state=4)
    with open_test_store(tmp_path) as s:
        s.write(frame)
    raw = sqlite3.connect(db)
    texts = [r[0] for r in raw.execute("SELECT minute FROM minutes ORDER BY minute")]
    later = [
        r[0]
        for r in raw.execute(
            "SELECT minute FROM minutes WHERE minute >= '2018-01-01 00:00:00.000000'"
        )
    ]
    raw.close()
    assert texts == [
        "2017-12-31 23:57:00.000000",
        "2017-12-31 23:58:00.000000",
        "2017-12-31 23:59:00.000000",
        "2018-01-01 00:00:00.000000",
        "2018-01-01 00:01:00.000000",
        "2018-01-01 00:02:00.000000",
    ]
    assert len(later) == 3


def test_sqlalchemy_core_reads_aware_utc_and_takes_any_zone_as_a_parameter(tmp_path, db):
    frame = minutes_frame("messina", "2018-07-01 10:00", 60)
    with open_test_store(tmp_path) as s:
        s.write(frame)
    engine = create_engine(f"sqlite:///{db}")
    m = tables.minutes
    rome_noon = datetime(2018, 7, 1, 12, 30, tzinfo=timezone(timedelta(hours=2)))  # = 10:30 UTC
    with engine.connect() as conn:
        rows = conn.execute(
            select(m.c.minute).where(m.c.minute >= rome_noon).order_by(m.c.minute)
        ).all()
        naive = conn.execute(
            select(m.c.minute).where(m.c.minute < datetime(2018, 7, 1, 10, 5))
        ).all()
    engine.dispose()
    assert len(rows) == 30
    assert rows[0][0] == datetime(2018, 7, 1, 10, 30, tzinfo=UTC) and rows[0][0].tzinfo is not None
    assert len(naive) == 5  # a naive parameter is taken as UTC


def test_nan_is_null_in_sql_and_nan_again_when_read(tmp_path, db):
    mins = minutes_frame("messina", "2018-01-01", 1)
    ships = ships_frame("messina", mins["minute"], 12, seed=2)
    with open_test_store(tmp_path) as s:
        s.write(mins, ships)
        back = s.read_ships("messina", mins["minute"].iloc[0])
    raw = sqlite3.connect(db)
    nulls = raw.execute(
        "SELECT sum(sog_knots IS NULL), sum(length_m IS NULL), sum(ship_class IS NULL),"
        " sum(radius_deg > 1e308) FROM ships"
    ).fetchone()
    raw.close()
    assert nulls == (
        int(ships["sog_knots"].isna().sum()),
        int(ships["length_m"].isna().sum()),
        int(ships["ship_class"].isna().sum()),
        int(np.isposinf(ships["radius_deg"]).sum()),
    )
    assert back["sog_knots"].isna().sum() == ships["sog_knots"].isna().sum()
    assert back["sog_knots"].dtype == np.float64


def test_another_schema_version_is_refused_with_what_to_do(tmp_path, db):
    SqlStore(f"sqlite:///{db}").close()
    raw = sqlite3.connect(db)
    raw.execute(
        "UPDATE deci_meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION + 1),)
    )
    raw.commit()
    raw.close()
    with pytest.raises(ConfigError) as err:
        SqlStore(f"sqlite:///{db}")
    message = str(err.value)
    assert (
        f"schema version {SCHEMA_VERSION + 1}" in message
        and f"needs version {SCHEMA_VERSION}" in message
    )
    assert "new empty database" in message and "migrate" in message


def test_a_version_3_store_is_migrated_in_place_keeping_its_rows(tmp_path, db):
    with open_test_store(tmp_path) as s:
        s.write(minutes_frame("messina", datetime(2026, 1, 1, tzinfo=UTC), 5))
    raw = sqlite3.connect(db)  # make it what a version-3 program left: no alert tables, version 3
    for name in ("alerts", "alert_events", "webhook_outbox", "hour_stats"):
        raw.execute(f"DROP TABLE {name}")
    raw.execute("UPDATE deci_meta SET value = '3' WHERE key = 'schema_version'")
    raw.commit()
    before = raw.execute("SELECT * FROM minutes ORDER BY area, minute").fetchall()
    raw.close()
    SqlStore(f"sqlite:///{db}").close()
    raw = sqlite3.connect(db)
    names = {r[0] for r in raw.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    version = raw.execute("SELECT value FROM deci_meta WHERE key = 'schema_version'").fetchone()[0]
    after = raw.execute("SELECT * FROM minutes ORDER BY area, minute").fetchall()
    raw.close()
    assert {"alerts", "alert_events", "webhook_outbox", "hour_stats"} <= names
    assert version == str(SCHEMA_VERSION) and before == after and len(after) > 0


def test_a_version_3_store_gets_the_data_quality_columns_with_0_for_its_old_rows(tmp_path, db):
    with open_test_store(tmp_path) as s:
        s.write(minutes_frame("messina", datetime(2026, 1, 1, tzinfo=UTC), 5))
    raw = sqlite3.connect(db)  # what a version-3 program left: no alert tables, no quality columns
    for name in ("alerts", "alert_events", "webhook_outbox", "hour_stats"):
        raw.execute(f"DROP TABLE {name}")
    for column in ("n_no_length", "n_no_interval"):
        raw.execute(f"ALTER TABLE minutes DROP COLUMN {column}")
    raw.execute("ALTER TABLE ingest_stats DROP COLUMN warnings_json")
    raw.execute("UPDATE deci_meta SET value = '3' WHERE key = 'schema_version'")
    raw.commit()
    before = raw.execute("SELECT * FROM minutes ORDER BY area, minute").fetchall()
    raw.close()
    assert len(before[0]) == 10  # the version-3 columns only
    with open_test_store(tmp_path) as s:
        old = s.read_minutes("messina")
        assert old["n_no_length"].tolist() == [0] * 5 and old["n_no_interval"].tolist() == [0] * 5
        new = minutes_frame("messina", datetime(2026, 1, 2, tzinfo=UTC), 2)
        s.write(new)  # and the migrated table takes the new rows with their counts
        got = s.read_minutes("messina", start=datetime(2026, 1, 2, tzinfo=UTC))
        assert got["n_no_length"].tolist() == new["n_no_length"].tolist()
    raw = sqlite3.connect(db)
    after = raw.execute("SELECT * FROM minutes WHERE minute < '2026-01-02' ORDER BY area, minute").fetchall()
    raw.close()
    assert [row[:10] for row in after] == before and {row[10:] for row in after} == {(0, 0)}


def test_a_database_with_our_tables_but_no_version_is_refused(db):
    raw = sqlite3.connect(db)
    raw.execute("CREATE TABLE minutes (area TEXT, minute TEXT)")
    raw.commit()
    raw.close()
    with pytest.raises(ConfigError, match="no deci_meta schema version"):
        SqlStore(f"sqlite:///{db}")


def test_create_false_refuses_an_empty_database(db):
    with pytest.raises(ConfigError, match="has no DECI store"):
        SqlStore(f"sqlite:///{db}", create=False)


@pytest.mark.parametrize(
    "url", ["sqlite://", "sqlite:///:memory:", "mysql://u@h/db", "postgresql+asyncpg://u@h/db"]
)
def test_unsupported_urls_are_refused(url):
    with pytest.raises(ConfigError, match="store.database_url"):
        SqlStore(url)


def test_open_store_reads_settings(tmp_path):
    base = load_settings()
    settings = base.with_overrides(
        store={
            "data_dir": str(tmp_path / "var"),
            "database_url": f"sqlite:///{tmp_path}/var/d.sqlite",
        }
    )
    with open_store(settings) as s:
        assert isinstance(s, Store)
        assert s.area_timezones["messina"] == "Europe/Rome"
        s.write(minutes_frame("solent", "2018-01-01", 2))
        assert len(s.read_minutes("solent", source="parquet")) == 2
    assert (tmp_path / "var" / "parquet" / "_deci_meta.json").is_file()
    assert (tmp_path / "var" / "d.sqlite").is_file()


def test_empty_reads_have_the_stored_dtypes(tmp_path):
    with open_test_store(tmp_path) as s:
        for source in ("sql", "parquet"):
            got = s.read_minutes("messina", source=source)
            assert got.empty
            assert (
                str(got["minute"].dtype) == "datetime64[ns, UTC]"
                and got["n_ships"].dtype == np.int64
            )
        assert s.read_stats().empty and list(s.read_stats().columns)[:2] == ["source", "minute"]


def test_a_refused_ships_frame_writes_no_minutes_either(tmp_path, db):
    # ships with a null in a required column: the whole write is refused before anything is stored
    mins = minutes_frame("messina", "2018-01-01", 3)
    ships = ships_frame("messina", mins["minute"], 2)
    ships.loc[3, "k"] = pd.NA
    with open_test_store(tmp_path) as s:
        with pytest.raises(Exception, match="ships"):
            s.write(mins, ships.astype({"k": "Int64"}))
        assert s.read_minutes("messina").empty


def test_a_changed_area_time_zone_is_refused_with_the_fix(tmp_path):
    from datetime import UTC, datetime

    import pandas as pd

    from ingest.errors import ConfigError
    from service.store import Store

    url = f"sqlite:///{tmp_path / 'tz.sqlite'}"
    minutes = pd.DataFrame({
        "area": ["messina"], "minute": pd.to_datetime([datetime(2026, 3, 1, tzinfo=UTC)]), "deci": [1.0],
        "ln_deci": [0.0], "n_ships": [2], "n_moving": [1], "n_no_length": [0], "n_no_interval": [0],
        "coord_mode": ["degrees"],
    })
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones={"messina": "UTC", "solent": "UTC"}) as s:
        s.write(minutes)
    # an area never written may change; one with stored minutes may not
    Store.open(data_dir=tmp_path, database_url=url,
               area_timezones={"messina": "UTC", "solent": "Europe/London"}).close()
    with pytest.raises(ConfigError, match="binned in time zone 'UTC', the config now says 'Europe/Rome'"):
        Store.open(data_dir=tmp_path, database_url=url, area_timezones={"messina": "Europe/Rome"})


def test_the_api_refuses_a_store_binned_in_another_time_zone(tmp_path):
    from datetime import UTC, datetime

    import pandas as pd

    from ingest.errors import ConfigError
    from service.api.app import create_app
    from service.settings import load_settings
    from service.store import Store

    url = f"sqlite:///{tmp_path / 'tz.sqlite'}"
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones={"messina": "UTC"}) as s:
        s.write(pd.DataFrame({
            "area": ["messina"], "minute": pd.to_datetime([datetime(2026, 3, 1, tzinfo=UTC)]), "deci": [1.0],
            "ln_deci": [0.0], "n_ships": [2], "n_moving": [1], "n_no_length": [0], "n_no_interval": [0],
        "coord_mode": ["degrees"],
        }))
    settings = load_settings().with_overrides(store={"database_url": url})  # messina is Europe/Rome there
    with pytest.raises(ConfigError, match="binned in time zone 'UTC', the config now says 'Europe/Rome'"):
        create_app(settings)


@pytest.mark.parametrize("parameter_limit", [None, 40])  # 40: two ship rows per INSERT (16 columns)
def test_multi_row_inserts_store_every_row_once_the_last_of_a_key_winning(tmp_path, db, parameter_limit):
    """SQLite takes rows in multi-row INSERTs (``SQLITE_ROWS_PER_INSERT`` or what the build's bound-parameter
    limit allows): a frame of several batches, with a partial last one and a key repeated inside one
    batch and across batches, stores what a row-by-row replay of the frame leaves."""
    from sqlalchemy import event

    mins = minutes_frame("messina", "2018-01-01", 7)
    ships = ships_frame("messina", mins["minute"], 73, seed=5)  # 511 rows: 200 + 200 + 111 by default
    again = ships.iloc[[0, 1, 150, 300, 510]].copy()
    again["deci"] = [1.0, 2.0, 3.0, 4.0, 5.0]
    frame = pd.concat([ships.iloc[:2], ships.iloc[:2].assign(deci=-1.0), ships.iloc[2:], again],
                      ignore_index=True)  # a repeat right after its first row, and again at the end
    with open_test_store(tmp_path) as s:
        if parameter_limit is not None:
            s.sql.engine.dispose()
            event.listen(s.sql.engine, "connect", lambda dbapi, record: dbapi.setlimit(
                sqlite3.SQLITE_LIMIT_VARIABLE_NUMBER, parameter_limit))
        s.write(mins, frame)
    raw = sqlite3.connect(db)
    stored = {(m, k): (d, c) for m, k, d, c in raw.execute("SELECT minute, mmsi, deci, ship_class FROM ships")}
    raw.close()
    want: dict[tuple[str, int], tuple[float, str | None]] = {}
    for row in frame.itertuples(index=False):  # the replay: later rows replace earlier ones
        want[(row.minute.strftime("%Y-%m-%d %H:%M:%S.%f"), int(row.mmsi))] = (float(row.deci),
                                                                              None if pd.isna(row.ship_class) else row.ship_class)
    assert len(stored) == len(ships) == 511
    assert stored == want
