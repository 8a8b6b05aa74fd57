"""API keys (hashed, bearer), loopback-only open access, CORS allow-list.

Every route of the app (walked from ``app.routes``: REST, SSE, WebSocket,
docs, OpenAPI, metrics, readyz, report files) is protected unless it is
listed in ``PUBLIC`` (``/healthz`` and the dashboard's static files).
"""

from __future__ import annotations

import hashlib
import re
from datetime import UTC, datetime

import pytest

from service.api.app import create_app
from service.api.auth import key_matches
from service.settings import load_settings
from service.store import schema
from tests.api_helpers import Served, TestClient, assert_api_error, fill_store, simulated_minutes

AREA = "messina"
TOKEN = "s3cret-token"
ORIGIN = "https://dashboard.example.org"
ALERT_ID = "al_auth"


@pytest.fixture(scope="module")
def url(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('auth') / 'deci.sqlite'}"
    frame = simulated_minutes(AREA, datetime(2026, 3, 1, tzinfo=UTC), datetime(2026, 3, 1, 6, tzinfo=UTC))
    engine = fill_store(url, frame, {AREA: "Europe/Rome"})
    t = datetime(2026, 3, 1, 1, tzinfo=UTC)
    with engine.begin() as conn:  # one alert, so that GET /alerts/{alert_id} has something to serve
        conn.execute(schema.alerts.insert().values(
            id=ALERT_ID, area=AREA, rule="high-any", state="closed", opened_minute=t, closed_minute=t,
            peak_minute=t, peak_ln_deci=1.0, top="[]", updated_at=t))
    engine.dispose()
    return url


def _app(url, **api):
    return create_app(load_settings().with_overrides(store={"database_url": url}, api=api))


PUBLIC = {"/healthz", "/"}
"""Open without a key: the liveness probe and the dashboard's static files (mounted at ``/``)."""

FILL = {"area": AREA, "minute": "2026-03-01T00:00:00Z", "period": "2026-03", "file": "report.json",
        "alert_id": ALERT_ID}
QUERY = {"/daily": "?date=2026-03-01"}


def walk_routes(routes) -> list[tuple[str, str]]:
    """``(path template, method)`` of every route of the app, ``"WEBSOCKET"`` and ``"MOUNT"`` included."""
    from fastapi.routing import APIWebSocketRoute
    from starlette.routing import Mount, WebSocketRoute

    out: list[tuple[str, str]] = []
    for route in routes:
        if hasattr(route, "effective_route_contexts"):  # an included router (FastAPI >= 0.130)
            prefix = route.include_context.prefix
            for ctx in route.effective_route_contexts():
                if isinstance(ctx.original_route, (WebSocketRoute, APIWebSocketRoute)):
                    # a WebSocket's context may carry no path: the router's prefix + the route's
                    out.append((ctx.path or prefix + ctx.original_route.path, "WEBSOCKET"))
                else:
                    out += walk_routes([ctx])
            continue
        original = getattr(route, "original_route", route)
        if isinstance(original, (WebSocketRoute, APIWebSocketRoute)):
            out.append((route.path, "WEBSOCKET"))
        elif isinstance(original, Mount):
            out.append((route.path or "/", "MOUNT"))
        else:
            out += [(route.path, m) for m in sorted(route.methods or ())]
    return out


def _concrete(template: str) -> str:
    path = re.sub(r"\{(\w+)\}", lambda m: FILL[m.group(1)], template)
    return path + next((q for end, q in QUERY.items() if path.endswith(end)), "")


WRONG_PLACES = [
    ({"Authorization": f"Basic {TOKEN}"}, {}),
    ({"Authorization": TOKEN}, {}),
    ({"Authorization": f"Token {TOKEN}"}, {}),
    ({"X-API-Key": TOKEN}, {}),
    ({"Cookie": f"access_token={TOKEN}"}, {}),
    ({}, {"api_key": TOKEN}),
    ({}, {"token": TOKEN}),
    ({"Authorization": f"Bearer {hashlib.sha256(TOKEN.encode()).hexdigest()}"}, {}),  # the digest is no token
]
"""A key sent where the API does not look (or the stored digest instead of the token): refused."""


def _refused(resp, method: str) -> None:
    if method == "HEAD":  # no body
        assert resp.status_code == 401 and resp.headers.get("www-authenticate") == "Bearer", resp.status_code
    else:
        assert_api_error(resp, 401, "unauthorized")


@pytest.fixture(scope="module")
def reports_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("reports")
    folder = root / AREA / "2026-03"
    folder.mkdir(parents=True)
    (folder / "report.json").write_text('{"area": "messina"}', encoding="utf-8")
    return root


@pytest.fixture(scope="module")
def keyed(url, reports_dir):
    app = _app(url, api_keys=[hashlib.sha256(TOKEN.encode()).hexdigest()], cors_origins=[ORIGIN],
               reports_dir=str(reports_dir))
    with TestClient(app, client=("203.0.113.9", 5555)) as c:  # a remote client: keys decide
        yield app, c


def test_every_route_is_protected_or_listed_public(keyed):
    """A route added later is protected by default: anything not under a protected prefix must be in PUBLIC."""
    from service.api.auth import is_protected

    app, _ = keyed
    routes = walk_routes(app.routes)
    paths = {p for p, _ in routes}
    assert {"/api/v1/areas/{area}/ws", "/api/v1/areas/{area}/stream", "/api/v1/areas/{area}/reports/{period}/{file}",
            "/metrics", "/readyz", "/openapi.json", "/docs", "/redoc", "/healthz"} <= paths
    assert ("/api/v1/areas/{area}/ws", "WEBSOCKET") in routes
    assert len(routes) >= 20
    for path, _method in routes:
        assert is_protected(path) or path in PUBLIC, f"{path} is neither protected nor listed as public"
    assert not any(is_protected(p) for p in PUBLIC)
    for template, ops in keyed[0].openapi()["paths"].items():
        for op in ops.values():
            assert bool(op.get("security")) == (template not in PUBLIC), template


def test_every_protected_route_refuses_without_the_right_key_and_accepts_it(keyed):
    app, c = keyed
    checked = 0
    for template, method in walk_routes(app.routes):
        if template in PUBLIC or method in ("WEBSOCKET", "MOUNT"):
            continue  # the WebSocket: test_feed_accepts_the_key_on_a_real_server; the dashboard is PUBLIC
        path = _concrete(template)
        _refused(c.request(method, path), method)
        _refused(c.request(method, path, headers={"Authorization": "Bearer wrong"}), method)
        _refused(c.request(method, path, params={"access_token": "wrong"}), method)
        for headers, params in WRONG_PLACES:
            _refused(c.request(method, path, headers=headers, params=params), method)
        if template.endswith("/stream"):
            continue  # endless: accepted over a real server in test_feed_accepts_the_key_on_a_real_server
        ok = c.request(method, path, headers={"Authorization": f"Bearer {TOKEN}"})
        assert ok.status_code in ((200, 503) if path == "/readyz" else (200,)), (method, path, ok.text[:200])
        checked += 1
    assert checked >= 20


def test_public_routes_need_no_key(keyed):
    _, c = keyed
    assert c.get("/healthz").status_code == 200
    assert c.get("/healthz", headers={"Authorization": "Bearer wrong"}).status_code == 200


def test_feed_accepts_the_key_on_a_real_server(keyed):
    """SSE and WebSocket over real uvicorn: refused without the key or with a wrong one, served with it."""
    import json

    import httpx
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    app, _ = keyed
    with Served(app) as server:
        sse = server.url(f"/api/v1/areas/{AREA}/stream")
        assert_api_error(httpx.get(sse, timeout=5.0), 401, "unauthorized")
        assert_api_error(httpx.get(sse, params={"access_token": "wrong"}, timeout=5.0), 401, "unauthorized")
        for params, headers in (({"access_token": TOKEN}, {}), ({}, {"Authorization": f"Bearer {TOKEN}"})):
            with httpx.stream("GET", sse, params=params, headers=headers, timeout=5.0) as resp:
                assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/event-stream")
                assert next(resp.iter_lines()).startswith("retry:")
        ws = f"ws://127.0.0.1:{server.port}/api/v1/areas/{AREA}/ws"
        for bad in ("", "?access_token=wrong", f"?api_key={TOKEN}"):
            with pytest.raises(InvalidStatus) as info:
                with connect(ws + bad, open_timeout=5.0):
                    pass
            assert info.value.response.status_code == 403  # closed before accept: uvicorn answers 403
        with connect(ws + f"?access_token={TOKEN}", open_timeout=5.0) as sock:
            first = json.loads(sock.recv(timeout=10.0))
            assert first["area"] == AREA and first["minute"].startswith("2026-03-01T05:5")
        with connect(ws, additional_headers={"Authorization": f"Bearer {TOKEN}"}, open_timeout=5.0) as sock:
            assert json.loads(sock.recv(timeout=10.0))["area"] == AREA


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
