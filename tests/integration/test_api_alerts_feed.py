"""Alert events on the live feed: a real uvicorn server, a real SQLite store written through
:class:`service.store.Store` while clients listen, ``alert_events`` rows inserted as the worker's
monitor would write them. The order expected is the order the test wrote the rows in."""

from __future__ import annotations

import json
import threading
import time
from datetime import UTC, datetime, timedelta
from zoneinfo import ZoneInfo

import httpx
import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa

from service.api.app import create_app
from service.settings import load_settings
from service.store import Store
from service.store import schema as store_schema
from tests.api_helpers import Served, TestClient, simulated_minutes

AREA = "messina"
TZ = {AREA: "Europe/Rome", "socal": "America/Los_Angeles"}
T0 = datetime(2026, 3, 1, 12, 0, tzinfo=UTC)
TIMEOUT_S = 20.0


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).isoformat()


def _minute(area: str, t: datetime) -> pd.DataFrame:
    frame = simulated_minutes(area, t, t + timedelta(minutes=1), keep_fraction=1.0, zero_fraction=0.0)
    return frame[list(store_schema.MINUTE_INPUT_COLUMNS)]


class Feed:
    """Writes minutes through the Store and alert events with SQLAlchemy, numbering the events."""

    def __init__(self, tmp_path) -> None:
        self.url = f"sqlite:///{tmp_path / 'alerts.sqlite'}"
        self.store = Store.open(data_dir=tmp_path, database_url=self.url, area_timezones=TZ)
        self.engine = sa.create_engine(self.url)
        self.n = 0

    def minute(self, t: datetime, area: str = AREA) -> None:
        self.store.write(_minute(area, t))

    def event(self, kind: str, alert_id: str, t: datetime, area: str = AREA, state: str = "open") -> dict:
        self.n += 1
        data = {"id": alert_id, "area": area, "rule": "high-any", "state": state,
                "opened_minute": _iso(t), "peak_ln_deci": 5.0 + self.n, "top": [{"mmsi": 247000000 + self.n}]}
        with self.engine.begin() as conn:
            conn.execute(store_schema.alert_events.insert().values(
                event_id=f"evt_{self.n}", alert_id=alert_id, area=area, type=kind, minute=t,
                data=json.dumps(data), created_at=datetime.now(UTC)))
        return {**data, "type": kind}

    def close(self) -> None:
        self.store.close()
        self.engine.dispose()


@pytest.fixture
def feed(tmp_path):
    f = Feed(tmp_path)
    for i in range(5):
        f.minute(T0 + timedelta(minutes=i))
    f.event("alert.opened", "al_old", T0 + timedelta(minutes=2))  # before any client: never sent live
    yield f
    f.close()


def _settings(url: str):
    return load_settings().with_overrides(store={"database_url": url}, api={"stream_poll_s": 0.05})


class Listener(threading.Thread):
    """An SSE client collecting ``(event, id, data)`` until it has ``alerts`` alert events."""

    def __init__(self, url: str, alerts: int, headers: dict | None = None) -> None:
        super().__init__(daemon=True)
        self.url, self.alerts, self.headers = url, alerts, headers
        self.events: list[tuple[str, str | None, dict]] = []
        self.first = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            deadline = time.monotonic() + TIMEOUT_S
            with httpx.Client(timeout=httpx.Timeout(5.0)) as client, \
                    client.stream("GET", self.url, headers=self.headers) as resp:
                assert resp.status_code == 200
                fields: dict[str, str] = {}
                for line in resp.iter_lines():
                    assert time.monotonic() < deadline, f"timed out with {self.events}"
                    if line.startswith(":"):
                        continue
                    if line:
                        name, _, value = line.partition(":")
                        fields[name] = value.removeprefix(" ")
                        continue
                    if "event" in fields:
                        self.events.append((fields["event"], fields.get("id"), json.loads(fields["data"])))
                        self.first.set()
                        if sum(e[0] == "alert" for e in self.events) >= self.alerts:
                            return
                    fields = {}
        except BaseException as exc:  # surfaced by the test
            self.error = exc
            self.first.set()


def _shape(events: list[tuple[str, str | None, dict]]) -> list[tuple]:
    return [("minute", i) if e == "minute" else ("alert", d["type"], d["id"]) for e, i, d in events]


def test_sse_alert_events_follow_their_minutes_in_order(feed):
    app = create_app(_settings(feed.url))
    with Served(app) as served:
        live = Listener(served.url(f"/api/v1/areas/{AREA}/stream"), alerts=4)
        live.start()
        assert live.first.wait(TIMEOUT_S) and live.error is None
        t = [T0 + timedelta(minutes=i) for i in range(20)]
        feed.minute(t[5])
        sent = [feed.event("alert.opened", "al_a", t[5])]
        time.sleep(0.2)
        feed.minute(t[6])
        sent.append(feed.event("alert.peak", "al_a", t[6]))
        feed.event("alert.opened", "al_socal", t[6], area="socal")  # another area's: not on this stream
        time.sleep(0.2)
        feed.minute(t[7])
        time.sleep(0.2)
        sent.append(feed.event("alert.closed", "al_a", t[17], state="closed"))  # a close after a gap: no minute
        time.sleep(0.2)
        feed.minute(t[8])
        sent.append(feed.event("alert.opened", "al_b", t[8]))
        live.join(TIMEOUT_S)
        assert live.error is None and not live.is_alive()
        # a client resuming after minute 4 gets the same minutes and the events of those minutes
        resumed = Listener(served.url(f"/api/v1/areas/{AREA}/stream"), alerts=4,
                           headers={"Last-Event-ID": _iso(t[4])})
        resumed.start()
        resumed.join(TIMEOUT_S)
        assert resumed.error is None and not resumed.is_alive()

    got = _shape(live.events)
    assert got == [
        ("minute", _iso(t[4])),
        ("minute", _iso(t[5])), ("alert", "alert.opened", "al_a"),
        ("minute", _iso(t[6])), ("alert", "alert.peak", "al_a"),
        ("minute", _iso(t[7])), ("alert", "alert.closed", "al_a"),
        ("minute", _iso(t[8])), ("alert", "alert.opened", "al_b"),
    ], got
    assert [d for e, _, d in live.events if e == "alert"] == sent  # data = the row's data plus its type
    assert all(i is None for e, i, _ in live.events if e == "alert")  # Last-Event-ID stays a minute
    # on resume every minute is already stored: an event goes out right after its minute, in seq order, so the
    # close (minute 17) holds back the opening of al_b (minute 8) until the batch's minutes are out
    assert _shape(resumed.events) == [
        ("minute", _iso(t[5])), ("alert", "alert.opened", "al_a"),
        ("minute", _iso(t[6])), ("alert", "alert.peak", "al_a"),
        ("minute", _iso(t[7])),
        ("minute", _iso(t[8])),
        ("alert", "alert.closed", "al_a"), ("alert", "alert.opened", "al_b"),
    ], _shape(resumed.events)
    assert [d for e, _, d in resumed.events if e == "alert"] == sent


def test_websocket_sends_alert_messages(feed):
    t = [T0 + timedelta(minutes=i) for i in range(10)]
    feed.minute(t[5])
    opened = feed.event("alert.opened", "al_w", t[5])
    feed.minute(t[6])
    closed = feed.event("alert.closed", "al_w", t[6], state="closed")
    app = create_app(_settings(feed.url))
    with TestClient(app, client=("127.0.0.1", 40000)) as c, \
            c.websocket_connect(f"/api/v1/areas/{AREA}/ws?after={_iso(t[4]).replace('+', '%2B')}") as ws:
        messages = [json.loads(ws.receive_text()) for _ in range(4)]
    assert [m.get("event", "minute") for m in messages] == ["minute", "alert", "minute", "alert"]
    assert [m["minute"] for m in messages if "event" not in m] == [_iso(t[5]), _iso(t[6])]
    assert [{k: v for k, v in m.items() if k != "event"} for m in messages if "event" in m] == [opened, closed]


def test_live_context_follows_each_new_minute(tmp_path):
    """/live's context is memoised per minute: a newly stored minute gets its own, against the baseline
    that now holds the previous one (counted here from the rows written)."""
    f = Feed(tmp_path)
    rows: list[tuple[datetime, float]] = []
    start = T0 - timedelta(days=2)
    frame = simulated_minutes(AREA, start, T0, keep_fraction=1.0, zero_fraction=0.0, seed=4)
    f.store.write(frame[list(store_schema.MINUTE_INPUT_COLUMNS)])
    rows += [(t.to_pydatetime(), float(v)) for t, v in zip(frame["minute"], frame["ln_deci"], strict=True)]
    settings = _settings(f.url).with_overrides(context={"min_baseline_minutes": 30})
    try:
        with TestClient(create_app(settings), client=("127.0.0.1", 40000)) as c:
            for i in range(3):
                t = T0 + timedelta(minutes=i)
                one = _minute(AREA, t)
                one["ln_deci"] = 10.0 - i  # far above the simulated baseline, then less so
                one["deci"] = float(np.exp(10.0 - i))
                f.store.write(one)
                body = c.get(f"/api/v1/areas/{AREA}/live").json()
                assert body["minute"] == _iso(t)
                hour = t.astimezone(ZoneInfo(TZ[AREA])).hour
                base = [v for s, v in rows
                        if t - timedelta(days=28) <= s < t and s.astimezone(ZoneInfo(TZ[AREA])).hour == hour]
                x = 10.0 - i
                pct = 100.0 * (sum(v < x for v in base) + 0.5 * sum(v == x for v in base)) / len(base)
                recent = [v for s, v in rows if t - timedelta(minutes=15) <= s < t]
                assert body["context"]["baseline_minutes"] == len(base)
                assert body["context"]["percentile"] == pytest.approx(pct, abs=1e-9)
                assert body["context"]["trend_15m"] == pytest.approx(x - sum(recent) / len(recent), abs=1e-9)
                assert body["context"]["level"] == ("high" if pct >= 99.0 else "elevated" if pct >= 90.0 else "normal")
                rows.append((t, x))
    finally:
        f.close()
