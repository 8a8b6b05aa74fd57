"""Property: no date, time or month given to any route's parameter gets a 5xx.

Values are drawn over the whole ``datetime`` range and beyond it (years 0 and
10000+, months 00 and 13, offsets up to ±23:59 that push a time off the
calendar, an offset whose '+' a URL turned into a space, plain text). Each is
sent alone and in start/end pairs to every route that takes a time: /minutes
(JSON and CSV), the snapshot minute path, /monthly, /hourly, /daily, /alerts
since/until, /alerts/{id}, and the live feed's ``after`` (SSE through HEAD,
which answers the headers of the stream, and the WebSocket on a real uvicorn
server, refusing with close code 4422). The answer is a
success, a 404 or a 422 in the one error shape naming one of the parameters
sent; the routes without time parameters (/live, /overview) refuse unknown
ones the same way.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta
from urllib.parse import quote

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from service.api.app import create_app
from service.settings import load_settings
from tests.api_helpers import Served, TestClient, assert_api_error, fill_store, simulated_minutes

AREA = "messina"
BASE = f"/api/v1/areas/{AREA}"
PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def app_settings(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('dates') / 'deci.sqlite'}"
    frame = simulated_minutes(AREA, datetime(2026, 3, 1, tzinfo=UTC), datetime(2026, 3, 1, 6, tzinfo=UTC), seed=3)
    fill_store(url, frame, {AREA: "Europe/Rome"}).dispose()
    return load_settings().with_overrides(store={"database_url": url})


@pytest.fixture(scope="module")
def client(app_settings):
    with TestClient(create_app(app_settings), client=("127.0.0.1", 40003)) as c:
        yield c


@pytest.fixture(scope="module")
def server(app_settings):
    """The WebSocket under real uvicorn: a resume time past the stored minutes waits, which a client must time out."""
    with Served(create_app(app_settings)) as s:
        yield s


# --------------------------------------------------------------------------- the values

_offsets = st.timedeltas(min_value=timedelta(hours=-23, minutes=-59), max_value=timedelta(hours=23, minutes=59))


def _offset_text(delta: timedelta) -> str:
    minutes = int(delta.total_seconds() // 60)
    sign = "-" if minutes < 0 else "+"
    return f"{sign}{abs(minutes) // 60:02d}:{abs(minutes) % 60:02d}"


@st.composite
def in_calendar_times(draw: st.DrawFn) -> str:
    """Any ``datetime`` (years 1-9999) with no offset, Z, or an offset (which may leave the calendar)."""
    value = draw(st.datetimes(min_value=datetime.min, max_value=datetime.max))
    text = value.isoformat(timespec=draw(st.sampled_from(["minutes", "seconds", "microseconds"])))
    tail = draw(st.one_of(st.just(""), st.just("Z"), _offsets.map(_offset_text)))
    if draw(st.booleans()) and tail.startswith("+"):
        tail = " " + tail[1:]  # what a URL makes of an unencoded '+'
    return text + tail


@st.composite
def off_calendar_times(draw: st.DrawFn) -> str:
    """Times, dates and months with years 0 or past 9999, months 00/13, days 00/32."""
    year = draw(st.one_of(st.integers(0, 0), st.integers(10000, 10**6), st.integers(1, 9999)))
    month = draw(st.integers(0, 13))
    day = draw(st.integers(0, 32))
    form = draw(st.sampled_from(["month", "date", "time"]))
    if form == "month":
        return f"{year:04d}-{month:02d}"
    if form == "date":
        return f"{year:04d}-{month:02d}-{day:02d}"
    return f"{year:04d}-{month:02d}-{day:02d}T{draw(st.integers(0, 25)):02d}:00:00{draw(st.sampled_from(['', 'Z', '+23:59', '-23:59']))}"


@st.composite
def months(draw: st.DrawFn) -> str:
    """``YYYY-MM`` over the whole calendar, its edges most often."""
    year = draw(st.one_of(st.sampled_from([1, 1000, 2026, 9999]), st.integers(1, 9999)))
    return f"{year:04d}-{draw(st.one_of(st.sampled_from([1, 12]), st.integers(1, 12))):02d}"


@st.composite
def dates(draw: st.DrawFn) -> str:
    return draw(st.dates()).isoformat()


printable = st.text(st.characters(blacklist_categories=("Cs",)), max_size=30)
TIMES = st.one_of(in_calendar_times(), off_calendar_times(), months(), dates(), printable)


# --------------------------------------------------------------------------- the check


def check(response, sent: set[str]) -> None:
    """Never 5xx; a 4xx is the one error shape, and a 422 names a parameter that was sent."""
    assert response.status_code < 500, (response.status_code, response.text[:300])
    assert response.status_code in (200, 404, 422), (response.status_code, response.text[:300])
    if response.status_code != 200:
        body = assert_api_error(response, response.status_code)
        if response.status_code == 422:
            assert body["details"]["parameter"] in sent, body


ROUTE_PARAMETERS = [
    (f"{BASE}/minutes", ("start", "end"), {}),
    (f"{BASE}/minutes", ("start", "end"), {"format": "csv"}),
    (f"{BASE}/minutes", ("start", "end"), {"format": "csv", "limit": "50"}),
    (f"{BASE}/monthly", ("start", "end"), {}),
    (f"{BASE}/hourly", ("start", "end"), {}),
    (f"{BASE}/hourly", ("month",), {}),
    (f"{BASE}/daily", ("start", "end"), {}),
    (f"{BASE}/daily", ("date",), {"point": "mean"}),
    ("/api/v1/alerts", ("since", "until"), {}),
]


@pytest.mark.parametrize(("path", "names", "extra"), ROUTE_PARAMETERS)
@PROPERTY
@given(first=TIMES, second=TIMES, both=st.booleans())
@example(first="9999-12", second="", both=False)  # the issue's: a span ending past December 9999
@example(first="1000-01", second="9999-12", both=True)
@example(first="0000-01", second="0001-01", both=True)
def test_no_time_parameter_gets_a_5xx(client, path, names, extra, first, second, both):
    """``both``: first and second as start and end; else ``first`` alone as the last of the route's names."""
    if both and len(names) > 1:
        params = {names[0]: first, names[1]: second, **extra}
    else:
        params = {names[-1]: first, **extra}
    check(client.get(path, params=params), set(params))


@PROPERTY
@given(minute=TIMES)
def test_no_snapshot_minute_gets_a_5xx(client, minute):
    response = client.get(f"{BASE}/minutes/{quote(minute, safe='')}")
    check(response, {"minute"})


@PROPERTY
@given(alert_id=printable)
def test_no_alert_id_gets_a_5xx(client, alert_id):
    check(client.get(f"/api/v1/alerts/{quote(alert_id, safe='')}"), {"alert_id"})


@PROPERTY
@given(after=TIMES)
def test_no_feed_resume_time_gets_a_5xx(client, after):
    head = client.head(f"{BASE}/stream", params={"after": after})
    assert head.status_code in (200, 422), head.status_code
    if head.status_code == 422:  # a refusal answers at once: its GET has the body to check
        check(client.get(f"{BASE}/stream", params={"after": after}), {"after"})


@pytest.mark.slow  # a real server and a WebSocket per example
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(after=TIMES)
def test_no_websocket_resume_time_is_refused_without_its_code(server, after):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{server.port}{BASE}/ws?after={quote(after, safe='')}", open_timeout=5.0) as ws:
        try:
            first = json.loads(ws.recv(timeout=0.3))
        except TimeoutError:  # accepted, and no stored minute after that time: waits for the next one
            return
        if "status" not in first:  # accepted: the stored minutes after it come first
            assert first["area"] == AREA
            return
        assert first["status"] == 422 and first["details"]["parameter"] == "after", first
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=5.0)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 4422


@pytest.mark.parametrize("path", ["/api/v1/overview", f"{BASE}/live", "/api/v1/alerts", f"{BASE}/stream"])
@PROPERTY
@given(name=st.text(st.characters(whitelist_categories=("Ll", "Lu", "Nd"), max_codepoint=0x7F), min_size=1,
                    max_size=12), value=TIMES)
def test_unknown_parameters_are_named(client, path, name, value):
    known = {"/api/v1/overview": set(), f"{BASE}/live": {"ships"}, f"{BASE}/stream": {"after"},
             "/api/v1/alerts": {"area", "state", "since", "until", "limit", "cursor"}}[path]
    response = client.head(path, params={name: value}) if path.endswith("/stream") else client.get(
        path, params={name: value})
    if name in known or name == "access_token":
        assert response.status_code < 500
        return
    if path.endswith("/stream"):  # HEAD has no body; the refusal's GET answers at once
        assert response.status_code == 422
        response = client.get(path, params={name: value})
    body = assert_api_error(response, 422, "invalid_parameter")
    assert body["details"]["parameter"] == name and set(body["details"]["known"]) == known
