"""Every error path answers in the one shape (assert_api_error): 404, 405, 413, 422, 500, 503."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from service.api.app import create_app
from service.settings import load_settings
from tests.api_helpers import TestClient, assert_api_error, fill_store, simulated_minutes

AREA = "messina"


@pytest.fixture(scope="module")
def settings(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('err') / 'deci.sqlite'}"
    frame = simulated_minutes(AREA, datetime(2026, 3, 1, tzinfo=UTC), datetime(2026, 3, 2, tzinfo=UTC))
    fill_store(url, frame, {AREA: "Europe/Rome"}).dispose()
    return load_settings().with_overrides(store={"database_url": url}, api={"max_request_bytes": 1000})


@pytest.fixture(scope="module")
def client(settings):
    with TestClient(create_app(settings), client=("127.0.0.1", 40001)) as c:
        yield c


@pytest.mark.parametrize(
    "path",
    ["live", "minutes", "minutes/2026-03-01T00:00:00Z", "monthly", "hourly", "daily?date=2026-03-01", "stream"],
)
def test_unknown_area_is_404_on_every_area_route(client, path):
    body = assert_api_error(client.get(f"/api/v1/areas/atlantis/{path}"), 404, "not_found")
    assert "atlantis" in body["message"] and "messina" in body["message"]  # names the known ones


def test_unknown_minute_and_empty_area_are_404(client):
    assert_api_error(client.get(f"/api/v1/areas/{AREA}/minutes/2027-01-01T00:00:00Z"), 404, "not_found")
    body = assert_api_error(client.get("/api/v1/areas/solent/live"), 404, "not_found")
    assert "no stored minute" in body["message"]


def test_unknown_path_and_method(client):
    assert_api_error(client.get("/api/v1/nothing"), 404, "not_found")
    assert_api_error(client.post("/api/v1/areas", content=b"{}"), 405, "method_not_allowed")


@pytest.mark.parametrize(
    ("path", "params", "parameter"),
    [
        ("minutes", {"start": "yesterday"}, "start"),
        ("minutes", {"end": "2026-13-01"}, "end"),
        ("minutes", {"start": "2026-03-02", "end": "2026-03-01"}, "end"),
        ("minutes", {"limit": "0"}, "limit"),
        ("minutes", {"limit": "10001"}, "limit"),
        ("minutes", {"limit": "ten"}, "limit"),
        ("minutes", {"cursor": "not-a-cursor"}, "cursor"),
        ("minutes", {"format": "xml"}, "format"),
        ("minutes/2026-03-01T00:00:30Z", {}, "minute"),
        ("minutes/noon", {}, "minute"),
        ("monthly", {"start": "2026-00"}, "start"),
        ("monthly", {"start": "2026-05", "end": "2026-04"}, "end"),
        ("monthly", {"scale": "cubic"}, "scale"),
        ("hourly", {"month": "March"}, "month"),
        ("hourly", {"month": "2026-03", "start": "2026-01"}, "month"),
        ("daily", {}, "date"),
        ("daily", {"date": "2026-02-30"}, "date"),
        ("live", {"ships": "perhaps"}, "ships"),
        ("stream", {"after": "soon"}, "after"),
        # times that leave the calendar once their offset is applied
        ("minutes", {"start": "0001-01-01T00:00:00+01:00"}, "start"),
        ("minutes", {"end": "9999-12-31T23:59:00-01:00"}, "end"),
        ("monthly", {"start": "0001-01-01T00:00:00+01:00"}, "start"),
        ("minutes/0001-01-01T00:00:00+01:00", {}, "minute"),
        ("minutes", {"cursor": "bTE6MDAwMS0wMS0wMVQwMDowMDowMCswMTowMA"}, "cursor"),
    ],
)
def test_bad_parameters_are_422_naming_the_parameter(client, path, params, parameter):
    body = assert_api_error(client.get(f"/api/v1/areas/{AREA}/{path}", params=params), 422, "invalid_parameter")
    assert body["details"]["parameter"] == parameter
    assert body["message"].startswith(f"{parameter}:")


def test_bad_last_event_id_is_422(client):
    resp = client.get(f"/api/v1/areas/{AREA}/stream", headers={"Last-Event-ID": "minute-seven"})
    assert assert_api_error(resp, 422, "invalid_parameter")["details"]["parameter"] == "Last-Event-ID"


def test_request_body_over_the_limit_is_413(client):
    assert_api_error(client.request("GET", "/api/v1/areas", content=b"x" * 1001), 413, "payload_too_large")

    def chunks():
        for _ in range(5):
            yield b"y" * 300

    assert_api_error(client.post("/api/v1/areas", content=chunks()), 413, "payload_too_large")


def test_internal_error_has_the_shape_and_no_traceback(tmp_path):
    url = f"sqlite:///{tmp_path / 'empty.sqlite'}"  # no tables: every query fails
    settings = load_settings().with_overrides(store={"database_url": url})
    with TestClient(create_app(settings), client=("127.0.0.1", 40002), raise_server_exceptions=False) as c:
        body = assert_api_error(c.get(f"/api/v1/areas/{AREA}/live"), 500, "internal_error")
        assert "sqlite" not in body["message"].lower() and "minutes" not in body["message"]
        ready = assert_api_error(c.get("/readyz"), 503, "not_ready")
        assert ready["details"]["store"] == "error"


def test_readyz_stale_then_fresh(settings, tmp_path):
    with TestClient(create_app(settings), client=("127.0.0.1", 40003)) as c:
        body = assert_api_error(c.get("/readyz"), 503, "not_ready")
        assert body["details"]["areas"][AREA]["fresh"] is False
    url = f"sqlite:///{tmp_path / 'fresh.sqlite'}"
    now = datetime.now(UTC).replace(second=0, microsecond=0)
    from datetime import timedelta

    fill_store(url, simulated_minutes(AREA, now - timedelta(minutes=5), now, keep_fraction=1.0),
               {AREA: "Europe/Rome"}).dispose()
    fresh = load_settings().with_overrides(store={"database_url": url})
    with TestClient(create_app(fresh), client=("127.0.0.1", 40004)) as c:
        resp = c.get("/readyz")
        assert resp.status_code == 200, resp.text
        assert resp.json()["areas"][AREA]["fresh"] is True
        assert resp.json()["areas"]["solent"]["fresh"] is False


@pytest.mark.parametrize(("no_length", "warns"), [(9, True), (2, False)])
def test_readyz_says_when_most_ships_of_the_last_minute_have_no_length(tmp_path, no_length, warns):
    url = f"sqlite:///{tmp_path / 'quality.sqlite'}"
    now = datetime.now(UTC).replace(second=0, microsecond=0)
    from datetime import timedelta

    frame = simulated_minutes(AREA, now - timedelta(minutes=3), now, keep_fraction=1.0)
    frame["n_ships"], frame["n_moving"], frame["n_no_length"], frame["n_no_interval"] = 10, 1, no_length, 1
    fill_store(url, frame, {AREA: "Europe/Rome"}).dispose()
    with TestClient(create_app(load_settings().with_overrides(store={"database_url": url})),
                    client=("127.0.0.1", 40005)) as c:
        resp = c.get("/readyz")
    assert resp.status_code == 200, resp.text  # never fails readiness
    area = resp.json()["areas"][AREA]
    assert (area["n_ships"], area["n_no_length"], area["n_no_interval"]) == (10, no_length, 1)
    if warns:  # 9 of 10 > 20 %
        assert f"{no_length} of the 10 ships" in area["data_quality"]
        assert "radius is 0" in area["data_quality"] and "snapshot.default_length_m" in area["data_quality"]
    else:  # 2 of 10 = 20 %: not more than the share
        assert area["data_quality"] is None


def test_a_month_given_as_a_time_is_taken_in_the_area_time_zone(client):
    # 00:30 on 1 April in Rome is still 31 March in UTC: the month is April (the area's).
    r = client.get(f"/api/v1/areas/{AREA}/hourly", params={"month": "2026-04-01T00:30:00+02:00"})
    assert r.status_code == 200
    march = client.get(f"/api/v1/areas/{AREA}/hourly", params={"month": "2026-03-31T23:30:00+02:00"}).json()
    assert {item["month"] for item in march["items"]} == {"2026-03"}
    assert r.json()["items"] == []  # the store holds 1-2 March only: nothing in April
