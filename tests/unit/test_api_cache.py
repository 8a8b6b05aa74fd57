"""Cached responses follow the store: a write by another connection is seen by the next request."""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta

import pytest

from service.api.app import create_app
from service.settings import load_settings
from tests.api_helpers import TestClient, create_store, insert_minutes, simulated_minutes

AREA = "messina"
TZ = {AREA: "Europe/Rome"}
T0 = datetime(2026, 5, 10, 8, 0, tzinfo=UTC)


@pytest.fixture
def setup(tmp_path):
    url = f"sqlite:///{tmp_path / 'c.sqlite'}"
    engine = create_store(url)
    insert_minutes(engine, simulated_minutes(AREA, T0, T0 + timedelta(hours=2), keep_fraction=1.0), TZ)
    settings = load_settings().with_overrides(store={"database_url": url})
    with TestClient(create_app(settings), client=("127.0.0.1", 1)) as client:
        yield client, engine
    engine.dispose()


def test_every_cached_view_sees_a_later_write(setup):
    client, engine = setup
    base = f"/api/v1/areas/{AREA}"
    paths = [f"{base}/monthly", f"{base}/hourly", f"{base}/daily?date=2026-05-10", f"{base}/live", "/api/v1/areas",
             f"{base}/minutes?start=2026-05-10T08:00:00Z"]
    before = {p: client.get(p).json() for p in paths}
    again = {p: client.get(p).json() for p in paths if "/live" not in p}  # served from the cache
    assert again == {p: v for p, v in before.items() if "/live" not in p}
    new = simulated_minutes(AREA, T0 + timedelta(hours=3), T0 + timedelta(hours=3, minutes=1), keep_fraction=1.0,
                            seed=99)
    new["deci"], new["ln_deci"] = 50.0, 3.912023005428146  # above every simulated value
    insert_minutes(engine, new, TZ)
    after = {p: client.get(p).json() for p in paths}
    assert after[f"{base}/monthly"]["items"][0]["minutes"] == before[f"{base}/monthly"]["items"][0]["minutes"] + 1
    assert after[f"{base}/monthly"]["items"][0]["max"] == 3.912023005428146
    assert len(after[f"{base}/hourly"]["items"]) == len(before[f"{base}/hourly"]["items"]) + 1  # a new hour cell
    assert after[f"{base}/daily?date=2026-05-10"]["items"][-1]["ln_deci"] == 3.912023005428146
    assert after[f"{base}/live"]["minute"] == (T0 + timedelta(hours=3)).isoformat()
    areas = {a["name"]: a for a in after["/api/v1/areas"]}
    assert areas[AREA]["last_minute"] == (T0 + timedelta(hours=3)).isoformat()
    page = after[f"{base}/minutes?start=2026-05-10T08:00:00Z"]["items"]
    assert len(page) == 121 and page[-1]["deci"] == 50.0
    assert json.dumps(after) != json.dumps(before)


def test_the_write_counter_moves_on_every_store_write_even_an_upsert_of_the_same_keys(tmp_path):
    """The token used off SQLite (PostgreSQL): deci_meta.writes, bumped inside each write transaction."""
    from service.api.db import StoreVersion
    from service.store import Store
    from service.store.read import Reader

    url = f"sqlite:///{tmp_path / 'w.sqlite'}"
    rows = simulated_minutes(AREA, T0, T0 + timedelta(minutes=30), keep_fraction=1.0)
    with Store.open(data_dir=tmp_path / "var", database_url=url, area_timezones=TZ) as store:
        version = StoreVersion(Reader(store.sql.engine), refresh_s=0.0)
        version._sqlite = False  # the PostgreSQL path, on this SQLite file
        store.write(rows)
        first = version.current()
        changed = rows.copy()
        changed["ln_deci"] = changed["ln_deci"] + 1.0  # same keys, new values: row count and max(minute) unchanged
        store.write(changed)
        second = version.current()
        store.write(changed)
        third = version.current()
        version.close()
    assert first is not None and len({first, second, third}) == 3


def test_the_cache_keeps_only_entries_of_the_current_store_version(tmp_path):
    import asyncio

    from service.api.db import ResultCache, StoreVersion
    from service.store.read import Reader

    url = f"sqlite:///{tmp_path / 'v.sqlite'}"
    writer = create_store(url)
    reader = Reader.open(url)
    version = StoreVersion(reader)
    cache = ResultCache(version)
    at = [T0]

    def write_one() -> None:
        insert_minutes(writer, simulated_minutes(AREA, at[0], at[0] + timedelta(minutes=1), keep_fraction=1.0), TZ)
        at[0] += timedelta(minutes=1)

    async def run() -> list[int]:
        sizes = []
        for k in range(3):  # three keys of one version
            assert await cache.get(("k", k), lambda k=k: f"v{k}".encode()) == f"v{k}".encode()
        sizes.append(len(cache))
        write_one()  # another connection commits: the three entries can never be hit again
        assert await cache.get(("k", 0), lambda: b"new") == b"new"
        sizes.append(len(cache))
        assert await cache.get(("k", 0), lambda: b"not called") == b"new"
        return sizes

    try:
        assert asyncio.run(run()) == [3, 1]
        assert (cache.hits, cache.misses) == (1, 4)
    finally:
        version.close()
        reader.close()
        writer.dispose()


@pytest.fixture
def builds(monkeypatch) -> list[tuple]:
    """``(minute, complete_only)`` of every snapshot body built from now on (the real builder, counted)."""
    import service.api.routes.minutes as minutes_route

    built: list[tuple] = []
    real = minutes_route._snapshot_body

    def counted(ctx, area, at, **kw):
        built.append((at, kw.get("complete_only", False)))
        return real(ctx, area, at, **kw)

    monkeypatch.setattr(minutes_route, "_snapshot_body", counted)
    return built


def test_a_snapshot_is_built_once_across_writes_of_other_minutes_and_again_when_its_minute_changes(
        tmp_path, builds):
    import sqlalchemy as sa

    from service.store import schema
    from tests.api_helpers import insert_ships, simulated_ships

    url = f"sqlite:///{tmp_path / 's.sqlite'}"
    engine = create_store(url)
    frame = simulated_minutes(AREA, T0, T0 + timedelta(minutes=3), keep_fraction=1.0)
    frame["n_ships"] = [4, 4, 6]  # the first two minutes have every ship stored, the third only 4 of 6
    insert_minutes(engine, frame, TZ)
    for i, n in enumerate((4, 4, 4)):
        insert_ships(engine, simulated_ships(AREA, frame["minute"].iloc[i], n, seed=i))
    settings = load_settings().with_overrides(store={"database_url": url})
    path = f"/api/v1/areas/{AREA}/minutes/" + T0.strftime("%Y-%m-%dT%H:%M:%SZ")
    partial = f"/api/v1/areas/{AREA}/minutes/" + (T0 + timedelta(minutes=2)).strftime("%Y-%m-%dT%H:%M:%SZ")
    with TestClient(create_app(settings), client=("127.0.0.1", 1)) as client:
        first = client.get(path).json()
        assert len(first["ships"]["features"]) == 4 and len(builds) == 1
        assert len(client.get(partial).json()["ships"]["features"]) == 4
        n_partial = len(builds)
        later = simulated_minutes(AREA, T0 + timedelta(hours=1), T0 + timedelta(hours=1, minutes=1),
                                  keep_fraction=1.0, seed=5)
        insert_minutes(engine, later, TZ)  # another minute: the store's version moves
        assert client.get(path).json() == first
        assert [b for b in builds if b[0] == T0] == [(T0, True)]  # not built again
        client.get(partial)
        assert len(builds) > n_partial  # a minute with ships missing is built again after a write
        with engine.begin() as conn:  # the minute itself written again, with other values and ships
            conn.execute(sa.delete(schema.ships).where(schema.ships.c.minute == T0))
            conn.execute(sa.delete(schema.minutes).where(schema.minutes.c.minute == T0))
        again = frame.iloc[:1].assign(deci=7.5, ln_deci=2.0149030205422647)
        insert_minutes(engine, again, TZ)
        insert_ships(engine, simulated_ships(AREA, T0, 4, seed=42))
        changed = client.get(path).json()
        assert changed["deci"] == 7.5
        want = simulated_ships(AREA, T0, 4, seed=42).sort_values("mmsi")
        assert [f["geometry"]["coordinates"] for f in changed["ships"]["features"]] == \
            want[["lon", "lat"]].to_numpy().tolist()
    engine.dispose()


def test_live_builds_the_newest_minutes_snapshot_before_it_answers_with_it(tmp_path, builds):
    """A dashboard asks for the snapshot of the minute /live gave: that body is built once, by /live,
    and the snapshot request (gzip or not) is served it; a minute with ships missing is left to the route."""
    from tests.api_helpers import insert_ships, simulated_ships

    url = f"sqlite:///{tmp_path / 'w.sqlite'}"
    engine = create_store(url)
    frame = simulated_minutes(AREA, T0, T0 + timedelta(minutes=2), keep_fraction=1.0)
    frame["n_ships"] = [300, 5]
    insert_minutes(engine, frame.iloc[:1], TZ)
    insert_ships(engine, simulated_ships(AREA, frame["minute"].iloc[0], 300, seed=1))
    settings = load_settings().with_overrides(store={"database_url": url})
    with TestClient(create_app(settings), client=("127.0.0.1", 1)) as client:
        live = client.get(f"/api/v1/areas/{AREA}/live").json()
        assert builds == [(T0, True)]  # built by /live
        path = f"/api/v1/areas/{AREA}/minutes/{live['minute'].replace('+00:00', 'Z')}"
        zipped = client.get(path, headers={"Accept-Encoding": "gzip"})
        plain = client.get(path, headers={"Accept-Encoding": "identity"})
        assert builds == [(T0, True)]  # not built again
        assert zipped.headers["content-encoding"] == "gzip" and "content-encoding" not in plain.headers
        assert zipped.json() == plain.json() and len(plain.json()["ships"]["features"]) == 300
        client.get(f"/api/v1/areas/{AREA}/live")
        assert builds == [(T0, True)]  # /live of the same version builds nothing
        # a newest minute whose ships are not all stored: /live does not build it, the route does on request
        insert_minutes(engine, frame.iloc[1:], TZ)
        insert_ships(engine, simulated_ships(AREA, frame["minute"].iloc[1], 4, seed=2))
        newest = client.get(f"/api/v1/areas/{AREA}/live").json()
        assert newest["minute"] == (T0 + timedelta(minutes=1)).isoformat()
        assert builds == [(T0, True), (T0 + timedelta(minutes=1), True)]
        partial = client.get(f"/api/v1/areas/{AREA}/minutes/{newest['minute'].replace('+00:00', 'Z')}").json()
        assert len(partial["ships"]["features"]) == 4
        assert builds[-1] == (T0 + timedelta(minutes=1), False)
    engine.dispose()
