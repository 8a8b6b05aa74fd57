"""Context, explanation, alerts and the overview through the API, on a real SQLite store.

Minutes and ships are written through :class:`service.store.Store` (the ships' ``k`` and ``deci``
by the real engine, :func:`service.compute.compute_minutes`); alert and outbox rows are inserted
directly, as the worker's monitor would write them. Every test runs on a SQLite file and on a
real PostgreSQL server. Every expected value is recomputed here by
brute force from the rows themselves: percentiles by counting, neighbours by testing every pair,
distances by the haversine formula written out.
"""

from __future__ import annotations

import json
import math
import re
from datetime import UTC, datetime, timedelta
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa

from ingest.units import EARTH_RADIUS_M
from service.api.app import create_app
from service.compute import compute_minutes
from service.settings import load_settings
from service.store import Store
from service.store import schema as store_schema
from tests.api_helpers import TestClient, assert_api_error, bump_writes, simulated_minutes
from tests.config_files import MESSINA_BBOX, SOLENT_BBOX
from tests.pgserver import BACKENDS, create_database, postgres_url  # noqa: F401

TZ = {"messina": "Europe/Rome", "socal": "America/Los_Angeles", "boston": "America/New_York",
      "solent": "Europe/London", "gulf": "UTC", "baltic": "Europe/Stockholm"}
START = datetime(2026, 3, 24, 0, 0, tzinfo=UTC)
END = datetime(2026, 3, 29, 3, 0, tzinfo=UTC)  # Europe/Rome changes to summer time on 29 March, 01:00 UTC
BASELINE_DAYS = 3
MIN_BASELINE = 20
AREAS = [
    {"name": "messina", "bbox": MESSINA_BBOX, "timezone": TZ["messina"]},
    {"name": "socal", "bbox": [-121.5, 32.0, -117.0, 34.6], "timezone": TZ["socal"],
     "context": {"high_ln_deci": -50.0}},
    {"name": "boston", "bbox": [-71.2, 42.2, -70.8, 42.5], "timezone": TZ["boston"],
     "context": {"elevated_ln_deci": -50.0, "high_ln_deci": 1e6}},
    {"name": "solent", "bbox": SOLENT_BBOX, "timezone": TZ["solent"]},  # no data at all
    {"name": "gulf", "bbox": [50.0, 25.0, 52.0, 27.0], "timezone": TZ["gulf"],
     "context": {"min_baseline_minutes": 100000}},  # never enough baseline: unknown
    {"name": "baltic", "bbox": [18.0, 58.0, 20.0, 60.0], "timezone": TZ["baltic"],
     "context": {"elevated_ln_deci": 1e6, "high_ln_deci": 1e6}},  # limits nothing reaches: normal
]
LEVEL_RANK = {"high": 0, "elevated": 1, "normal": 2, "unknown": 3}


def _snapshot(area: str, minute: pd.Timestamp, n: int, seed: int) -> pd.DataFrame:
    """One snapshot's engine input: a tight cluster (neighbours), scattered ships, a stopped one."""
    rng = np.random.default_rng(seed)
    lon = 15.60 + np.concatenate([rng.random(4) * 0.002, rng.random(n - 4) * 0.1])
    lat = 38.15 + np.concatenate([rng.random(4) * 0.002, rng.random(n - 4) * 0.1])
    sog = rng.random(n) * 15 + 0.5
    sog[-1] = 0.0
    length = rng.integers(20, 300, n).astype(float)
    radius = np.where(sog > 0, 0.004 + rng.random(n) * 0.02, 0.0)
    return pd.DataFrame({
        "area": area, "minute": minute, "mmsi": 247_000_000 + np.arange(n, dtype=np.int64) * 11,
        "lon": lon, "lat": lat, "x_deg": lon, "y_deg": lat, "sog_knots": sog, "ship_class": "A",
        "length_m": length, "interval_s": 10.0, "d_min_deg": 0.0001, "radius_deg": radius,
    })


@pytest.fixture(scope="module", params=BACKENDS)
def served(request, tmp_path_factory):
    folder = tmp_path_factory.mktemp("risk")
    if request.param == "sqlite":
        url = f"sqlite:///{folder / 'deci.sqlite'}"
    else:
        url = create_database(request.getfixturevalue("postgres_url"))
    store = Store.open(data_dir=folder, database_url=url, area_timezones=TZ)
    frames = [
        simulated_minutes("messina", START, END, seed=21, keep_fraction=0.85),
        simulated_minutes("socal", END - timedelta(hours=2), END, seed=22),
        simulated_minutes("boston", END - timedelta(hours=2), END, seed=23),
        simulated_minutes("gulf", END - timedelta(hours=1), END, seed=24),
        simulated_minutes("baltic", END - timedelta(hours=1), END, seed=25),
    ]
    minutes = pd.concat(frames, ignore_index=True)
    last = minutes[minutes["area"] == "messina"]["minute"].max()
    snap_minutes, snap_ships = compute_minutes(_snapshot("messina", last, 14, seed=3), {"messina": "degrees"})
    minutes = minutes[~((minutes["area"] == "messina") & (minutes["minute"] == last))]
    minutes = pd.concat([minutes, snap_minutes], ignore_index=True).drop(columns=[], errors="ignore")
    store.write(minutes[list(store_schema.MINUTE_INPUT_COLUMNS)], snap_ships)
    store.close()
    settings = load_settings().with_overrides(
        store={"database_url": url, "data_dir": str(folder)},
        context={"baseline_days": BASELINE_DAYS, "min_baseline_minutes": MIN_BASELINE},
        api={"max_page_size": 5000},
        areas=AREAS,
    )
    engine = sa.create_engine(url)
    with TestClient(create_app(settings), client=("127.0.0.1", 40000)) as client:
        yield client, engine, minutes, snap_ships
    engine.dispose()


# --------------------------------------------------------------------------- brute force


def _area_rows(minutes: pd.DataFrame, area: str) -> list[tuple[datetime, float]]:
    part = minutes[minutes["area"] == area].sort_values("minute")
    return [(t.to_pydatetime(), float(v)) for t, v in zip(part["minute"], part["ln_deci"], strict=True)]


def brute_context(rows: list[tuple[datetime, float]], at: datetime, x: float, tz: str, *,
                  days: int = BASELINE_DAYS, min_n: int = MIN_BASELINE, high_ln: float | None = None,
                  elevated_ln: float | None = None) -> dict:
    zone = ZoneInfo(tz)
    hour = at.astimezone(zone).hour
    base = [v for t, v in rows if at - timedelta(days=days) <= t < at and t.astimezone(zone).hour == hour]
    n = len(base)
    pct = None if n == 0 else 100.0 * (sum(v < x for v in base) + 0.5 * sum(v == x for v in base)) / n
    recent = [v for t, v in rows if at - timedelta(minutes=15) <= t < at]
    trend = None if not recent else x - sum(recent) / len(recent)
    known = pct is not None and n >= min_n
    if high_ln is not None and x >= high_ln:
        level = "high"
    elif high_ln is None and known and pct >= 99.0:
        level = "high"
    elif elevated_ln is not None and x >= elevated_ln:
        level = "elevated"
    elif elevated_ln is None and known and pct >= 90.0:
        level = "elevated"
    elif not known and (high_ln is None or elevated_ln is None):
        level = "unknown"
    else:
        level = "normal"
    return {"percentile": pct, "level": level, "baseline_minutes": n, "trend_15m": trend}


def assert_context(got: dict, want: dict) -> None:
    assert set(got) == {"percentile", "level", "baseline_minutes", "trend_15m"}
    assert got["level"] == want["level"] and got["baseline_minutes"] == want["baseline_minutes"], (got, want)
    for key in ("percentile", "trend_15m"):
        if want[key] is None:
            assert got[key] is None, (key, got)
        else:
            assert math.isclose(got[key], want[key], rel_tol=1e-12, abs_tol=1e-9), (key, got, want)


def haversine(lon1: float, lat1: float, lon2: float, lat2: float, r_m: float = EARTH_RADIUS_M) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * r_m * math.asin(math.sqrt(a))


# --------------------------------------------------------------------------- context


def test_live_context_equals_brute_force(served):
    client, _, minutes, _ = served
    body = client.get("/api/v1/areas/messina/live").json()
    rows = _area_rows(minutes, "messina")
    at, x = rows[-1]
    assert body["minute"] == at.isoformat() and body["ln_deci"] == x
    want = brute_context(rows, at, x, TZ["messina"])
    assert want["baseline_minutes"] >= MIN_BASELINE  # the test exercises a known level
    assert_context(body["context"], want)
    again = client.get("/api/v1/areas/messina/live").json()  # memoised: the same answer
    assert again["context"] == body["context"] and again["top"] == body["top"]


def test_live_context_with_fixed_thresholds(served):
    client, _, minutes, _ = served
    for area, kwargs in (("socal", {"high_ln": -50.0}), ("boston", {"elevated_ln": -50.0, "high_ln": 1e6}),
                         ("gulf", {"min_n": 100000})):
        body = client.get(f"/api/v1/areas/{area}/live").json()
        rows = _area_rows(minutes, area)
        want = brute_context(rows, rows[-1][0], rows[-1][1], TZ[area], **kwargs)
        assert_context(body["context"], want)
    assert client.get("/api/v1/areas/socal/live").json()["context"]["level"] == "high"
    assert client.get("/api/v1/areas/boston/live").json()["context"]["level"] == "elevated"
    assert client.get("/api/v1/areas/gulf/live").json()["context"]["level"] == "unknown"


def test_minutes_context_pages_equal_brute_force(served):
    client, _, minutes, _ = served
    rows = _area_rows(minutes, "messina")
    t0 = datetime(2026, 3, 28, 22, 30, tzinfo=UTC)  # across the DST change of 29 March
    t1 = END
    want_rows = [(t, v) for t, v in rows if t0 <= t < t1]
    got, cursor = [], None
    while True:
        params = {"start": t0.isoformat(), "end": t1.isoformat(), "limit": 97, "context": "true"}
        if cursor:
            params["cursor"] = cursor
        page = client.get("/api/v1/areas/messina/minutes", params=params).json()
        got.extend(page["items"])
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert [g["minute"] for g in got] == [t.isoformat() for t, _ in want_rows]
    for item, (t, v) in zip(got, want_rows, strict=True):
        assert_context(item["context"], brute_context(rows, t, v, TZ["messina"]))
    plain = client.get("/api/v1/areas/messina/minutes", params={"start": t0.isoformat(), "limit": 3}).json()
    assert all("context" not in item for item in plain["items"])  # off by default
    bad = client.get("/api/v1/areas/messina/minutes", params={"format": "csv", "context": "true"})
    assert assert_api_error(bad, 422, "invalid_parameter")["details"]["parameter"] == "context"


# --------------------------------------------------------------------------- explanation


def test_snapshot_shares_neighbours_and_nearest(served):
    client, _, minutes, ships = served
    at = ships["minute"].iloc[0]
    body = client.get(f"/api/v1/areas/messina/minutes/{at.isoformat().replace('+', '%2B')}").json()
    features = body["ships"]["features"]
    assert len(features) == len(ships)
    props = {f["properties"]["mmsi"]: (f["properties"], f["geometry"]["coordinates"]) for f in features}
    total = math.fsum(float(d) for d in ships["deci"])
    assert total > 0
    assert math.isclose(math.fsum(p["share"] for p, _ in props.values()), 1.0, rel_tol=1e-12)
    rows = ships.to_dict("records")
    for s in rows:
        p, (lon, lat) = props[int(s["mmsi"])]
        assert math.isclose(p["share"], s["deci"] / total, rel_tol=1e-12, abs_tol=1e-300)
        r = s["radius_deg"]
        inside = sorted(int(o["mmsi"]) for o in rows if o["mmsi"] != s["mmsi"]
                        and (o["x_deg"] - s["x_deg"]) ** 2 + (o["y_deg"] - s["y_deg"]) ** 2 <= r * r)
        assert p["neighbours"] == inside
        assert p["k"] == len(inside) + 1  # the engine counted exactly these
        nearest = min(haversine(s["lon"], s["lat"], o["lon"], o["lat"]) for o in rows if o["mmsi"] != s["mmsi"])
        assert math.isclose(p["nearest_m"], nearest, rel_tol=1e-9)
    assert any(len(p["neighbours"]) >= 2 for p, _ in props.values())  # the cluster is there
    want_top = sorted(rows, key=lambda s: (-s["deci"], s["mmsi"]))[:5]
    assert [t["mmsi"] for t in body["top"]] == [int(s["mmsi"]) for s in want_top if s["deci"] > 0]
    for t in body["top"]:
        assert set(t) == {"mmsi", "share", "deci", "k", "neighbours", "nearest_m", "sog_knots", "length_m"}
        assert t["share"] == props[t["mmsi"]][0]["share"] and t["neighbours"] == props[t["mmsi"]][0]["neighbours"]
    assert isinstance(body["explanation"], str) and "DECI" in body["explanation"]
    live = client.get("/api/v1/areas/messina/live").json()
    assert live["top"] == body["top"] and live["explanation"] == body["explanation"]


def test_live_without_stored_ships_has_no_explanation(served):
    client, _, _, _ = served
    body = client.get("/api/v1/areas/socal/live").json()
    assert body["top"] == [] and body["explanation"] is None


# --------------------------------------------------------------------------- alerts

T_ALERT = datetime(2026, 3, 28, 0, 0, tzinfo=UTC)


def _alert(i: int, area: str, state: str, opened_min: int, closed_min: int | None) -> dict:
    opened = T_ALERT + timedelta(minutes=opened_min)
    return {
        "id": f"al_{i:04d}", "area": area, "rule": "high-any" if i % 2 else "ln-above", "state": state,
        "opened_minute": opened, "closed_minute": None if closed_min is None else T_ALERT + timedelta(minutes=closed_min),
        "peak_minute": opened + timedelta(minutes=1), "peak_ln_deci": 5.0 + i / 10, "peak_percentile": 99.5,
        "top": json.dumps([{"mmsi": 247000000 + i, "share": 0.9}]), "updated_at": opened + timedelta(minutes=2),
    }


ALERTS = [
    _alert(1, "messina", "closed", 0, 20),
    _alert(2, "messina", "closed", 60, 75),
    _alert(3, "socal", "open", 60, None),  # same opened minute as 2: ordered by id
    _alert(4, "messina", "open", 200, None),
    _alert(5, "boston", "closed", 100, 130),
    _alert(6, "messina", "closed", 300, 320),
    _alert(7, "socal", "open", 400, None),
]


@pytest.fixture(scope="module")
def with_alerts(served):
    client, engine, minutes, ships = served
    with engine.begin() as conn:
        conn.execute(store_schema.alerts.insert(), ALERTS)
        conn.execute(store_schema.webhook_outbox.insert(), [
            {"event_id": f"msg_{i}", "url": f"https://hooks.example.org/h{i % 2}?token=secret", "body": "{}",
             "state": state, "attempts": i, "next_attempt_s": 0.0,
             "last_error": None if state == "delivered" else f"HTTP 50{i}",
             "created_at": T_ALERT + timedelta(seconds=i), "delivered_at": None}
            for i, state in enumerate(["delivered", "delivered", "pending", "failed", "delivered", "pending"])
        ])
        bump_writes(conn)  # as every store write does: the API's cache follows the write counter
    return client, engine


def _expected(rows: list[dict]) -> list[str]:
    return [a["id"] for a in sorted(rows, key=lambda a: (a["opened_minute"], a["id"]), reverse=True)]


def _all_pages(client, **params) -> list[dict]:
    out, cursor = [], None
    for _ in range(50):
        q = dict(params, limit=2)
        if cursor:
            q["cursor"] = cursor
        page = client.get("/api/v1/alerts", params=q)
        assert page.status_code == 200, page.text
        body = page.json()
        assert len(body["items"]) <= 2
        out.extend(body["items"])
        cursor = body["next_cursor"]
        if cursor is None:
            return out
    raise AssertionError("paging did not end")


def test_alerts_pages_newest_first(with_alerts):
    client, _ = with_alerts
    got = _all_pages(client)
    assert [a["id"] for a in got] == _expected(ALERTS)
    first = next(a for a in got if a["id"] == "al_0001")
    assert first["opened_minute"] == T_ALERT.isoformat()
    assert first["closed_minute"] == (T_ALERT + timedelta(minutes=20)).isoformat()
    assert first["top"] == [{"mmsi": 247000001, "share": 0.9}]


@pytest.mark.parametrize("params", [
    {"area": "messina"}, {"state": "open"}, {"state": "closed", "area": "messina"},
    {"since": "2026-03-28T01:10:00Z"}, {"until": "2026-03-28T01:40:00Z"},
    {"since": "2026-03-28T01:10:00Z", "until": "2026-03-28T05:00:00Z"},
])
def test_alerts_filters(with_alerts, params):
    client, _ = with_alerts
    since = datetime.fromisoformat(params["since"]) if "since" in params else None
    until = datetime.fromisoformat(params["until"]) if "until" in params else None
    want = [a for a in ALERTS
            if params.get("area", a["area"]) == a["area"] and params.get("state", a["state"]) == a["state"]
            and (until is None or a["opened_minute"] < until)
            and (since is None or a["closed_minute"] is None or a["closed_minute"] >= since)]
    assert want and len(want) < len(ALERTS)  # every filter keeps some and drops some
    assert [a["id"] for a in _all_pages(client, **params)] == _expected(want)


def test_alert_by_id_and_errors(with_alerts):
    client, _ = with_alerts
    one = client.get("/api/v1/alerts/al_0004").json()
    assert one["id"] == "al_0004" and one["state"] == "open" and one["closed_minute"] is None
    assert one["peak_ln_deci"] == pytest.approx(5.4)
    body = assert_api_error(client.get("/api/v1/alerts/al_nope"), 404, "not_found")
    assert body["details"] == {"id": "al_nope"}
    assert assert_api_error(client.get("/api/v1/alerts", params={"cursor": "xyz"}), 422)["details"]["parameter"] == "cursor"
    assert_api_error(client.get("/api/v1/alerts", params={"state": "maybe"}), 422)
    assert_api_error(client.get("/api/v1/alerts", params={"area": "atlantis"}), 404)
    bad = client.get("/api/v1/alerts", params={"since": "2026-03-29", "until": "2026-03-28"})
    assert assert_api_error(bad, 422)["details"]["parameter"] == "until"


# --------------------------------------------------------------------------- overview


def test_overview_orders_areas_by_level_then_percentile(with_alerts, served):
    client, _ = with_alerts
    _, _, minutes, _ = served
    items = client.get("/api/v1/overview").json()["items"]
    assert sorted(i["area"] for i in items) == sorted(a["name"] for a in AREAS)
    kwargs = {"messina": {}, "socal": {"high_ln": -50.0}, "boston": {"elevated_ln": -50.0, "high_ln": 1e6},
              "gulf": {"min_n": 100000}, "baltic": {"elevated_ln": 1e6, "high_ln": 1e6}}
    want = {}
    for area, kw in kwargs.items():
        rows = _area_rows(minutes, area)
        want[area] = brute_context(rows, rows[-1][0], rows[-1][1], TZ[area], **kw)
    expected = sorted(want, key=lambda a: (LEVEL_RANK[want[a]["level"]], -(want[a]["percentile"] or -1.0), a))
    assert [i["area"] for i in items] == [*expected, "solent"]
    assert [i["context"]["level"] for i in items[:-1]] == ["high", "high", "elevated", "normal", "unknown"]
    highs = [i["context"]["percentile"] for i in items[:2]]
    assert highs[0] > highs[1]  # same level: the higher percentile first
    open_counts = {a: sum(1 for r in ALERTS if r["area"] == a and r["state"] == "open") for a in TZ}
    for item in items:
        assert item["open_alerts"] == open_counts[item["area"]]
        if item["area"] == "solent":
            assert {k: v for k, v in item.items() if k not in ("area", "open_alerts")} == dict.fromkeys(
                ("minute", "ln_deci", "n_ships", "n_moving", "age_s", "context"))
            continue
        rows = _area_rows(minutes, item["area"])
        assert item["minute"] == rows[-1][0].isoformat() and item["ln_deci"] == rows[-1][1]
        assert_context(item["context"], want[item["area"]])
        assert item["age_s"] > 0


# --------------------------------------------------------------------------- metrics and readiness

_SAMPLE = re.compile(r'^(\w+)(?:\{([^}]*)\})? (\S+)$')


def _samples(text: str) -> dict[tuple[str, tuple], float]:
    out = {}
    for line in text.splitlines():
        m = _SAMPLE.match(line)
        if m:
            labels = tuple(sorted(re.findall(r'(\w+)="([^"]*)"', m.group(2) or "")))
            out[(m.group(1), labels)] = float(m.group(3))
    return out


def test_metrics_equal_the_tables(with_alerts, served):
    client, engine = with_alerts
    _, _, minutes, _ = served
    got = _samples(client.get("/metrics").text)
    with engine.connect() as conn:
        opened = conn.execute(sa.text(
            "SELECT area, rule, COUNT(*) FROM alerts WHERE state = 'open' GROUP BY area, rule")).all()
        outbox = dict(conn.execute(sa.text("SELECT state, COUNT(*) FROM webhook_outbox GROUP BY state")).all())
    assert opened
    assert {k: v for k, v in got.items() if k[0] == "deci_alerts_open"} == {
        ("deci_alerts_open", (("area", a), ("rule", r))): float(n) for a, r, n in opened}
    for result in ("delivered", "failed", "pending"):
        assert got[("deci_webhook_deliveries_total", (("result", result),))] == float(outbox.get(result, 0))
    levels = {"unknown": -1.0, "normal": 0.0, "elevated": 1.0, "high": 2.0}
    rows = _area_rows(minutes, "messina")
    want = brute_context(rows, rows[-1][0], rows[-1][1], TZ["messina"])
    assert got[("deci_area_ln_deci", (("area", "messina"),))] == rows[-1][1]
    assert got[("deci_area_percentile", (("area", "messina"),))] == pytest.approx(want["percentile"], abs=1e-9)
    assert got[("deci_area_level", (("area", "messina"),))] == levels[want["level"]]
    assert got[("deci_area_level", (("area", "socal"),))] == 2.0
    assert got[("deci_area_level", (("area", "gulf"),))] == -1.0
    assert ("deci_area_level", (("area", "solent"),)) not in got  # no data: no sample


def test_readyz_reports_the_webhook_outbox(with_alerts):
    client, _ = with_alerts
    # the simulated minutes are months old: not ready (stale), and the details carry the outbox
    body = assert_api_error(client.get("/readyz"), 503, "not_ready")
    hooks = body["details"]["webhooks"]
    assert (hooks["pending"], hooks["failed"], hooks["delivered"]) == (2, 1, 3)
    assert hooks["last_error"]["error"] == "HTTP 505"  # the newest row with an error
    assert hooks["last_error"]["url"] == "https://hooks.example.org/h1"  # no query: it may carry a token


def test_openapi_describes_the_new_routes(served):
    client, _, _, _ = served
    doc = client.get("/openapi.json").json()
    for path in ("/api/v1/alerts", "/api/v1/alerts/{alert_id}", "/api/v1/overview"):
        assert path in doc["paths"], path
    schemas = doc["components"]["schemas"]
    assert {"ContextOut", "TopShipOut", "AlertOut", "AlertsPage", "OverviewOut", "WebhooksOut"} <= set(schemas)
    assert "context" in schemas["LiveOut"]["properties"] and "top" in schemas["SnapshotOut"]["properties"]
    assert schemas["ContextOut"].get("examples")
    params = {p["name"] for p in doc["paths"]["/api/v1/alerts"]["get"]["parameters"]}
    assert {"area", "state", "since", "until", "limit", "cursor"} <= params


def test_config_gives_each_areas_context_settings_with_its_overrides(served):
    client, *_ = served
    context = client.get("/api/v1/config").json()["context"]
    assert set(context) == {a["name"] for a in AREAS}
    assert context["messina"] == {"baseline_days": BASELINE_DAYS, "min_baseline_minutes": MIN_BASELINE,
                                  "levels_elevated": 90.0, "levels_high": 99.0,
                                  "elevated_ln_deci": None, "high_ln_deci": None}
    assert context["socal"]["high_ln_deci"] == -50.0 and context["socal"]["elevated_ln_deci"] is None
    assert context["gulf"]["min_baseline_minutes"] == 100000 and context["gulf"]["baseline_days"] == BASELINE_DAYS
