"""The API's rough edges for a new user: far dates, unencoded '+', unknown parameters, /daily ranges, CSV pages,
the WebSocket's refusal and HEAD.

A simulated store of three days (Europe/Rome), on a SQLite file and on a real PostgreSQL server
(tests.pgserver); expected values come from the rows through pandas, never from the API.
"""

from __future__ import annotations

import csv
import io
import re
from datetime import UTC, date, datetime
from urllib.parse import parse_qs, urlsplit

import pandas as pd
import pytest
from starlette.websockets import WebSocketDisconnect

from service.api.app import create_app
from service.api.params import month_span_days
from service.settings import load_settings
from tests.api_helpers import (
    TestClient,
    assert_api_error,
    fill_store,
    pandas_daily,
    simulated_minutes,
)
from tests.pgserver import BACKENDS, create_database, postgres_url  # noqa: F401

AREA = "messina"
TZ = "Europe/Rome"
START = datetime(2026, 3, 27, 23, 0, tzinfo=UTC)  # local 2026-03-28 00:00; 2026-03-29 skips 02:00
END = datetime(2026, 3, 30, 22, 0, tzinfo=UTC)  # local 2026-03-31 00:00 (summer time)
BASE = f"/api/v1/areas/{AREA}"


@pytest.fixture(scope="module", params=BACKENDS)
def store(request, tmp_path_factory):
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path_factory.mktemp('params') / 'deci.sqlite'}"
    else:
        url = create_database(request.getfixturevalue("postgres_url"))
    frame = simulated_minutes(AREA, START, END, seed=5)
    fill_store(url, frame, {AREA: TZ}).dispose()
    return url, frame


@pytest.fixture(scope="module")
def client(store):
    url, _ = store
    settings = load_settings().with_overrides(store={"database_url": url})
    with TestClient(create_app(settings), client=("127.0.0.1", 40002)) as c:
        yield c


def _iso(ts) -> str:
    return pd.Timestamp(ts).tz_convert("UTC").isoformat()


# --------------------------------------------------------------------------- far dates


@pytest.mark.parametrize(
    ("path", "params", "parameter"),
    [
        ("monthly", {"end": "9999-12"}, "end"),
        ("hourly", {"end": "9999-12"}, "end"),
        ("hourly", {"start": "1000-01", "end": "9999-12"}, "end"),
        ("monthly", {"start": "0001-01", "end": "9999-12"}, "end"),
        ("monthly", {"start": "0000-12"}, "start"),
        ("hourly", {"month": "0000-01"}, "month"),
        ("monthly", {"end": "9999-12-31T23:59:59-05:00"}, "end"),
        ("daily", {"start": "0001-01-01", "end": "9999-12-31"}, "end"),
        ("daily", {"end": "9999-12-31"}, "end"),
        ("daily", {"date": "0000-01-01"}, "date"),
        ("minutes", {"start": "0001-01-01T00:00:00Z", "end": "9999-12-31T23:59:00Z"}, "end"),
    ],
)
def test_far_and_overflowing_dates_are_422_naming_the_parameter(client, path, params, parameter):
    body = assert_api_error(client.get(f"{BASE}/{path}", params=params), 422, "invalid_parameter")
    assert body["details"]["parameter"] == parameter
    assert body["message"].startswith(f"{parameter}:")


def test_month_span_reaches_the_last_month_of_the_calendar():
    # calendar facts: 9999 is not a leap year (9999 % 4 == 3), 2024 is
    assert month_span_days("9999-12", "9999-12") == 31
    assert month_span_days("9999-01", "9999-12") == 365
    assert month_span_days("2024-02", "2024-02") == 29
    assert month_span_days("0001-01", "9999-12") == (date(9999, 12, 31) - date(1, 1, 1)).days + 1


def test_a_month_in_december_9999_is_answered(client):
    body = client.get(f"{BASE}/monthly", params={"start": "9999-12", "end": "9999-12"})
    assert body.status_code == 200 and body.json()["items"] == []


# --------------------------------------------------------------------------- '+' sent unencoded


@pytest.mark.parametrize(
    ("url", "parameter"),
    [
        (f"{BASE}/minutes?start=2026-12-16T16:00:00+01:00", "start"),
        (f"{BASE}/minutes?end=2026-03-28T10:00+0100", "end"),
        (f"{BASE}/monthly?start=2026-03-01T00:00:00+01:00", "start"),
        ("/api/v1/alerts?since=2026-03-28 10:00:00+02:00", "since"),
    ],
)
def test_unencoded_plus_is_named_with_the_fix(client, url, parameter):
    body = assert_api_error(client.get(url), 422, "invalid_parameter")
    assert body["details"]["parameter"] == parameter
    assert "write + as %2B, or use Z" in body["message"], body["message"]


def test_encoded_plus_and_z_are_the_same_minute(client, store):
    _, frame = store
    a = client.get(f"{BASE}/minutes", params={"start": "2026-03-28T10:00:00+01:00", "limit": 1}).json()
    b = client.get(f"{BASE}/minutes?start=2026-03-28T09:00:00Z&limit=1").json()
    want = frame[frame["minute"] >= pd.Timestamp("2026-03-28T09:00Z")]["minute"].iloc[0]
    assert a["items"][0]["minute"] == b["items"][0]["minute"] == _iso(want)


@pytest.mark.parametrize(
    ("path", "params"),
    [("minutes", {"start": "yesterday"}), ("minutes/noon", {}), ("monthly", {"start": "soon"}),
     ("stream", {"after": "later"})],
)
def test_error_examples_are_url_safe(client, path, params):
    body = assert_api_error(client.get(f"{BASE}/{path}", params=params), 422, "invalid_parameter")
    echoed = [repr(v) for v in params.values()] + ["'noon'"]
    message = body["message"]
    for e in echoed:
        message = message.replace(e, "")
    assert not re.search(r"\d\+\d\d", message), body["message"]  # no example offset a URL would turn into a space
    assert "%2B" in message or "Z" in message


# --------------------------------------------------------------------------- unknown query parameters


def test_a_misspelt_parameter_is_422_with_a_hint(client):
    body = assert_api_error(client.get(f"{BASE}/minutes", params={"limt": 5}), 422, "invalid_parameter")
    assert body["details"]["parameter"] == "limt"
    assert "did you mean 'limit'?" in body["message"]
    assert body["details"]["known"] == ["start", "end", "limit", "cursor", "format", "context"]
    for name in body["details"]["known"]:
        assert name in body["message"]


def _get_routes(client) -> list[str]:
    paths = client.get("/openapi.json").json()["paths"]
    fill = {"{area}": AREA, "{minute}": "2026-03-28T10:00:00Z", "{alert_id}": "al_0", "{period}": "2026-03",
            "{file}": "report.html"}
    out = []
    for path, ops in paths.items():
        if "get" not in ops:
            continue
        for k, v in fill.items():
            path = path.replace(k, v)
        assert "{" not in path, path
        out.append(path)
    return out


def test_every_route_refuses_an_unknown_parameter(client):
    routes = _get_routes(client)
    # the risk routes and the operations routes are among them
    for must in ("/api/v1/overview", "/api/v1/alerts", "/api/v1/alerts/al_0", f"{BASE}/live", "/healthz",
                 "/readyz", "/metrics", f"{BASE}/stream"):
        assert must in routes
    for path in routes:
        body = assert_api_error(client.get(path, params={"colour": "red"}), 422, "invalid_parameter")
        assert body["details"]["parameter"] == "colour", path
        assert body["details"]["unknown"] == ["colour"]


def test_known_parameters_and_access_token_pass(client):
    assert client.get(f"{BASE}/live", params={"ships": "false", "access_token": "x"}).status_code == 200
    assert client.get("/api/v1/alerts", params={"state": "open", "access_token": "x"}).status_code == 200
    assert client.get("/api/v1/overview", params={"access_token": "x"}).status_code == 200


def test_the_websocket_refuses_an_unknown_parameter(client):
    with client.websocket_connect(f"{BASE}/ws?aftr=2026-03-28T00:00:00Z") as ws:
        body = ws.receive_json()
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_text()
    assert closed.value.code == 4422
    assert body["details"]["parameter"] == "aftr" and "did you mean 'after'?" in body["message"]


# --------------------------------------------------------------------------- /daily


def _pandas_mean(frame: pd.DataFrame, dates: list[str]) -> pd.DataFrame:
    local = frame["minute"].dt.tz_convert(TZ)
    f = frame.assign(date=local.dt.strftime("%Y-%m-%d"), hour=local.dt.hour)
    f = f[f["date"].isin(dates)]
    return f.groupby(["date", "hour"], as_index=False).agg(
        ln_deci=("ln_deci", "mean"), deci=("deci", "mean"), n_ships=("n_ships", "mean"),
        n_moving=("n_moving", "mean"), minutes=("minute", "size"), minute=("minute", "min"))


def test_daily_takes_start_and_end_like_the_other_aggregates(client, store):
    _, frame = store
    dates = ["2026-03-28", "2026-03-29", "2026-03-30"]
    body = client.get(f"{BASE}/daily", params={"start": dates[0], "end": dates[-1]}).json()
    assert (body["start"], body["end"], body["date"], body["point"]) == (dates[0], dates[-1], None, "first")
    want = pd.concat([pandas_daily(frame, TZ, d).assign(date=d) for d in dates], ignore_index=True)
    assert [(i["date"], i["hour"]) for i in body["items"]] == list(zip(want["date"], want["hour"].astype(int),
                                                                       strict=True))
    assert [i["minute"] for i in body["items"]] == [_iso(t) for t in want["minute"]]
    assert [i["ln_deci"] for i in body["items"]] == want["ln_deci"].tolist()
    assert [i["n_ships"] for i in body["items"]] == want["n_ships"].tolist()
    assert ("2026-03-29", 2) not in [(i["date"], i["hour"]) for i in body["items"]]  # skipped in Rome


def test_daily_date_is_start_equal_end(client):
    one = client.get(f"{BASE}/daily", params={"date": "2026-03-29"}).json()
    same = client.get(f"{BASE}/daily", params={"start": "2026-03-29", "end": "2026-03-29"}).json()
    assert one == same and one["date"] == "2026-03-29" and one["items"]


def test_daily_open_end_is_the_last_stored_date(client, store):
    _, frame = store
    last_local = frame["minute"].max().tz_convert(TZ).strftime("%Y-%m-%d")
    body = client.get(f"{BASE}/daily", params={"start": "2026-03-29"}).json()
    assert body["end"] == last_local and body["items"][-1]["date"] == last_local


def test_daily_hourly_mean(client, store):
    _, frame = store
    dates = ["2026-03-28", "2026-03-29"]
    body = client.get(f"{BASE}/daily", params={"start": dates[0], "end": dates[1], "point": "mean"}).json()
    want = _pandas_mean(frame, dates)
    assert body["point"] == "mean"
    assert [(i["date"], i["hour"]) for i in body["items"]] == list(zip(want["date"], want["hour"], strict=True))
    assert [i["ln_deci"] for i in body["items"]] == pytest.approx(want["ln_deci"].tolist(), rel=1e-12)
    assert [i["deci"] for i in body["items"]] == pytest.approx(want["deci"].tolist(), rel=1e-12)
    assert [i["n_ships"] for i in body["items"]] == pytest.approx(want["n_ships"].tolist(), rel=1e-12)
    assert [i["minutes"] for i in body["items"]] == want["minutes"].tolist()
    assert [i["minute"] for i in body["items"]] == [_iso(t) for t in want["minute"]]


@pytest.mark.parametrize(
    ("params", "parameter"),
    [({}, "date"), ({"date": "2026-03-28", "start": "2026-03-28"}, "date"), ({"point": "median", "date": "2026-03-28"},
     "point"), ({"start": "2026-03-30", "end": "2026-03-28"}, "end"), ({"start": "28/03/2026"}, "start")],
)
def test_daily_bad_forms(client, params, parameter):
    body = assert_api_error(client.get(f"{BASE}/daily", params=params), 422, "invalid_parameter")
    assert body["details"]["parameter"] == parameter


def test_daily_documents_its_point(client):
    op = client.get("/openapi.json").json()["paths"]["/api/v1/areas/{area}/daily"]["get"]
    assert "first" in op["description"] and "mean" in op["description"]
    assert {p["name"] for p in op["parameters"]} >= {"date", "start", "end", "point"}


# --------------------------------------------------------------------------- CSV pages


_LINK = re.compile(r'^<([^>]+)>; rel="next"$')


def test_csv_pages_follow_the_link_header(client, store):
    _, frame = store
    t0, t1 = "2026-03-28T00:00:00Z", "2026-03-28T12:00:00Z"
    want = frame[(frame["minute"] >= pd.Timestamp(t0)) & (frame["minute"] < pd.Timestamp(t1))]
    url: str | None = f"{BASE}/minutes?format=csv&limit=250&start={t0}&end={t1}&access_token=k"
    rows, pages = [], 0
    while url:
        r = client.get(url)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
        page = list(csv.reader(io.StringIO(r.text)))
        assert page[0] == ["minute", "deci", "ln_deci", "n_ships", "n_moving", "n_no_length", "n_no_interval"]
        assert len(page) - 1 <= 250
        rows += page[1:]
        pages += 1
        link = r.headers.get("link")
        if link is None:
            url = None
            continue
        m = _LINK.match(link)
        assert m, link
        query = parse_qs(urlsplit(m.group(1)).query)
        assert "access_token" not in query and query["limit"] == ["250"] and query["start"] == [t0]
        url = m.group(1)
        assert pages < 20
    assert pages == -(-len(want) // 250)
    assert [r[0] for r in rows] == [_iso(t) for t in want["minute"]]
    assert [float(r[2]) for r in rows] == want["ln_deci"].tolist()


def test_csv_without_limit_is_the_whole_range_and_no_link(client, store):
    _, frame = store
    r = client.get(f"{BASE}/minutes", params={"format": "csv"})
    assert "link" not in r.headers
    assert len(r.text.strip().splitlines()) - 1 == len(frame)


def test_csv_link_is_documented(client):
    op = client.get("/openapi.json").json()["paths"]["/api/v1/areas/{area}/minutes"]["get"]
    assert 'rel="next"' in op["description"] and "Link" in op["description"]


# --------------------------------------------------------------------------- WebSocket refusal


@pytest.mark.parametrize(("path", "code", "status"), [("/api/v1/areas/atlantis/ws", 4404, 404),
                                                     (f"{BASE}/ws?after=soon", 4422, 422)])
def test_websocket_refusal_is_a_close_code_with_the_error_shape(client, path, code, status):
    with client.websocket_connect(path) as ws:
        body = ws.receive_json()
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_text()
    assert closed.value.code == code
    assert set(body) == {"status", "code", "message", "details"} and body["status"] == status
    assert closed.value.reason and closed.value.reason in body["message"]
    if status == 404:
        assert "atlantis" in body["message"] and AREA in body["message"]


# --------------------------------------------------------------------------- HEAD


@pytest.mark.parametrize("path", ["/api/v1/areas", f"{BASE}/monthly", f"{BASE}/daily?date=2026-03-28",
                                  f"{BASE}/minutes?format=csv&limit=10", "/api/v1/overview", "/healthz",
                                  "/metrics", "/api/v1/alerts", f"{BASE}/minutes/2026-03-28T10:00:00Z"])
def test_head_answers_as_get_without_a_body(client, path):
    got, head = client.get(path), client.head(path)
    assert got.status_code == 200
    assert head.status_code == 200 and head.content == b""
    assert head.headers["content-type"] == got.headers["content-type"]
    # /metrics counts the requests themselves, /overview gives each area's age in seconds
    if "content-length" in got.headers and path not in ("/metrics", "/api/v1/overview"):
        assert head.headers["content-length"] == str(len(got.content))
    elif path == "/api/v1/overview":  # a body of its own moment, of about the same size
        assert abs(int(head.headers["content-length"]) - len(got.content)) <= 16


def test_head_of_an_error_and_of_the_live_feed(client):
    missing = client.head("/api/v1/areas/atlantis/live")
    assert missing.status_code == 404 and missing.content == b""
    feed = client.head(f"{BASE}/stream")  # an endless stream: the headers, then done
    assert feed.status_code == 200 and feed.content == b""
    assert feed.headers["content-type"].startswith("text/event-stream")
