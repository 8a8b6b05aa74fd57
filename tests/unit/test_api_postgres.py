"""The API and its SQL aggregates on PostgreSQL (a throw-away server from tests.pgserver)."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta

import pytest
import sqlalchemy as sa

from service.api.app import create_app
from service.settings import load_settings
from service.store.read import Reader
from tests.api_helpers import (
    TestClient,
    compare_aggregates,
    fill_store,
    insert_minutes,
    pandas_hourly,
    pandas_monthly,
    simulated_minutes,
)
from tests.pgserver import create_database, postgres_url  # noqa: F401

pytestmark = pytest.mark.postgres

AREA = "messina"
TZ = "Europe/Rome"
START = datetime(2026, 3, 20, tzinfo=UTC)
END = datetime(2026, 4, 5, tzinfo=UTC)


@pytest.fixture(scope="module")
def pg_store(postgres_url):  # noqa: F811 - the fixture imported above
    url = create_database(postgres_url)
    frame = simulated_minutes(AREA, START, END, seed=21)
    engine = fill_store(url, frame, {AREA: TZ})
    yield url, engine, frame
    engine.dispose()


def test_aggregates_equal_pandas_on_postgres(pg_store):
    url, _, frame = pg_store
    assert compare_aggregates(url, AREA, TZ, dates=4) == len(frame)


def test_api_over_postgres_follows_writes(pg_store):
    url, writer, frame = pg_store
    settings = load_settings().with_overrides(store={"database_url": url}, api={"stream_poll_s": 0.2})
    engine = sa.create_engine(url, pool_size=4, max_overflow=4)
    try:
        with TestClient(create_app(settings, reader=Reader(engine)), client=("127.0.0.1", 1)) as c:
            base = f"/api/v1/areas/{AREA}"
            monthly = c.get(f"{base}/monthly", params={"scale": "linear"}).json()["items"]
            want = pandas_monthly(frame, TZ, "linear")
            assert [m["month"] for m in monthly] == want["month"].tolist()
            assert [m["mean"] for m in monthly] == pytest.approx(want["mean"].tolist(), rel=1e-12)
            hourly = c.get(f"{base}/hourly", params={"month": "2026-03"}).json()["items"]
            want_h = pandas_hourly(frame, TZ)
            want_h = want_h[want_h["month"] == "2026-03"]
            assert [h["minutes"] for h in hourly] == want_h["minutes"].tolist()
            page = c.get(f"{base}/minutes", params={"start": "2026-03-25T00:00:00Z", "limit": 10}).json()
            want_m = frame[frame["minute"] >= "2026-03-25T00:00:00Z"].head(10)
            assert [i["minute"] for i in page["items"]] == [t.isoformat() for t in want_m["minute"]]
            live = c.get(f"{base}/live").json()
            assert live["minute"] == frame["minute"].iloc[-1].isoformat()

            new = simulated_minutes(AREA, END, END + timedelta(minutes=1), keep_fraction=1.0, seed=5)
            insert_minutes(writer, new, {AREA: TZ})
            time.sleep(0.3)  # the version token is re-read at most every stream_poll_s on PostgreSQL
            assert c.get(f"{base}/live").json()["minute"] == END.isoformat()
            after = c.get(f"{base}/monthly", params={"scale": "linear"}).json()["items"]
            assert after[-1]["minutes"] == monthly[-1]["minutes"] + 1
    finally:
        engine.dispose()
