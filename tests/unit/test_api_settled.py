"""Settled ranges: answers about minutes at or before the newest stored one are kept across writes
that only add minutes at the end, and recomputed after a write that edits the past."""

from __future__ import annotations

import csv
import io
from datetime import UTC, datetime, timedelta

import pytest

from service.api.app import create_app
from service.settings import load_settings
from service.store import Store
from service.store.read import Reader
from tests.api_helpers import TestClient, simulated_minutes

AREA = "messina"
TZ = {AREA: "Europe/Rome"}
T0 = datetime(2026, 5, 10, 0, 0, tzinfo=UTC)
DAY = f"/api/v1/areas/{AREA}/minutes?format=csv&start=2026-05-10T00:00:00Z&end=2026-05-11T00:00:00Z"
PAGE = f"/api/v1/areas/{AREA}/minutes?start=2026-05-10T06:00:00Z&end=2026-05-10T12:00:00Z&limit=60"


def _minutes(start: datetime, n: int, seed: int):
    return simulated_minutes(AREA, start, start + timedelta(minutes=n), keep_fraction=1.0, seed=seed)


@pytest.fixture
def served(tmp_path):
    url = f"sqlite:///{tmp_path / 's.sqlite'}"
    store = Store.open(data_dir=tmp_path / "var", database_url=url, area_timezones=TZ)
    store.write(_minutes(T0, 26 * 60, seed=1))  # the day and two hours of the next
    settings = load_settings().with_overrides(store={"database_url": url, "data_dir": str(tmp_path / "var")})
    app = create_app(settings)
    with TestClient(app, client=("127.0.0.1", 1)) as client:
        yield client, store, app.state.deci
    store.close()


def _csv_rows(text: str) -> dict[str, list[str]]:
    rows = list(csv.reader(io.StringIO(text)))
    return {r[0]: r for r in rows[1:]}


def test_the_store_counts_writes_that_edit_the_past(tmp_path):
    url = f"sqlite:///{tmp_path / 'e.sqlite'}"
    with Store.open(data_dir=tmp_path / "var", database_url=url, area_timezones=TZ) as store:
        reader = Reader(store.sql.engine)
        counts = []
        store.write(_minutes(T0, 60, seed=1))  # a new area: nothing before it
        counts.append(reader.edit_count())
        store.write(_minutes(T0 + timedelta(hours=1), 60, seed=2))  # after the newest: an append
        counts.append(reader.edit_count())
        store.write(_minutes(T0 + timedelta(hours=1, minutes=59), 2, seed=3))  # the newest again, and one after
        counts.append(reader.edit_count())
        store.write(_minutes(T0 - timedelta(hours=1), 1, seed=4))  # before the first: the past changed
        counts.append(reader.edit_count())
        edits, newest = reader.settled_marks(AREA)
    assert counts == [None, None, "1", "2"]
    assert edits == "2" and newest.replace(tzinfo=UTC) == T0 + timedelta(hours=2)


def test_a_settled_day_is_kept_across_appends_and_recomputed_after_an_edit(served):
    client, store, ctx = served
    first = client.get(DAY)
    assert first.status_code == 200 and first.headers["content-type"].startswith("text/csv")
    rows = _csv_rows(first.text)
    assert len(rows) == 1440
    hits = ctx.settled.hits
    for k in range(3):  # the live worker's appends: the store version moves, the day's rows do not
        store.write(_minutes(T0 + timedelta(hours=26, minutes=k), 1, seed=10 + k))
        again = client.get(DAY)
        assert again.text == first.text
    assert ctx.settled.hits == hits + 3
    edited = _minutes(T0 + timedelta(hours=5), 1, seed=99)
    edited["deci"], edited["ln_deci"] = 50.0, 3.912023005428146
    store.write(edited)  # a replay of a minute of that day
    after = _csv_rows(client.get(DAY).text)
    key = (T0 + timedelta(hours=5)).isoformat()
    assert after[key][1:3] == ["50.0", "3.912023005428146"]
    assert {k: v for k, v in after.items() if k != key} == {k: v for k, v in rows.items() if k != key}


def test_a_range_reaching_past_the_newest_minute_follows_every_write(served):
    client, store, ctx = served
    open_day = f"/api/v1/areas/{AREA}/minutes?format=csv&start=2026-05-11T00:00:00Z&end=2026-05-12T00:00:00Z"
    before = _csv_rows(client.get(open_day).text)
    assert len(before) == 120
    store.write(_minutes(T0 + timedelta(hours=26), 1, seed=7))
    after = _csv_rows(client.get(open_day).text)
    assert len(after) == 121 and (T0 + timedelta(hours=26)).isoformat() in after


def test_json_pages_of_a_settled_range_are_kept_and_follow_an_edit(served):
    client, store, ctx = served
    page = client.get(PAGE).json()
    assert len(page["items"]) == 60 and page["next_cursor"]
    store.write(_minutes(T0 + timedelta(hours=26), 1, seed=8))  # an append
    hits = ctx.settled.hits
    assert client.get(PAGE).json() == page
    assert ctx.settled.hits == hits + 1
    edited = _minutes(T0 + timedelta(hours=6, minutes=30), 1, seed=98)
    edited["deci"] = 50.0
    store.write(edited)
    items = {i["minute"]: i for i in client.get(PAGE).json()["items"]}
    assert items[(T0 + timedelta(hours=6, minutes=30)).isoformat()]["deci"] == 50.0


def test_a_csv_page_keeps_its_link_to_the_next_page(served):
    client, store, ctx = served
    url = f"/api/v1/areas/{AREA}/minutes?format=csv&start=2026-05-10T00:00:00Z&end=2026-05-11T00:00:00Z&limit=100"
    first = client.get(url)
    store.write(_minutes(T0 + timedelta(hours=26), 1, seed=9))
    second = client.get(url)
    assert first.text == second.text and len(_csv_rows(first.text)) == 100
    assert first.headers["link"] == second.headers["link"]
    assert "cursor=" in first.headers["link"] and first.headers["link"].endswith('rel="next"')
