"""Per-ship rows in SQL for a recent window only (``store.sql_ships_days``), all of them in Parquet.

Two stores get the same writes: one keeps every ship row in SQL, the other a short window. What
SQL holds is counted with the driver (not the store's reader); every read of ships (the store's,
the API reader's, the snapshot route, the report's counts) must answer the same on both, on
SQLite and on a real PostgreSQL server.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa

from service.api.app import create_app
from service.compute import compute_minutes
from service.reports import read_store_rows
from service.settings import load_settings
from service.store import Store
from service.store.read import SHIP_DETAIL_COLUMNS, Reader
from service.store.schema import MINUTE_COLUMNS, MINUTE_INPUT_COLUMNS, SHIP_COLUMNS
from service.store.sql import COPY_MIN_ROWS
from tests.api_helpers import TestClient
from tests.config_files import MESSINA_BBOX
from tests.pgserver import BACKENDS, create_database, postgres_url  # noqa: F401
from tests.unit.test_store_roundtrip import (
    TIMEZONES,
    assert_same_rows,
    expected_local,
    minutes_frame,
    ships_frame,
)

DAY = pd.Timedelta(days=1)
START = pd.Timestamp("2026-03-01", tz="UTC")
STEP_MIN = 60  # one minute an hour: 3 days are 72 minutes
PER_MINUTE = 5


def _url(backend: str, folder, request) -> str:
    if backend == "sqlite":
        return f"sqlite:///{folder}/deci.sqlite"
    return create_database(request.getfixturevalue("postgres_url"))


@pytest.fixture(params=BACKENDS)
def backend(request):
    return request.param


def _open(folder, url: str, days: float | None) -> Store:
    return Store.open(data_dir=folder, database_url=url, area_timezones=TIMEZONES, sql_ships_days=days)


def _sql_ship_minutes(url: str, area: str) -> list[pd.Timestamp]:
    """The distinct minutes of ``area`` in SQL's ``ships``, read with plain SQL."""
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(sa.text("SELECT DISTINCT minute FROM ships WHERE area = :a"), {"a": area}).all()
    finally:
        engine.dispose()
    return sorted(pd.Timestamp(r[0]).tz_localize("UTC") if pd.Timestamp(r[0]).tzinfo is None
                  else pd.Timestamp(r[0]).tz_convert("UTC") for r in rows)


def _days(n_days: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    mins = minutes_frame("messina", str(START), n_days * 24, step_min=STEP_MIN, seed=3)
    return mins, ships_frame("messina", mins["minute"], PER_MINUTE, seed=4)


@pytest.fixture
def pair(tmp_path, request, backend):
    """``(full, windowed, urls, minutes, ships)``: 3 days written a day at a time to both stores."""
    mins, ships = _days(3)
    stores, urls = [], []
    for name, days in (("full", None), ("window", 1.0)):
        folder = tmp_path / name
        url = _url(backend, folder, request)
        store = _open(folder, url, days)
        for d in range(3):
            lo, hi = START + d * DAY, START + (d + 1) * DAY
            day_min = mins[(mins["minute"] >= lo) & (mins["minute"] < hi)]
            day_ships = ships[(ships["minute"] >= lo) & (ships["minute"] < hi)]
            store.write(day_min, day_ships)
        stores.append(store)
        urls.append(url)
    yield stores[0], stores[1], urls, mins, ships
    for s in stores:
        s.close()


def test_sql_keeps_the_window_parquet_everything_and_reads_do_not_tell_them_apart(pair):
    full, windowed, (full_url, win_url), mins, ships = pair
    newest = ships["minute"].max()
    want_sql = sorted(m for m in ships["minute"].unique() if m > newest - DAY)  # less than a day before the newest
    assert len(want_sql) == 24
    assert _sql_ship_minutes(win_url, "messina") == want_sql  # older rows pruned by the later writes
    assert len(_sql_ship_minutes(full_url, "messina")) == 72
    pd.testing.assert_frame_equal(windowed.read_ships("messina", start=START, source="parquet"),
                                  full.read_ships("messina", start=START, source="parquet"))
    old = ships["minute"].iloc[0]
    for kw in ({"minute": old}, {"minute": newest}, {"start": START}, {},
               {"start": START + pd.Timedelta(hours=20), "end": START + pd.Timedelta(hours=60)},
               {"start": newest - pd.Timedelta(hours=3)}, {"end": START + DAY}):
        got = windowed.read_ships("messina", **kw)
        pd.testing.assert_frame_equal(got, full.read_ships("messina", **kw))
    everything = windowed.read_ships("messina")
    assert len(everything) == len(ships)  # the independent count: every row written, once
    assert set(zip(everything["minute"], everything["mmsi"], strict=True)) == set(
        zip(ships["minute"], ships["mmsi"], strict=True))


def test_the_api_reader_answers_old_minutes_and_counts_from_parquet_the_same(pair, tmp_path):
    full, windowed, (full_url, win_url), mins, ships = pair
    readers = [Reader.open(u, parquet_root=tmp_path / name / "parquet")
               for u, name in ((full_url, "full"), (win_url, "window"))]
    try:
        for minute in (ships["minute"].iloc[0], ships["minute"].iloc[len(ships) // 2], ships["minute"].max()):
            a, b = (r.minute_ships("messina", minute.to_pydatetime()) for r in readers)
            assert a == b  # NULLs as None on both (no NaN), infinities as they are
            assert not any(isinstance(v, float) and math.isnan(v) for row in b for v in row.values())
            assert [row["mmsi"] for row in b] == sorted(ships.loc[ships["minute"] == minute, "mmsi"].tolist())
            assert set(b[0]) == set(SHIP_DETAIL_COLUMNS)
        for lo, hi in ((START, START + 3 * DAY), (START + pd.Timedelta(hours=30), START + 3 * DAY),
                       (START, START + pd.Timedelta(hours=5))):
            in_range = ships[(ships["minute"] >= lo) & (ships["minute"] < hi)]
            want = (len(set(in_range["mmsi"].tolist())), len(in_range))  # a plain count of the frame written
            for r in readers:
                assert r.ship_counts("messina", lo.to_pydatetime(), hi.to_pydatetime()) == want
    finally:
        for r in readers:
            r.close()
    sql_only = Reader.open(win_url)  # without the Parquet dataset: SQL's window only
    try:
        assert sql_only.minute_ships("messina", ships["minute"].iloc[0].to_pydatetime()) == []
    finally:
        sql_only.close()


def test_a_window_of_zero_keeps_no_ship_in_sql_and_a_backfill_end_keeps_old_months_out(tmp_path, request, backend):
    mins, ships = _days(3)
    url = _url(backend, tmp_path / "zero", request)
    with _open(tmp_path / "zero", url, 0) as store:
        store.write(mins, ships)
        assert _sql_ship_minutes(url, "messina") == []
        pd.testing.assert_frame_equal(store.read_ships("messina"), store.read_ships("messina", source="parquet"))
        assert len(store.read_ships("messina")) == len(ships)
    url = _url(backend, tmp_path / "planned", request)
    with _open(tmp_path / "planned", url, 1.0) as store:
        last = START + 10 * DAY - pd.Timedelta(minutes=1)
        store.expect_until(last)  # a run that will reach day 10: days 1-3 are older than its window
        store.write(mins, ships)
        assert _sql_ship_minutes(url, "messina") == []
        assert len(store.read_ships("messina", start=START)) == len(ships)
        store.expect_until(None)
        late = ships_frame("messina", pd.Series([last]), PER_MINUTE, seed=9)
        store.write(minutes_frame("messina", str(last), 1), late)
        assert _sql_ship_minutes(url, "messina") == [last]
        store.write(mins.iloc[:2], ships.iloc[: 2 * PER_MINUTE])  # an old rewrite stays out of SQL
        assert _sql_ship_minutes(url, "messina") == [last]


def test_a_bad_window_is_refused_by_the_settings():
    with pytest.raises(Exception, match="sql_ships_days"):
        load_settings().with_overrides(store={"sql_ships_days": -1})


# --------------------------------------------------------------------------- the snapshot route


def _engine_rows(n_minutes: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Minutes and ships computed by the engine: a cluster and scattered ships, every 2 hours."""
    snaps = []
    for i in range(n_minutes):
        minute = START + pd.Timedelta(hours=2 * i)
        rng = np.random.default_rng(i)
        n = 9
        lon = 15.60 + np.concatenate([rng.random(3) * 0.002, rng.random(n - 3) * 0.1])
        lat = 38.15 + np.concatenate([rng.random(3) * 0.002, rng.random(n - 3) * 0.1])
        sog = rng.random(n) * 15 + 0.5
        sog[-1] = 0.0
        snaps.append(pd.DataFrame({
            "area": "messina", "minute": minute, "mmsi": 247_000_000 + np.arange(n, dtype=np.int64) * 7,
            "lon": lon, "lat": lat, "x_deg": lon, "y_deg": lat, "sog_knots": sog, "ship_class": "A",
            "length_m": rng.integers(20, 300, n).astype(float), "interval_s": 10.0, "d_min_deg": 0.0001,
            "radius_deg": np.where(sog > 0, 0.004 + rng.random(n) * 0.02, 0.0),
        }))
    return compute_minutes(pd.concat(snaps, ignore_index=True), {"messina": "degrees"})


def test_the_snapshot_route_answers_a_minute_older_than_the_window_as_with_a_full_window(tmp_path, request, backend):
    mins, ships = _engine_rows(36)  # 3 days
    bodies = {}
    for name, days in (("full", None), ("window", 0.5)):
        folder = tmp_path / name
        url = _url(backend, folder, request)
        with _open(folder, url, days) as store:
            for i in range(0, len(mins), 6):  # half a day per write: the window moves and prunes
                part = mins.iloc[i:i + 6]
                store.write(part[list(MINUTE_INPUT_COLUMNS)], ships[ships["minute"].isin(part["minute"])])
        if days is not None:
            held = _sql_ship_minutes(url, "messina")
            assert held and min(held) > mins["minute"].iloc[0] + DAY  # the first days are Parquet only
        settings = load_settings().with_overrides(
            store={"database_url": url, "data_dir": str(folder)},
            areas=[{"name": "messina", "bbox": MESSINA_BBOX, "timezone": TIMEZONES["messina"]}],
        )
        with TestClient(create_app(settings), client=("127.0.0.1", 40000)) as client:
            bodies[name] = [
                client.get(f"/api/v1/areas/messina/minutes/{m.isoformat().replace('+', '%2B')}").json()
                for m in (mins["minute"].iloc[0], mins["minute"].iloc[10], mins["minute"].iloc[-1])
            ]
            bodies[name].append(client.get("/api/v1/areas/messina/live", params={"ships": "true"}).json()["ships"])
        counts = read_store_rows(settings, "messina", START.to_pydatetime(), (START + 3 * DAY).to_pydatetime())
        bodies[name].append(counts["ships"].to_dict("records"))
    assert bodies["window"] == bodies["full"]
    assert bodies["window"][-1] == [{"n_distinct": ships["mmsi"].nunique(), "rows": len(ships)}]  # the report's counts
    first = bodies["window"][0]
    want = ships[ships["minute"] == mins["minute"].iloc[0]]
    assert sorted(f["properties"]["mmsi"] for f in first["ships"]["features"]) == sorted(want["mmsi"].tolist())
    assert math.isclose(sum(f["properties"]["share"] for f in first["ships"]["features"]), 1.0, rel_tol=1e-12)


# --------------------------------------------------------------------------- bulk writes


def test_bulk_writes_round_trip_exactly_and_the_last_row_of_a_key_wins(tmp_path, request, backend):
    """Frames above COPY_MIN_ROWS (PostgreSQL's COPY path; SQLite's executemany): NaN, None, inf, the
    largest MMSI and repeated keys come back as written, the later of two rows of a key kept."""
    mins = minutes_frame("messina", "2026-03-01", COPY_MIN_ROWS + 500, seed=11)
    ships = ships_frame("messina", mins["minute"].iloc[:600], PER_MINUTE, seed=12)
    assert len(ships) >= COPY_MIN_ROWS
    again = ships.iloc[::3].copy()
    again["deci"] = again["deci"] + 1.0
    again["ship_class"] = None
    both = pd.concat([ships, again], ignore_index=True)  # a key twice in one frame: the later wins
    url = _url(backend, tmp_path, request)
    with _open(tmp_path, url, None) as store:
        store.write(mins, both)
        assert_same_rows(store.read_ships("messina"), both, SHIP_COLUMNS, ["minute", "mmsi"])
        assert_same_rows(store.read_minutes("messina"), expected_local(mins), MINUTE_COLUMNS, ["minute"])
        changed = mins.copy()
        changed["deci"] = changed["deci"] * 2
        store.write(changed, ships)  # an upsert over stored rows
        assert_same_rows(store.read_minutes("messina"), expected_local(changed), MINUTE_COLUMNS, ["minute"])
        assert_same_rows(store.read_ships("messina"), ships, SHIP_COLUMNS, ["minute", "mmsi"])
        pd.testing.assert_frame_equal(store.read_ships("messina"), store.read_ships("messina", source="parquet"))
