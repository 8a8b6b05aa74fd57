"""The store's read side (service.store.read.Reader) and the one engine per database it shares with the writer.

Real SQLite files in tmp_path; each query's answer is checked against the frames written (pandas).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa

from service.store.engines import SQLITE_POOL_SIZE, engine_for, release, shared_engines
from service.store.read import SERIES_COLUMNS, SHIP_DETAIL_COLUMNS, Reader
from service.store.schema import MINUTE_COLUMNS, SHIP_COLUMNS, meta, utc_timestamp
from tests.unit.test_store_roundtrip import minutes_frame, open_store, ships_frame, stats_frame


def test_the_writer_and_readers_of_one_database_share_one_engine_until_the_last_gives_it_back(tmp_path):
    url = f"sqlite:///{tmp_path}/deci.sqlite"
    store = open_store(tmp_path)
    first, second = Reader.open(url), Reader.open(url)
    assert first.engine is store.sql.engine and second.engine is store.sql.engine
    assert shared_engines()[url] == [3]
    store.close()
    store.close()  # twice: still one user fewer, not two
    first.close()
    assert shared_engines()[url] == [1]
    engine = second.engine
    second.close()
    assert url not in shared_engines()
    assert engine.pool.checkedin() == 0  # disposed: no connection kept open
    with Reader.open(url) as again:
        assert again.engine is not engine  # a later user gets a new pool


def test_another_database_or_busy_timeout_gets_its_own_engine(tmp_path):
    a, b = f"sqlite:///{tmp_path}/a.sqlite", f"sqlite:///{tmp_path}/b.sqlite"
    ea, eb, ea_fast = engine_for(a), engine_for(b), engine_for(a, busy_timeout_s=0.5)
    try:
        assert len({id(ea), id(eb), id(ea_fast)}) == 3
        assert engine_for(a) is ea
        release(ea)
    finally:
        for e in (ea, eb, ea_fast):
            release(e)
    assert a not in shared_engines() and b not in shared_engines()


def test_reader_connections_are_query_only_and_the_writer_writes_through_the_same_pooled_connection(tmp_path):
    url = f"sqlite:///{tmp_path}/deci.sqlite"
    frame = minutes_frame("messina", "2026-01-05 10:00", 30)
    with open_store(tmp_path) as store, Reader.open(url) as reader:
        for k in range(3):  # sequential use: the pool hands the one connection back and forth
            with reader.connect() as conn, pytest.raises(sa.exc.OperationalError, match="readonly"):
                conn.execute(meta.insert().values(key=f"x{k}", value="1"))
            store.write(frame.iloc[k * 10:(k + 1) * 10])
            assert len(reader.minutes_page("messina", start=None, end=None, after=None, limit=100)) == (k + 1) * 10
        assert reader.engine.pool.checkedin() == 1  # one connection served both sides
        assert reader.meta("x0") is None


def test_the_pool_is_fixed_on_sqlite(tmp_path):
    with Reader.open(f"sqlite:///{tmp_path}/deci.sqlite") as reader:
        pool = reader.engine.pool
        assert isinstance(pool, sa.pool.QueuePool)
        assert pool.size() == SQLITE_POOL_SIZE and pool._max_overflow == 0


def test_minute_and_ship_queries_answer_what_was_written(tmp_path):
    url = f"sqlite:///{tmp_path}/deci.sqlite"
    minutes = minutes_frame("messina", "2026-03-28 22:00", 120, seed=3)
    other = minutes_frame("solent", "2026-03-28 23:30", 5, seed=4)
    ships = ships_frame("messina", minutes["minute"].iloc[:4], per_minute=6, seed=5)
    with open_store(tmp_path) as store, Reader.open(url) as reader:
        assert reader.has_store()
        assert reader.stored_span(["messina", "socal"])["socal"] == (None, None)
        store.write(pd.concat([minutes, other], ignore_index=True), ships)

        lo, hi = reader.stored_span(["messina"])["messina"]
        assert (utc_timestamp(lo), utc_timestamp(hi)) == (minutes["minute"].min(),
                                                                             minutes["minute"].max())
        newest = reader.newest_minutes(["messina", "solent", "socal"])
        assert utc_timestamp(newest["solent"]) == other["minute"].max() and newest["socal"] is None
        every = {a: utc_timestamp(t) for a, t in reader.newest_minute_of_every_area()}
        assert every == {"messina": minutes["minute"].max(), "solent": other["minute"].max()}

        latest = reader.latest_minute("messina")
        assert latest is not None and set(latest) == {*SERIES_COLUMNS, "coord_mode"}
        assert latest["deci"] == minutes["deci"].iloc[-1] and latest["coord_mode"] == minutes["coord_mode"].iloc[-1]
        at = minutes["minute"].iloc[7].to_pydatetime()
        assert reader.minute("messina", at)["n_ships"] == minutes["n_ships"].iloc[7]
        assert reader.minute("messina", at.replace(second=30)) is None

        page = reader.minutes_page("messina", start=minutes["minute"].iloc[10], end=minutes["minute"].iloc[50],
                                   after=minutes["minute"].iloc[19], limit=25)
        assert [r[1] for r in page] == minutes["deci"].iloc[20:45].tolist()
        streamed = list(reader.iter_minutes("messina", start=None, end=None, after=None, chunk=7, limit=100))
        assert [r[3] for r in streamed] == minutes["n_ships"].iloc[:100].tolist()
        after = reader.minutes_after("messina", minutes["minute"].iloc[-3].to_pydatetime(), limit=10)
        assert [r["ln_deci"] for r in after] == minutes["ln_deci"].iloc[-2:].tolist()

        rows = reader.minute_ships("messina", minutes["minute"].iloc[1].to_pydatetime())
        want = ships[ships["minute"] == minutes["minute"].iloc[1]].sort_values("mmsi")
        assert [r["mmsi"] for r in rows] == want["mmsi"].tolist() and set(rows[0]) == set(SHIP_DETAIL_COLUMNS)
        counts = reader.ship_counts("messina", minutes["minute"].iloc[1], minutes["minute"].iloc[3])
        in_range = ships[(ships["minute"] >= minutes["minute"].iloc[1]) & (ships["minute"] < minutes["minute"].iloc[3])]
        assert counts == (in_range["mmsi"].nunique(), len(in_range))


def test_aggregates_through_the_reader_equal_pandas_over_the_written_minutes(tmp_path):
    url = f"sqlite:///{tmp_path}/deci.sqlite"
    minutes = minutes_frame("messina", "2026-03-31 20:00", 300, seed=8)  # crosses a local month
    with open_store(tmp_path) as store, Reader.open(url) as reader:
        store.write(minutes)
        local = minutes["minute"].dt.tz_convert("Europe/Rome")
        by_month = minutes.groupby(local.dt.strftime("%Y-%m"))["ln_deci"]
        got = reader.monthly("messina")
        assert [m.month for m in got] == list(by_month.groups)
        assert [m.minutes for m in got] == by_month.size().tolist()
        assert [m.mean for m in got] == pytest.approx(by_month.mean().tolist(), rel=1e-12)
        hours = reader.hourly("messina", start_month="2026-04", end_month="2026-04")
        april = minutes[local.dt.strftime("%Y-%m") == "2026-04"]
        assert sum(h.minutes for h in hours) == len(april)
        day = reader.daily_of_dates("messina", ["2026-04-01"])["2026-04-01"]
        first = april[local[april.index].dt.strftime("%Y-%m-%d") == "2026-04-01"].groupby(
            local[april.index].dt.hour).first()
        assert [d.ln_deci for d in day] == first["ln_deci"].tolist()
        assert day == reader.daily("messina", "2026-04-01")


def test_ingest_queries_sum_the_written_counters(tmp_path):
    url = f"sqlite:///{tmp_path}/deci.sqlite"
    minutes = minutes_frame("messina", "2026-02-01 00:00", 20)
    stats = pd.concat([stats_frame("a.nmea", minutes["minute"]), stats_frame("b.nmea", minutes["minute"].iloc[:5])])
    with open_store(tmp_path) as store, Reader.open(url) as reader:
        store.write(minutes, stats=stats)
        since = minutes["minute"].iloc[4].to_pydatetime()
        recent = stats[stats["minute"] >= minutes["minute"].iloc[4]]
        want = recent.groupby("source")[["messages", "positions", "rejected"]].sum()
        got = {s: (m, p, r) for s, m, p, r in reader.ingest_totals(since)}
        assert got == {s: tuple(int(v) for v in row) for s, row in want.iterrows()}
        texts = reader.rejects_since(since)
        assert len(texts) == int((recent["rejected"] > 0).sum())
        assert sum(json.loads(t).get("bad_checksum", 0) for t in texts) == int(recent["rejected"].sum())


def test_the_store_version_queries_move_with_each_write(tmp_path):
    url = f"sqlite:///{tmp_path}/deci.sqlite"
    with open_store(tmp_path) as store, Reader.open(url) as reader:
        v0, w0 = reader.data_version(), reader.write_count()
        store.write(minutes_frame("messina", "2026-02-01 00:00", 3))
        v1, w1 = reader.data_version(), reader.write_count()
        assert v1 != v0 and int(w1 or 0) == int(w0 or 0) + 1
        assert reader.area_timezones() == {"messina": "Europe/Rome"}
        reader.close_data_version()
        assert reader.data_version() == reader.data_version()  # a new connection, steady while nothing writes


def test_the_stored_column_names_keep_one_meaning():
    # schema: the stored tables' columns (dtypes); read: what the series and the ship detail serve of them
    assert set(SERIES_COLUMNS) < set(MINUTE_COLUMNS) and "area" not in SERIES_COLUMNS
    assert set(SHIP_DETAIL_COLUMNS) == set(SHIP_COLUMNS) - {"area", "minute"}
    assert np.all([isinstance(v, str) for v in MINUTE_COLUMNS.values()])



def test_a_forked_child_makes_its_own_engine_and_leaves_the_parents_connections_alone(tmp_path, monkeypatch):
    from service.store import engines

    url = f"sqlite:///{tmp_path}/deci.sqlite"
    with open_store(tmp_path) as store:
        store.write(minutes_frame("messina", "2026-02-01 00:00", 3))
        parent_engine = store.sql.engine
        monkeypatch.setattr(engines, "_pid", -1)  # as seen from a forked child: another process made the cache
        with Reader.open(url) as reader:
            assert reader.engine is not parent_engine
            assert len(reader.minutes_page("messina", start=None, end=None, after=None, limit=10)) == 3
            assert shared_engines()[url] == [1]  # the child's own engine only
        store.write(minutes_frame("messina", "2026-02-01 00:03", 2))  # the inherited engine still works
        assert len(store.read_minutes("messina")) == 5
    assert url not in shared_engines()


def test_the_baseline_read_by_local_month_holds_the_same_minutes_across_clock_changes(tmp_path):
    """The context's history (same local hour over the baseline, plus the trend window) read by the
    (area, local_month, local_hour) index (Reader.hour_values, kept by HourHistory) and the key
    (Reader.trend_values) equals a pandas selection by the zoneinfo hour, on days around the
    October clock change and a month boundary."""
    from datetime import UTC, datetime, timedelta
    from zoneinfo import ZoneInfo

    from service.api.risk import HourHistory, local_months, minute_ms
    from service.store import Store
    from tests.api_helpers import simulated_minutes

    tz = "Europe/Rome"
    first = datetime(2026, 10, 1, tzinfo=UTC)
    frame = simulated_minutes("messina", first, first + timedelta(days=40), keep_fraction=0.9, seed=5)
    url = f"sqlite:///{tmp_path / 'b.sqlite'}"
    with Store.open(data_dir=tmp_path / "var", database_url=url, area_timezones={"messina": tz}) as store:
        store.write(frame)
        reader = Reader(store.sql.engine)
        history = HourHistory(reader)
        local = frame["minute"].dt.tz_convert(tz)
        checked = 0
        for at in [datetime(2026, 10, 25, 2, 30, tzinfo=UTC), datetime(2026, 10, 26, 0, 5, tzinfo=UTC),
                   datetime(2026, 11, 1, 0, 10, tzinfo=UTC), datetime(2026, 11, 9, 13, 0, tzinfo=UTC)]:
            start, trend_start = at - timedelta(days=28), at - timedelta(minutes=15)
            hour = at.astimezone(ZoneInfo(tz)).hour
            found = history.values("messina", hour, local_months(start, at, ZoneInfo(tz)), minute_ms(start),
                                   minute_ms(at))
            found.update((minute_ms(t), v) for t, v in reader.trend_values("messina", at, trend_start=trend_start))
            times = sorted(found)
            pick = (frame["minute"] < at) & (
                ((frame["minute"] >= start) & (local.dt.hour == hour)) | (frame["minute"] >= trend_start))
            expected = frame[pick].sort_values("minute")
            assert times == pd.DatetimeIndex(expected["minute"]).as_unit("ms").asi8.tolist()
            assert [found[t] for t in times] == [float(v) for v in expected["ln_deci"]]
            checked += len(times)
    assert checked > 4 * 27 * 50
