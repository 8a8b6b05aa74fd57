"""Every REST endpoint against a store filled with a simulated month (March 2026, Europe/Rome, a DST change).

Expected values come from the rows themselves through pandas (tests.api_helpers), never from the API.
Every test runs twice: on a SQLite file and on a real PostgreSQL server (tests.pgserver).
"""

from __future__ import annotations

import csv
import io
import math
from datetime import UTC, datetime

import pandas as pd
import pytest

from service.api.app import create_app
from service.settings import load_settings
from tests.api_helpers import (
    TestClient,
    fill_store,
    pandas_daily,
    pandas_hourly,
    pandas_monthly,
    simulated_minutes,
    simulated_ships,
)
from tests.pgserver import BACKENDS, create_database, postgres_url  # noqa: F401

AREA = "messina"
TZ = "Europe/Rome"
START = datetime(2026, 2, 28, 23, 0, tzinfo=UTC)  # local 2026-03-01 00:00
END = datetime(2026, 4, 1, 2, 0, tzinfo=UTC)
LOCAL = {AREA: TZ, "socal": "America/Los_Angeles"}


@pytest.fixture(scope="module", params=BACKENDS)
def store(request, tmp_path_factory):
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path_factory.mktemp('api') / 'deci.sqlite'}"
    else:
        url = create_database(request.getfixturevalue("postgres_url"))
    frame = simulated_minutes(AREA, START, END, seed=11)
    last = frame["minute"].iloc[-1]
    ships = pd.concat([simulated_ships(AREA, last, 7, seed=1), simulated_ships(AREA, frame["minute"].iloc[10], 3)])
    other = simulated_minutes("socal", START, START + pd.Timedelta(hours=3), seed=2)
    engine = fill_store(url, pd.concat([frame, other], ignore_index=True), LOCAL, ships)
    engine.dispose()
    return url, frame, ships


@pytest.fixture(scope="module")
def client(store):
    url, _, _ = store
    settings = load_settings().with_overrides(store={"database_url": url}, api={"max_page_size": 20000})
    with TestClient(create_app(settings), client=("127.0.0.1", 40000)) as c:
        yield c


def _iso(ts) -> str:
    return pd.Timestamp(ts).tz_convert("UTC").isoformat()


def test_areas_lists_configured_areas_with_span_and_geometry(client, store):
    _, frame, _ = store
    body = client.get("/api/v1/areas").json()
    by_name = {a["name"]: a for a in body}
    assert list(by_name) == [a.name for a in load_settings().areas]
    m = by_name[AREA]
    assert m["timezone"] == TZ and m["coord_mode"] == "degrees"
    assert m["first_minute"] == _iso(frame["minute"].min()) and m["last_minute"] == _iso(frame["minute"].max())
    assert m["geometry"]["type"] == "Polygon"
    ring = m["geometry"]["coordinates"][0]
    lons, lats = [p[0] for p in ring], [p[1] for p in ring]
    assert (min(lons), min(lats), max(lons), max(lats)) == (15.45, 37.90, 15.80, 38.35)
    assert by_name["solent"]["first_minute"] is None and by_name["solent"]["geometry"]["type"] == "Polygon"


def test_live_is_the_newest_minute(client, store):
    _, frame, ships = store
    last = frame.iloc[-1]
    body = client.get(f"/api/v1/areas/{AREA}/live").json()
    assert body["minute"] == _iso(last["minute"]) and body["minute"].endswith("+00:00")
    assert body["deci"] == last["deci"] and body["ln_deci"] == last["ln_deci"]
    assert (body["n_ships"], body["n_moving"]) == (last["n_ships"], last["n_moving"])
    assert (body["n_no_length"], body["n_no_interval"]) == (last["n_no_length"], last["n_no_interval"])
    expected_age = (datetime.now(UTC) - last["minute"].to_pydatetime()).total_seconds() - 60
    assert abs(body["age_s"] - expected_age) < 5
    assert "ships" not in body
    with_ships = client.get(f"/api/v1/areas/{AREA}/live", params={"ships": "true"}).json()
    want = ships[ships["minute"] == last["minute"]].sort_values("mmsi")
    assert [s["mmsi"] for s in with_ships["ships"]] == want["mmsi"].tolist()
    assert with_ships["ships"][0]["sog_knots"] is None  # NaN (not available) -> null
    assert with_ships["ships"][-1]["length_m"] is None


def test_minutes_pages_cover_the_range_exactly_once(client, store):
    _, frame, _ = store
    start, end = "2026-03-10T00:00:00+01:00", "2026-03-20T12:30:00"  # offset, and none (= UTC)
    want = frame[(frame["minute"] >= pd.Timestamp("2026-03-09T23:00Z")) & (frame["minute"] < pd.Timestamp("2026-03-20T12:30Z"))]
    items, cursor, pages = [], None, 0
    while True:
        params = {"start": start, "end": end, "limit": 1000}
        if cursor:
            params["cursor"] = cursor
        page = client.get(f"/api/v1/areas/{AREA}/minutes", params=params).json()
        assert page["area"] == AREA and len(page["items"]) <= 1000
        items += page["items"]
        pages += 1
        cursor = page["next_cursor"]
        if cursor is None:
            break
        assert pages < 100
    assert pages == math.ceil(len(want) / 1000)
    assert [i["minute"] for i in items] == [_iso(t) for t in want["minute"]]
    assert [i["ln_deci"] for i in items] == want["ln_deci"].tolist()
    assert [i["n_moving"] for i in items] == want["n_moving"].tolist()
    assert [i["n_no_length"] for i in items] == want["n_no_length"].tolist()
    assert [i["n_no_interval"] for i in items] == want["n_no_interval"].tolist()


def test_minutes_default_page_is_default_page_size(client, store):
    _, frame, _ = store
    page = client.get(f"/api/v1/areas/{AREA}/minutes").json()
    assert len(page["items"]) == load_settings().api.default_page_size
    assert page["items"][0]["minute"] == _iso(frame["minute"].iloc[0]) and page["next_cursor"]


def test_minutes_csv_streams_the_whole_range(client, store):
    _, frame, _ = store
    resp = client.get(f"/api/v1/areas/{AREA}/minutes", params={"format": "csv", "start": "2026-03-05", "end": "2026-03-07"})
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(resp.text)))
    want = frame[(frame["minute"] >= pd.Timestamp("2026-03-05", tz="UTC")) & (frame["minute"] < pd.Timestamp("2026-03-07", tz="UTC"))]
    assert len(rows) == len(want) > 2000
    assert [r["minute"] for r in rows] == [_iso(t) for t in want["minute"]]
    assert [float(r["deci"]) for r in rows] == want["deci"].tolist()
    assert [int(r["n_ships"]) for r in rows] == want["n_ships"].tolist()
    assert [int(r["n_no_length"]) for r in rows] == want["n_no_length"].tolist()
    assert [int(r["n_no_interval"]) for r in rows] == want["n_no_interval"].tolist()


def test_snapshot_is_a_feature_collection(client, store):
    _, frame, ships = store
    minute = frame["minute"].iloc[10]
    iso_z = minute.strftime("%Y-%m-%dT%H:%M:%SZ")
    body = client.get(f"/api/v1/areas/{AREA}/minutes/{iso_z}").json()
    assert body["minute"] == _iso(minute) and body["deci"] == frame["deci"].iloc[10]
    feats = body["ships"]["features"]
    want = ships[ships["minute"] == minute].sort_values("mmsi")
    assert body["ships"]["type"] == "FeatureCollection" and len(feats) == len(want) == 3
    for f, (_, w) in zip(feats, want.iterrows(), strict=True):
        assert f["geometry"] == {"type": "Point", "coordinates": [w["lon"], w["lat"]]}
        p = f["properties"]
        assert p["mmsi"] == w["mmsi"] and p["k"] == w["k"] and p["entropy"] == w["entropy"] and p["deci"] == w["deci"]
        assert p["radius_deg"] == w["radius_deg"] and p["interval_s"] == w["interval_s"]
    # a minute without ship rows still answers, with an empty collection
    empty = client.get(f"/api/v1/areas/{AREA}/minutes/{_iso(frame['minute'].iloc[100])}").json()
    assert empty["ships"]["features"] == []


@pytest.mark.parametrize("scale", ["log", "linear"])
def test_monthly_equals_pandas(client, store, scale):
    _, frame, _ = store
    body = client.get(f"/api/v1/areas/{AREA}/monthly", params={"scale": scale}).json()
    assert body["scale"] == scale and body["timezone"] == TZ
    want = pandas_monthly(frame, TZ, scale)
    assert [i["month"] for i in body["items"]] == want["month"].tolist() == ["2026-03", "2026-04"]
    for got, (_, w) in zip(body["items"], want.iterrows(), strict=True):
        assert got["minutes"] == w["minutes"]
        for key in ("max", "min", "mean"):
            assert got[key] == pytest.approx(w[key], rel=1e-12, abs=1e-12)
    one = client.get(f"/api/v1/areas/{AREA}/monthly", params={"start": "2026-04", "end": "2026-04", "scale": scale}).json()
    assert [i["month"] for i in one["items"]] == ["2026-04"]


def test_log_and_linear_scale_differ_as_jensen_says(client):
    log = client.get(f"/api/v1/areas/{AREA}/monthly").json()["items"][0]
    lin = client.get(f"/api/v1/areas/{AREA}/monthly", params={"scale": "linear"}).json()["items"][0]
    assert log["mean"] < lin["mean"]  # mean of logs < log of mean
    assert lin["mean"] == pytest.approx(math.log(log["mean_deci"]))


@pytest.mark.parametrize("params", [{"month": "2026-03"}, {"start": "2026-03", "end": "2026-04"}])
def test_hourly_equals_pandas(client, store, params):
    _, frame, _ = store
    body = client.get(f"/api/v1/areas/{AREA}/hourly", params=params).json()
    want = pandas_hourly(frame, TZ)
    if "month" in params:
        want = want[want["month"] == params["month"]]
    assert [(i["month"], i["hour"], i["minutes"]) for i in body["items"]] == list(
        zip(want["month"], want["hour"].astype(int), want["minutes"], strict=True)
    )
    for got, w in zip(body["items"], want["mean"], strict=True):
        assert got["mean"] == pytest.approx(w, rel=1e-12)
    assert {i["hour"] for i in body["items"]} == set(range(24))


@pytest.mark.parametrize("date", ["2026-03-29", "2026-03-15"])  # the spring-forward day and an ordinary one
def test_daily_equals_pandas(client, store, date):
    _, frame, _ = store
    body = client.get(f"/api/v1/areas/{AREA}/daily", params={"date": date}).json()
    want = pandas_daily(frame, TZ, date)
    assert body["date"] == date
    assert [i["hour"] for i in body["items"]] == want["hour"].astype(int).tolist()
    assert [i["minute"] for i in body["items"]] == [_iso(t) for t in want["minute"]]
    assert [i["ln_deci"] for i in body["items"]] == want["ln_deci"].tolist()
    assert [i["n_ships"] for i in body["items"]] == want["n_ships"].tolist()
    if date == "2026-03-29":
        assert 2 not in [i["hour"] for i in body["items"]]  # 02:00-03:00 does not exist in Rome that night


def test_other_area_is_kept_apart(client, store):
    body = client.get("/api/v1/areas/socal/monthly").json()
    n_socal = len(simulated_minutes("socal", START, START + pd.Timedelta(hours=3), seed=2))
    assert [i["minutes"] for i in body["items"]] == [n_socal]  # not messina's rows
    assert client.get("/api/v1/areas/socal/live").json()["area"] == "socal"


def test_config_for_clients(client):
    body = client.get("/api/v1/config").json()
    settings = load_settings()
    assert body["dashboard"]["tile_url"] == settings.dashboard.tile_url
    assert body["api"]["max_page_size"] == 20000 and body["api"]["stream_poll_s"] == settings.api.stream_poll_s
    assert "database_url" not in str(body) and "api_keys" not in str(body)


def test_health_and_metrics(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    client.get(f"/api/v1/areas/{AREA}/monthly")
    text = client.get("/metrics").text
    line = next(
        ln for ln in text.splitlines()
        if ln.startswith("deci_http_requests_total{") and 'route="/api/v1/areas/{area}/monthly"' in ln and 'status="200"' in ln
    )
    assert float(line.rsplit(" ", 1)[1]) >= 1
    assert "deci_http_request_duration_seconds_bucket" in text
    assert 'deci_store_last_minute_timestamp_seconds{area="messina"}' in text


def test_openapi_describes_every_parameter(client):
    doc = client.get("/openapi.json").json()
    paths = doc["paths"]
    for path in ["/api/v1/areas", "/api/v1/areas/{area}/live", "/api/v1/areas/{area}/minutes",
                 "/api/v1/areas/{area}/minutes/{minute}", "/api/v1/areas/{area}/monthly", "/api/v1/areas/{area}/hourly",
                 "/api/v1/areas/{area}/daily", "/api/v1/areas/{area}/stream", "/healthz", "/readyz", "/metrics"]:
        op = paths[path]["get"]
        assert op.get("description"), path
        for param in op.get("parameters", []):
            assert param.get("description"), (path, param["name"])
        assert "200" in op["responses"]
    assert doc["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    assert "security" not in paths["/healthz"]["get"] and paths["/api/v1/areas"]["get"]["security"]
    assert client.get("/docs").status_code == 200
