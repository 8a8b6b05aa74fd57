"""Every column type through both backends of the store and back, NaN and nulls included.

The frame builders here (``minutes_frame``, ``ships_frame``, ``stats_frame``)
are also used by the other store tests.
"""

from __future__ import annotations

import json
import tempfile
from datetime import UTC, datetime
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ingest.errors import InputError
from service.store import Store
from service.store.schema import MINUTE_COLUMNS, SHIP_COLUMNS, STATS_COLUMNS

TIMEZONES = {
    "messina": "Europe/Rome",
    "solent": "Europe/London",
    "socal": "America/Los_Angeles",
    "utc": "UTC",
}
BIG_MMSI = 2**63 - 1


def minutes_frame(
    area: str, start: str, n: int, *, seed: int = 0, step_min: int = 1
) -> pd.DataFrame:
    """``n`` per-minute results of ``area`` from ``start`` (UTC), every ``step_min`` minutes."""
    rng = np.random.default_rng(seed)
    deci = rng.uniform(0.0, 50.0, n)
    deci[::7] = 0.0
    with np.errstate(divide="ignore"):
        ln = np.where(deci > 0, np.log(np.where(deci > 0, deci, 1.0)), 0.0)
    n_ships = rng.integers(1, 40, n)
    return pd.DataFrame(
        {
            "area": area,
            "minute": pd.date_range(start, periods=n, freq=f"{step_min}min", tz="UTC"),
            "deci": deci,
            "ln_deci": ln,
            "n_ships": n_ships.astype(np.int64),
            "n_moving": (n_ships // 2).astype(np.int64),
            "n_no_length": (n_ships // 3).astype(np.int64),
            "n_no_interval": (n_ships // 5).astype(np.int64),
            "coord_mode": np.where(np.arange(n) % 2 == 0, "degrees", "local").astype(object),
        }
    )


def ships_frame(area: str, minutes: pd.Series, per_minute: int, *, seed: int = 0) -> pd.DataFrame:
    """``per_minute`` ships in each of ``minutes``, with NaN, nulls, infinities and big MMSIs."""
    rng = np.random.default_rng(seed)
    minute = pd.DatetimeIndex(minutes).tz_convert("UTC").repeat(per_minute)
    n = len(minute)
    mmsi = np.tile(np.arange(per_minute, dtype=np.int64) + 200_000_000, len(minutes))
    mmsi[::per_minute] = BIG_MMSI  # the largest int64 in the first slot of every minute

    def with_gaps(values: np.ndarray, every: int) -> np.ndarray:
        out = values.copy()
        out[::every] = np.nan
        return out

    radius = rng.uniform(0, 0.01, n)
    radius[1::5] = np.inf
    radius[2::5] = 0.0
    entropy = rng.normal(0, 3, n)
    entropy[3::11] = -np.inf
    ship_class = np.array(["A", "B", None], dtype=object)[np.arange(n) % 3]
    return pd.DataFrame(
        {
            "area": area,
            "minute": minute,
            "mmsi": mmsi,
            "lon": rng.uniform(-180, 180, n),
            "lat": rng.uniform(-90, 90, n),
            "x_deg": rng.uniform(-1, 1, n),
            "y_deg": rng.uniform(-1, 1, n),
            "sog_knots": with_gaps(rng.uniform(0, 30, n), 4),
            "ship_class": ship_class,
            "length_m": with_gaps(rng.uniform(5, 300, n), 3),
            "interval_s": with_gaps(rng.uniform(2, 180, n), 5),
            "d_min_deg": with_gaps(rng.uniform(0, 0.1, n), 6),
            "radius_deg": radius,
            "k": rng.integers(0, 30, n).astype(np.int64),
            "entropy": entropy,
            "deci": rng.uniform(0, 1e6, n),
        }
    )


def stats_frame(source: str, minutes: pd.Series) -> pd.DataFrame:
    n = len(minutes)
    i = np.arange(n, dtype=np.int64)
    return pd.DataFrame(
        {
            "source": source,
            "minute": pd.DatetimeIndex(minutes),
            "messages": i * 10,
            "positions": i * 7,
            "statics": i,
            "duplicates": i % 3,
            "late": i % 2,
            "rejected": i % 5,
            "rejects_json": [{"bad_checksum": int(k % 5)} if k % 5 else {} for k in i],
            "warnings_json": [{"heading_out_of_range": int(k % 3)} if k % 3 else {} for k in i],
        }
    )


def expected_local(frame: pd.DataFrame) -> pd.DataFrame:
    """local_month/date/hour computed row by row with zoneinfo (independent of the store's vectorised form)."""
    months, dates, hours = [], [], []
    for area, minute in zip(frame["area"], frame["minute"], strict=True):
        local = minute.to_pydatetime().astimezone(ZoneInfo(TIMEZONES[area]))
        months.append(f"{local.year:04d}-{local.month:02d}")
        dates.append(f"{local.year:04d}-{local.month:02d}-{local.day:02d}")
        hours.append(local.hour)
    out = frame.copy()
    out["local_month"] = pd.Series(months, dtype=object, index=frame.index)
    out["local_date"] = pd.Series(dates, dtype=object, index=frame.index)
    out["local_hour"] = pd.Series(hours, dtype=np.int64, index=frame.index)
    return out


def assert_same_rows(
    got: pd.DataFrame, want: pd.DataFrame, columns: dict[str, str], key: list[str]
) -> None:
    """Equal rows (sorted by key) with the stored dtypes; NaN equals NaN, None equals None."""
    want = (
        want.sort_values(key, kind="stable")
        .drop_duplicates(key, keep="last")
        .reset_index(drop=True)
    )
    want = want[list(columns)].astype(columns)
    for name, dtype in columns.items():
        if dtype == "object":
            want[name] = want[name].where(want[name].notna(), None)
    assert list(got.columns) == list(columns)
    assert dict(got.dtypes.astype(str)) == {
        k: (v if v != "object" else "object") for k, v in columns.items()
    }
    pd.testing.assert_frame_equal(got.reset_index(drop=True), want, check_exact=True)


def open_store(tmp, url: str | None = None, **kw) -> Store:
    return Store.open(
        data_dir=tmp,
        database_url=url or f"sqlite:///{tmp}/deci.sqlite",
        area_timezones=TIMEZONES,
        **kw,
    )


@pytest.fixture
def store(tmp_path):
    with open_store(tmp_path) as s:
        yield s


SOURCES = ["sql", "parquet"]


@pytest.mark.parametrize("source", SOURCES)
def test_minutes_round_trip_with_local_time_across_dst(store, source):
    # 2018-03-25 is the spring-forward day in Rome and London; two areas, two UTC days.
    frame = pd.concat(
        [
            minutes_frame("messina", "2018-03-24 22:30", 240, seed=1),
            minutes_frame("socal", "2018-03-24 23:00", 90),
        ],
        ignore_index=True,
    )
    store.write(frame)
    for area in ("messina", "socal"):
        got = store.read_minutes(area, source=source)
        want = expected_local(frame[frame["area"] == area])
        assert_same_rows(got, want, MINUTE_COLUMNS, ["minute"])
    rome = store.read_minutes("messina", source=source).set_index("minute")["local_hour"]
    # 01:00 UTC is 03:00 in Rome on the day the clocks go forward (02:00 local never happens)
    assert rome[pd.Timestamp("2018-03-25 00:59", tz="UTC")] == 1
    assert rome[pd.Timestamp("2018-03-25 01:00", tz="UTC")] == 3


@pytest.mark.parametrize("source", SOURCES)
def test_ships_round_trip_nan_null_inf_big_mmsi(store, source):
    mins = minutes_frame("messina", "2018-01-31 23:58", 4)
    ships = ships_frame("messina", mins["minute"], 9, seed=3)
    store.write(mins, ships)
    got = store.read_ships("messina", start=mins["minute"].iloc[0], end=None, source=source)
    assert_same_rows(got, ships, SHIP_COLUMNS, ["minute", "mmsi"])
    assert got["mmsi"].max() == BIG_MMSI
    assert np.isposinf(got["radius_deg"]).sum() == np.isposinf(ships["radius_deg"]).sum() > 0
    assert np.isneginf(got["entropy"]).sum() == np.isneginf(ships["entropy"]).sum() > 0
    assert got["sog_knots"].isna().sum() == ships["sog_knots"].isna().sum() > 0
    assert sum(v is None for v in got["ship_class"]) == int(ships["ship_class"].isna().sum()) > 0
    one = store.read_ships("messina", mins["minute"].iloc[2], source=source)
    assert len(one) == 9 and (one["minute"] == mins["minute"].iloc[2]).all()


def test_stats_round_trip_with_reject_counts(store):
    mins = minutes_frame("messina", "2018-01-01", 5)
    stats = stats_frame("file:a.nmea", mins["minute"])
    store.write(mins, stats=stats)
    got = store.read_stats("file:a.nmea")
    want = stats.assign(rejects_json=[json.dumps(d, sort_keys=True) for d in stats["rejects_json"]],
                        warnings_json=[json.dumps(d, sort_keys=True) for d in stats["warnings_json"]])
    assert_same_rows(got, want, STATS_COLUMNS, ["minute"])
    assert json.loads(got["rejects_json"].iloc[1]) == {"bad_checksum": 1}
    assert json.loads(got["warnings_json"].iloc[2]) == {"heading_out_of_range": 2}


def test_stats_without_warnings_json_are_stored_with_no_field_warnings(store):
    mins = minutes_frame("messina", "2018-01-01", 3)
    store.write(mins, stats=stats_frame("file:b.nmea", mins["minute"]).drop(columns="warnings_json"))
    assert store.read_stats("file:b.nmea")["warnings_json"].tolist() == ["{}"] * 3
    assert store.read_stats("other").empty


def test_sql_equals_parquet_after_overlapping_writes(store):
    first = minutes_frame("messina", "2018-05-31 20:00", 600, seed=1)
    second = minutes_frame(
        "messina", "2018-05-31 23:00", 600, seed=2
    )  # overlaps 420 minutes, crosses month
    store.write(first, ships_frame("messina", first["minute"], 3, seed=1))
    store.write(second, ships_frame("messina", second["minute"], 3, seed=2))
    sql, pq = store.read_minutes("messina"), store.read_minutes("messina", source="parquet")
    pd.testing.assert_frame_equal(sql, pq)
    assert len(sql) == 780
    later = second.set_index("minute")["deci"]
    assert (sql.set_index("minute").loc[later.index, "deci"] == later).all()
    pd.testing.assert_frame_equal(
        store.read_ships("messina", start=first["minute"].iloc[0]),
        store.read_ships("messina", start=first["minute"].iloc[0], source="parquet"),
    )


def test_read_minutes_bounds_are_half_open(store):
    frame = minutes_frame("messina", "2018-01-01", 120)
    store.write(frame)
    start = datetime(2018, 1, 1, 0, 30, tzinfo=UTC)
    end = datetime(2018, 1, 1, 1, 0, tzinfo=UTC)
    for source in SOURCES:
        got = store.read_minutes("messina", start, end, source=source)
        assert len(got) == 30
        assert got["minute"].iloc[0] == pd.Timestamp(start) and got["minute"].iloc[
            -1
        ] < pd.Timestamp(end)


def test_nan_in_a_required_column_is_refused_and_nothing_written(store):
    frame = minutes_frame("messina", "2018-01-01", 10)
    frame.loc[4, "deci"] = np.nan
    with pytest.raises(InputError, match=r"minutes\.deci: 1 row"):
        store.write(frame)
    assert store.read_minutes("messina").empty
    assert store.read_minutes("messina", source="parquet").empty


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: f.assign(area="Messina!"), "invalid area name"),
        (lambda f: f.assign(area="nowhere"), "no time zone configured for nowhere"),
        (lambda f: f.drop(columns="n_moving"), "missing columns n_moving"),
        (
            lambda f: f.assign(minute=f["minute"].dt.tz_localize(None)),
            r"minutes\.minute: cannot be stored",
        ),
        (lambda f: f.assign(n_ships=f["n_ships"] + 0.5), r"minutes\.n_ships: cannot be stored"),
    ],
)
def test_bad_minutes_frames_are_refused_with_the_column_named(store, change, message):
    with pytest.raises(InputError, match=message):
        store.write(change(minutes_frame("messina", "2018-01-01", 3)))


def test_integers_outside_their_column_range_are_refused(store):
    mins = minutes_frame("messina", "2018-01-01", 2)
    ships = ships_frame("messina", mins["minute"], 2)
    ships.loc[1, "k"] = 2**31  # k is an INTEGER (32-bit) column
    with pytest.raises(InputError, match=r"ships\.k: 1 row\(s\) outside"):
        store.write(mins, ships)
    with pytest.raises(InputError, match=r"minutes\.n_ships"):
        store.write(mins.assign(n_ships=-(2**40)))
    assert store.read_minutes("messina").empty


def test_write_ships_false_keeps_ships_out_of_both_backends(tmp_path):
    with open_store(tmp_path, write_ships=False) as s:
        mins = minutes_frame("messina", "2018-01-01", 3)
        s.write(mins, ships_frame("messina", mins["minute"], 2))
        assert len(s.read_minutes("messina")) == 3
        assert s.read_ships("messina", start=mins["minute"].iloc[0]).empty
        assert s.read_ships("messina", start=mins["minute"].iloc[0], source="parquet").empty


def test_checkpoints_round_trip_and_replace(store):
    assert store.get_checkpoint("fp1", "messina") == (None, {})
    rome = datetime(2018, 2, 1, 1, 0, tzinfo=ZoneInfo("Europe/Rome"))
    store.set_checkpoint("fp1", "backfill", "messina", rome, {"months": ["2018-01"], "rows": 44640})
    at, state = store.get_checkpoint("fp1", "messina")
    assert at == datetime(2018, 2, 1, 0, 0, tzinfo=UTC) and at.tzinfo is not None
    assert state == {"months": ["2018-01"], "rows": 44640}
    store.set_checkpoint(
        "fp1",
        "backfill",
        "messina",
        datetime(2018, 3, 1, tzinfo=UTC),
        {"months": ["2018-01", "2018-02"]},
    )
    assert store.get_checkpoint("fp1", "messina")[1] == {"months": ["2018-01", "2018-02"]}
    assert store.get_checkpoint("fp1", "solent") == (None, {})
    with pytest.raises(InputError, match="kind"):
        store.set_checkpoint("fp1", "weekly", "messina", None, {})


# ---------------------------------------------------------------- property test

_finite = st.floats(allow_nan=False, allow_infinity=True, width=64)
_maybe = st.floats(allow_nan=True, allow_infinity=True, width=64)
SHIP_ROW = st.fixed_dictionaries(
    {
        "area": st.sampled_from(["messina", "socal"]),
        "minute_index": st.integers(0, 60 * 24 * 62),  # two months of minutes
        "mmsi": st.integers(-(2**63), 2**63 - 1),
        "lon": _finite,
        "lat": _finite,
        "x_deg": _finite,
        "y_deg": _finite,
        "sog_knots": _maybe,
        "ship_class": st.sampled_from([None, "A", "B"]),
        "length_m": _maybe,
        "interval_s": _maybe,
        "d_min_deg": _maybe,
        "radius_deg": _finite,
        "k": st.integers(-(2**31), 2**31 - 1),  # an INTEGER column
        "entropy": _finite,
        "deci": _finite,
    }
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.lists(SHIP_ROW, min_size=1, max_size=25))
def test_property_any_ship_rows_round_trip_identically_through_both_backends(rows):
    frame = pd.DataFrame(rows)
    frame["minute"] = pd.Timestamp("2017-12-31 23:00", tz="UTC") + pd.to_timedelta(
        frame.pop("minute_index"), unit="min"
    )
    frame = frame[list(SHIP_COLUMNS)]
    with tempfile.TemporaryDirectory() as tmp, open_store(tmp) as s:
        s.write(minutes_frame("messina", "2018-01-01", 1), frame)
        for area in ("messina", "socal"):
            want = frame[frame["area"] == area]
            for source in SOURCES:
                got = s.read_ships(area, start=pd.Timestamp("2017-01-01", tz="UTC"), source=source)
                assert_same_rows(got, want, SHIP_COLUMNS, ["minute", "mmsi"])


def test_a_driver_error_in_the_bulk_insert_is_a_store_error_and_the_next_write_works(tmp_path):
    """The bulk path runs the driver's executemany: its errors reach the caller as the store's own."""
    import sqlite3

    import sqlalchemy as sa

    from ingest.errors import StoreError

    frame = minutes_frame("messina", "2018-01-01", 3)
    with open_store(tmp_path) as s:
        s.write(frame.iloc[:1], ships_frame("messina", frame["minute"].iloc[:1], 2))
        engine = sa.create_engine(f"sqlite:///{tmp_path}/deci.sqlite")
        with engine.begin() as conn:  # SQLite fails the next ship insert (an operational error, as a fault)
            conn.exec_driver_sql("CREATE TRIGGER refuse BEFORE INSERT ON ships BEGIN "
                                 "SELECT deci_no_such_function(); END")
        with pytest.raises(StoreError) as caught:
            s.write(frame.iloc[1:2], ships_frame("messina", frame["minute"].iloc[1:2], 2))
        assert not isinstance(caught.value, sqlite3.Error) and "deci_no_such_function" in str(caught.value)
        assert len(s.read_minutes("messina")) == 1  # the transaction left nothing behind
        with engine.begin() as conn:
            conn.exec_driver_sql("DROP TRIGGER refuse")
        engine.dispose()
        s.write(frame.iloc[1:], ships_frame("messina", frame["minute"].iloc[1:], 2))
        assert len(s.read_minutes("messina")) == 3 and len(s.read_ships("messina")) == 6
