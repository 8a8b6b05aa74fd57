"""API keys (hashed, bearer), loopback-only open access, CORS allow-list."""

from __future__ import annotations

import hashlib
import re
from datetime import UTC, datetime

import pytest

from service.api.app import create_app
from service.api.auth import key_matches
from service.settings import load_settings
from tests.api_helpers import TestClient, assert_api_error, fill_store, simulated_minutes

AREA = "messina"
TOKEN = "s3cret-token"
ORIGIN = "https://dashboard.example.org"


@pytest.fixture(scope="module")
def url(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('auth') / 'deci.sqlite'}"
    frame = simulated_minutes(AREA, datetime(2026, 3, 1, tzinfo=UTC), datetime(2026, 3, 1, 6, tzinfo=UTC))
    fill_store(url, frame, {AREA: "Europe/Rome"}).dispose()
    return url


def _app(url, **api):
    return create_app(load_settings().with_overrides(store={"database_url": url}, api=api))


def _concrete_paths(app) -> list[str]:
    """Every GET route of the app (from its OpenAPI document, plus the docs pages), parameters filled in."""
    fill = {"area": AREA, "minute": "2026-03-01T00:00:00Z"}
    paths = ["/docs", "/redoc", "/openapi.json"]
    for template, ops in app.openapi()["paths"].items():
        if "get" not in ops:
            continue
        path = re.sub(r"\{(\w+)\}", lambda m: fill[m.group(1)], template)
        paths.append(path + ("?date=2026-03-01" if path.endswith("/daily") else ""))
    return paths


@pytest.fixture(scope="module")
def keyed(url):
    app = _app(url, api_keys=[hashlib.sha256(TOKEN.encode()).hexdigest()], cors_origins=[ORIGIN])
    with TestClient(app, client=("203.0.113.9", 5555)) as c:  # a remote client: keys decide
        yield app, c


def test_every_route_but_healthz_needs_the_key(keyed):
    app, c = keyed
    paths = _concrete_paths(app)
    assert {"/api/v1/areas", "/metrics", "/readyz", "/openapi.json", "/docs", "/healthz"} <= {p.split("?")[0] for p in paths}
    assert len(paths) >= 14
    for path in paths:
        if path == "/healthz":
            assert c.get(path).status_code == 200
            continue
        assert_api_error(c.get(path), 401, "unauthorized")
        assert_api_error(c.get(path, headers={"Authorization": "Bearer wrong"}), 401, "unauthorized")
        assert_api_error(c.get(path, headers={"Authorization": f"Basic {TOKEN}"}), 401, "unauthorized")
        if not path.endswith("/stream"):
            ok = c.get(path, headers={"Authorization": f"Bearer {TOKEN}"})
            assert ok.status_code in (200, 503), (path, ok.status_code, ok.text[:200])  # readyz: stale store


def test_query_token_for_browsers(keyed):
    _, c = keyed
    assert c.get("/api/v1/areas", params={"access_token": TOKEN}).status_code == 200
    assert_api_error(c.get("/api/v1/areas", params={"access_token": "nope"}), 401)


def test_websocket_needs_the_key(keyed):
    from starlette.websockets import WebSocketDisconnect

    _, c = keyed
    with pytest.raises(WebSocketDisconnect) as info:
        with c.websocket_connect(f"/api/v1/areas/{AREA}/ws"):
            pass
    assert info.value.code == 1008


def test_key_comparison_uses_digests():
    digest = hashlib.sha256(b"abc").hexdigest()
    assert key_matches("abc", ["0" * 64, digest])
    assert not key_matches("abd", [digest])
    assert not key_matches(digest, [digest])  # the digest itself is not a token


def test_no_key_means_loopback_only(url, caplog):
    app = _app(url)
    with caplog.at_level("INFO"):
        with TestClient(app, client=("127.0.0.1", 1)) as local:
            assert local.get("/api/v1/areas").status_code == 200
    assert any("loopback clients only" in r.getMessage() for r in caplog.records)
    with TestClient(app, client=("::1", 1)) as local6:
        assert local6.get(f"/api/v1/areas/{AREA}/live").status_code == 200
    with TestClient(app, client=("198.51.100.7", 1)) as remote:
        assert_api_error(remote.get("/api/v1/areas"), 403, "forbidden")
        assert remote.get("/healthz").status_code == 200


def test_cors_allow_list(keyed):
    _, c = keyed
    auth = {"Authorization": f"Bearer {TOKEN}"}
    ok = c.get("/api/v1/areas", headers={**auth, "Origin": ORIGIN})
    assert ok.headers["access-control-allow-origin"] == ORIGIN
    other = c.get("/api/v1/areas", headers={**auth, "Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in other.headers
    pre = c.options("/api/v1/areas", headers={
        "Origin": ORIGIN, "Access-Control-Request-Method": "GET", "Access-Control-Request-Headers": "authorization"})
    assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == ORIGIN
    assert "authorization" in pre.headers["access-control-allow-headers"].lower()
    denied = c.get("/api/v1/areas", headers={"Origin": ORIGIN})  # 401 still carries CORS headers
    assert denied.status_code == 401 and denied.headers["access-control-allow-origin"] == ORIGIN


def test_no_cors_headers_without_an_allow_list(url):
    with TestClient(_app(url), client=("127.0.0.1", 1)) as c:
        resp = c.get("/api/v1/areas", headers={"Origin": ORIGIN})
        assert resp.status_code == 200 and "access-control-allow-origin" not in resp.headers


def test_dashboard_static_page_is_open_and_api_stays_closed(url, tmp_path):
    (tmp_path / "index.html").write_text("<!doctype html><title>DECI</title>", encoding="utf-8")
    (tmp_path / "app.js").write_text("console.log('deci');", encoding="utf-8")
    app = create_app(
        load_settings().with_overrides(store={"database_url": url},
                                       api={"api_keys": [hashlib.sha256(TOKEN.encode()).hexdigest()]}),
        dashboard_dir=tmp_path,
    )
    with TestClient(app, client=("203.0.113.9", 5555)) as c:
        page = c.get("/")
        assert page.status_code == 200 and "<title>DECI</title>" in page.text
        assert c.get("/app.js").text == "console.log('deci');"
        assert_api_error(c.get("/api/v1/areas"), 401, "unauthorized")
        assert_api_error(c.get("/no-such-file.css"), 404, "not_found")
        assert c.get("/api/v1/areas", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
