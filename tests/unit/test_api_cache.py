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
