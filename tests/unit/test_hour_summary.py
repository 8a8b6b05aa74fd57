"""The hour summary ``hour_stats`` against the recomputation over ``minutes``, on SQLite and PostgreSQL.

Minutes go in through :class:`service.store.Store` the way the workers write them (batches, one
minute at a time, the same minutes again with other values), in several areas and across the
nights clocks change; then every aggregate read from the summary must equal the same aggregate
recomputed from the stored minutes (``source="minutes"``), and the summary's rows must equal the
rows recomputed from scratch (:func:`service.store.summary.hour_rows` of every stored minute).
"""

from __future__ import annotations

import math
import sqlite3
import tempfile
import threading
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import aggregates
from service.store import Store, schema, summary
from service.store.schema import SCHEMA_VERSION
from tests.pgserver import new_store_url, postgres_url  # noqa: F401 - fixtures

TIMEZONES = {
    "messina": "Europe/Rome",
    "socal": "America/Los_Angeles",
    "plain": "UTC",
    "troll": "Antarctica/Troll",  # back from +02 to +00 at 01:00 UTC on 2026-10-25: local 01:00-03:00 twice
}
ANCHORS = [
    pd.Timestamp("2026-10-25T00:00Z"),  # Rome falls back at 01:00 UTC: local 02:00-03:00 twice
    pd.Timestamp("2026-03-29T00:00Z"),  # Rome springs forward at 01:00 UTC: local 02:00-03:00 skipped
    pd.Timestamp("2026-11-01T08:00Z"),  # Los Angeles falls back at 09:00 UTC
    pd.Timestamp("2026-01-31T22:00Z"),  # a local month and date boundary (Rome's is at 23:00 UTC)
]
DECIS = [0.0, 0.25, 1.0, 3.5, 40.0, 1e-6]


def _frame(rows: list[tuple[str, pd.Timestamp, float, int]]) -> pd.DataFrame:
    """Minutes as the engine gives them to the store (``MINUTE_INPUT_COLUMNS``)."""
    area, minute, deci, n_ships = zip(*rows, strict=True)
    deci_a = np.asarray(deci, dtype=np.float64)
    with np.errstate(divide="ignore"):
        ln = np.where(deci_a > 0, np.log(np.where(deci_a > 0, deci_a, 1.0)), 0.0)
    ships = np.asarray(n_ships, dtype=np.int64)
    return pd.DataFrame({
        "area": list(area),
        "minute": pd.DatetimeIndex(list(minute)).tz_convert("UTC"),
        "deci": deci_a,
        "ln_deci": ln,
        "n_ships": ships,
        "n_moving": ships // 2,
        "n_no_length": 0,
        "n_no_interval": 0,
        "coord_mode": "degrees",
    })


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)


def _same(got: list[dict], want: list[dict], exact: tuple[str, ...]) -> None:
    """Rows equal: ``exact`` keys exactly, every other value to rounding."""
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.keys() == w.keys()
        for key in g:
            if key in exact:
                assert g[key] == w[key], (key, g, w)
            else:
                assert _close(float(g[key]), float(w[key])), (key, g, w)


def check_summary(url: str) -> int:
    """Every aggregate of every area from the summary equals the recomputation; returns the hours compared."""
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            stored = summary.hour_rows(pd.DataFrame(
                conn.execute(sa.select(*(schema.minutes.c[n] for n in summary._MINUTE_SOURCE))).all(),
                columns=list(summary._MINUTE_SOURCE),
            ).assign(minute=lambda f: pd.to_datetime(f["minute"], utc=True))).sort_values(list(summary.HOUR_KEY))
            stored = stored.reset_index(drop=True)
            kept = pd.DataFrame(conn.execute(sa.select(schema.hour_stats).order_by(
                *(schema.hour_stats.c[k] for k in summary.HOUR_KEY))).all(),
                columns=[c.name for c in schema.hour_stats.columns])
            assert len(kept) == len(stored)
            if len(kept):
                kept["first_minute"] = pd.to_datetime(kept["first_minute"], utc=True)
                for name in kept.columns:  # the summary's own rows: exact but for float sums
                    if name.startswith("sum_") and kept[name].dtype.kind == "f":
                        assert np.allclose(kept[name], stored[name], rtol=1e-12, atol=1e-12), name
                    else:
                        assert kept[name].tolist() == stored[name].tolist(), name
            for area in TIMEZONES:
                for scale in aggregates.SCALES:
                    _same([m.as_dict() for m in aggregates.monthly(conn, area, scale=scale)],
                          [m.as_dict() for m in aggregates.monthly(conn, area, scale=scale, source="minutes")],
                          ("month", "minutes"))
                    _same([h.as_dict() for h in aggregates.hourly(conn, area, scale=scale)],
                          [h.as_dict() for h in aggregates.hourly(conn, area, scale=scale, source="minutes")],
                          ("month", "hour", "minutes"))
                dates = sorted(set(stored.loc[stored["area"] == area, "local_date"]))
                for day in dates:
                    got = [d.as_dict() for d in aggregates.daily(conn, area, day)]
                    want = [d.as_dict() for d in aggregates.daily(conn, area, day, source="minutes")]
                    assert got == want
                if dates:
                    for point in aggregates.DAILY_POINTS:
                        _same([d.as_dict() for d in aggregates.daily_range(conn, area, dates[0], dates[-1], point)],
                              [d.as_dict() for d in aggregates.daily_range(conn, area, dates[0], dates[-1], point,
                                                                            source="minutes")],
                              ("date", "hour", "minute", "minutes") + (("n_ships", "n_moving") if point == "first"
                                                                      else ()))
        return len(kept)
    finally:
        engine.dispose()


write = st.lists(
    st.tuples(st.sampled_from(sorted(TIMEZONES)), st.integers(-200, 200), st.sampled_from(DECIS),
              st.integers(1, 40)),
    min_size=1, max_size=40,
)
"""One write: (area, minute offset from the example's anchor, deci, ships) rows, repeats allowed."""

writes = st.tuples(st.sampled_from(ANCHORS), st.lists(write, min_size=1, max_size=6))


def _store_writes(url: str, folder: Path, anchor: pd.Timestamp, batches: list) -> None:
    """Each batch as one write of the store's SQL half (the Parquet half keeps no summary)."""
    with Store.open(data_dir=folder, database_url=url, area_timezones=TIMEZONES) as store:
        for batch in batches:
            rows = _frame([(a, anchor + pd.Timedelta(minutes=k), d, n) for a, k, d, n in batch])
            store.sql.write({"minutes": store._prepare_minutes(rows)})


def _any_writes(new_store_url, case) -> None:  # noqa: F811 - fixture
    anchor, batches = case
    with tempfile.TemporaryDirectory(prefix="deci-hours-") as tmp:
        url = new_store_url(Path(tmp))
        _store_writes(url, Path(tmp), anchor, batches)
        assert check_summary(url) > 0


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=writes)
def test_summary_equals_the_recomputation_after_any_writes(new_store_url, case):  # noqa: F811 - fixture
    _any_writes(new_store_url, case)


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=writes)
def test_summary_equals_the_recomputation_after_any_writes_long(new_store_url, case):  # noqa: F811 - fixture
    _any_writes(new_store_url, case)


def test_one_minute_a_write_through_the_repeated_hour_then_a_replay(tmp_path, new_store_url):  # noqa: F811
    url = new_store_url(tmp_path)
    rng = np.random.default_rng(5)
    start = pd.Timestamp("2026-10-24T23:30Z")  # Rome: 01:30 CEST, then 02:00-03:00 twice, then 03:xx CET
    rows = [("messina", start + pd.Timedelta(minutes=i), float(rng.choice(DECIS)), int(rng.integers(1, 9)))
            for i in range(180)]
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones=TIMEZONES) as store:
        store.write(_frame(rows[:85]))
        for row in rows[85:95]:  # the live worker, a write per minute, across the second 02:00
            store.write(_frame([row]))
        store.write(_frame(rows[95:]))
        assert check_summary(url) == 3  # local hours 1, 2 (twice over), 3
        store.write(_frame(rows[40:100]))  # the same minutes again: nothing counted twice
        assert check_summary(url) == 3
        store.write(_frame([(a, m, d * 2 + 1, n + 3) for a, m, d, n in rows[::7]]))  # other values
        assert check_summary(url) == 3
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        cells = {h.hour: h for h in aggregates.hourly(conn, "messina")}
        (day,) = {d.date for d in aggregates.daily_range(conn, "messina", "2026-10-25", "2026-10-25")}
    engine.dispose()
    assert (cells[1].minutes, cells[2].minutes, cells[3].minutes) == (30, 120, 30)
    assert day == "2026-10-25"


def _as_version_4(url: str) -> None:
    """What a version-4 program left: the same tables but ``hour_stats``, version 4."""
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        conn.execute(sa.text("DROP TABLE hour_stats"))
        conn.execute(sa.text("UPDATE deci_meta SET value = '4' WHERE key = 'schema_version'"))
    engine.dispose()


def test_a_version_4_store_is_migrated_with_its_summary_filled_from_its_minutes(tmp_path, new_store_url):  # noqa: F811
    url = new_store_url(tmp_path)
    anchor = ANCHORS[0]
    rows = [(area, anchor + pd.Timedelta(minutes=k), DECIS[k % len(DECIS)], 1 + k % 11)
            for area in ("messina", "socal") for k in range(-300, 3300, 3)]  # 2,400 rows: COPY on PostgreSQL
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones=TIMEZONES) as store:
        store.write(_frame(rows))
    before = check_summary(url)
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        want = {scale: [m.as_dict() for m in aggregates.monthly(conn, "messina", scale=scale, source="minutes")]
                for scale in aggregates.SCALES}
    engine.dispose()
    _as_version_4(url)
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones=TIMEZONES) as store:
        assert store.sql.schema_version() == SCHEMA_VERSION
        assert check_summary(url) == before > 40
        store.write(_frame(rows[:50]))  # and the migrated summary is kept by later writes
        assert check_summary(url) == before
        store.write(_frame([(a, m, d + 1.0, n) for a, m, d, n in rows]))  # all again, other values (COPY)
        assert check_summary(url) == before
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        for scale, rows_want in want.items():
            got = [m.as_dict() for m in aggregates.monthly(conn, "messina", scale=scale)]
            assert [g["minutes"] for g in got] == [w["minutes"] for w in rows_want]
            assert all(g["mean_deci"] > w["mean_deci"] for g, w in zip(got, rows_want, strict=True))
    engine.dispose()


def test_a_version_3_store_gets_its_summary_too(tmp_path):
    db = tmp_path / "deci.sqlite"
    url = f"sqlite:///{db}"
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones=TIMEZONES) as store:
        store.write(_frame([("plain", ANCHORS[3] + pd.Timedelta(minutes=k), 1.0 + k, 2) for k in range(150)]))
    raw = sqlite3.connect(db)
    for name in ("alerts", "alert_events", "webhook_outbox", "hour_stats"):
        raw.execute(f"DROP TABLE {name}")
    raw.execute("UPDATE deci_meta SET value = '3' WHERE key = 'schema_version'")
    raw.commit()
    raw.close()
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones=TIMEZONES):
        pass
    assert check_summary(url) == 3  # 22:00-24:30 UTC: hours 22, 23, 0


def test_a_failed_write_leaves_the_summary_as_it_was(tmp_path):
    url = f"sqlite:///{tmp_path / 'deci.sqlite'}"
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones=TIMEZONES) as store:
        store.write(_frame([("plain", ANCHORS[3] + pd.Timedelta(minutes=k), 2.0, 3) for k in range(10)]))
        bad = _frame([("plain", ANCHORS[3] + pd.Timedelta(minutes=k), 5.0, 3) for k in range(5, 20)])
        bad.loc[3, "n_ships"] = 2**40  # outside the column: the whole write is refused
        with pytest.raises(Exception, match="n_ships"):
            store.write(bad)
    assert check_summary(url) == 1
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        (month,) = aggregates.monthly(conn, "plain", scale="linear")
    engine.dispose()
    assert month.minutes == 10 and _close(month.mean_deci, 2.0)


def test_a_two_hour_clock_change_recomputes_both_passes_of_an_hour(tmp_path):
    url = f"sqlite:///{tmp_path / 'deci.sqlite'}"
    start = ANCHORS[0] - pd.Timedelta(hours=1)  # Troll: 01:00 (+02) at 23:00 UTC; 01:00 (+00) again at 01:00 UTC
    rows = [("troll", start + pd.Timedelta(minutes=k), 1.0 + k % 5, 2) for k in range(180)]
    _store_writes(url, tmp_path, start, [[("troll", k, 1.0 + k % 5, 2) for k in range(180)],
                                         [("troll", 0, 40.0, 9)]])  # the first pass's first minute again
    assert check_summary(url) == 2  # local hours 1 and 2, each of two passes
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        cells = {h.hour: h.minutes for h in aggregates.hourly(conn, "troll")}
    engine.dispose()
    assert cells == {1: 120, 2: 60} and len(rows) == 180


def test_rebuild_matches_what_the_writes_kept(tmp_path):
    url = f"sqlite:///{tmp_path / 'deci.sqlite'}"
    _store_writes(url, tmp_path, ANCHORS[1], [[("messina", k, DECIS[k % 6], 4) for k in range(-100, 100, 2)],
                                             [("messina", k, 0.5, 5) for k in range(-50, 150, 3)]])
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        kept = conn.execute(sa.select(schema.hour_stats.c.local_hour, schema.hour_stats.c.minutes)
                            .order_by(schema.hour_stats.c.local_date, schema.hour_stats.c.local_hour)).all()
        conn.execute(schema.hour_stats.delete())
        assert summary.rebuild(conn) == len(kept)
        again = conn.execute(sa.select(schema.hour_stats.c.local_hour, schema.hour_stats.c.minutes)
                             .order_by(schema.hour_stats.c.local_date, schema.hour_stats.c.local_hour)).all()
    engine.dispose()
    assert kept == again and 2 not in {h for h, _ in kept}  # Rome's 02:xx does not exist that night
    assert check_summary(url) == len(kept)


def test_times_read_back_utc(tmp_path):
    url = f"sqlite:///{tmp_path / 'deci.sqlite'}"
    _store_writes(url, tmp_path, ANCHORS[0], [[("messina", 0, 1.0, 2)]])
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        (first,) = aggregates.daily(conn, "messina", "2026-10-25")
    engine.dispose()
    assert first.minute == datetime(2026, 10, 25, tzinfo=UTC)


def test_two_writers_of_the_same_minutes_at_once_count_each_minute_once(tmp_path, new_store_url):  # noqa: F811
    url = new_store_url(tmp_path)
    rows = [("messina", ANCHORS[0] + pd.Timedelta(minutes=k), DECIS[k % len(DECIS)], 2) for k in range(90)]
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones=TIMEZONES) as store:
        frames = [store._prepare_minutes(_frame([row])) for row in rows]
        errors: list[BaseException] = []

        def writer(part: list[pd.DataFrame]) -> None:
            try:
                for f in part:
                    store.sql.write({"minutes": f})
            except BaseException as exc:  # reported below
                errors.append(exc)

        threads = [threading.Thread(target=writer, args=(frames,)) for _ in range(2)]
        threads += [threading.Thread(target=writer, args=(frames[::-1],))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not errors and not any(t.is_alive() for t in threads)
    assert check_summary(url) == 1  # 00:00-01:30 UTC: Rome's 02:00-03:00 CEST, then 02:00-02:30 CET
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        (cell,) = aggregates.hourly(conn, "messina")
    engine.dispose()
    assert cell.minutes == 90


@pytest.mark.postgres
def test_a_second_writer_of_the_same_new_minute_waits_for_the_first(tmp_path, postgres_url):  # noqa: F811
    """The race READ COMMITTED allows: B writes a minute while A, which found it new, has not committed."""
    from tests.pgserver import create_database

    url = create_database(postgres_url)
    row = ("messina", ANCHORS[0], 1.0, 2)
    with Store.open(data_dir=tmp_path, database_url=url, area_timezones=TIMEZONES) as store:
        a_frame = store._prepare_minutes(_frame([row]))
        b_frame = store._prepare_minutes(_frame([(*row[:2], 3.0, 5)]))
        sql, columns = store.sql._upserts["minutes"]
        done = threading.Event()

        def second() -> None:
            store.sql.write({"minutes": b_frame})
            done.set()

        with store.sql._writer() as conn, conn.begin():  # writer A, step by step as SqlStore.write does
            hours = summary.plan(conn, a_frame)
            b = threading.Thread(target=second)
            b.start()
            waited = not done.wait(1.0)  # B must wait for A's lock on the area
            for rows in store.sql._row_batches(schema.minutes, a_frame, columns):
                conn.exec_driver_sql(sql, rows)
            summary.apply(conn, hours)
        b.join(timeout=60)
        assert waited and done.is_set()
    assert check_summary(url) == 1
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        (cell,) = aggregates.hourly(conn, "messina", scale="linear")
    engine.dispose()
    assert cell.minutes == 1 and cell.mean_deci == 3.0  # B's value, written last
