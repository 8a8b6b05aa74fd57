"""service.risk.monitor with webhook receivers on loopback: once per state change, signed, in order, never blocking."""

from __future__ import annotations

import json
import time

import pandas as pd
import sqlalchemy as sa
import standardwebhooks

from service.risk.monitor import RiskMonitor
from service.risk.webhooks import new_secret
from service.store import open_store
from tests.unit.test_risk_monitor import (
    EXPECTED_EVENTS,
    MIN,
    RULE_HOT,
    T0,
    alert_rows,
    events_of,
    hand_made,
    make_settings,
    minutes_df,
    ships_df,
)
from tests.unit.test_risk_webhooks import receivers, wait_for  # noqa: F401 - receivers is a fixture


def feed(store, monitor, minutes: range) -> list[float]:
    """The hand-made sequence's minutes, each written then observed; the seconds each observe took."""
    offsets, values, ships = hand_made()
    frame = minutes_df("messina", [T0 + m * MIN for m in offsets], values, ships)
    took = []
    for m in minutes:
        rows = frame.loc[frame["minute"] == pd.Timestamp(T0 + m * MIN, unit="ms", tz="UTC")]
        store.write(rows, ships_df(rows))
        t0 = time.perf_counter()
        monitor.observe(rows, ships_df(rows), until=T0 + (m + 1) * MIN)
        took.append(time.perf_counter() - t0)
    return took


def outbox_states(store) -> list[tuple[str, str, int]]:
    with store.sql.engine.connect() as conn:
        return [tuple(r) for r in conn.execute(sa.text("SELECT event_id, state, attempts FROM webhook_outbox ORDER BY seq"))]


def test_a_receiver_that_fails_twice_gets_each_change_once_signed_and_in_order(tmp_path, receivers):  # noqa: F811 - the fixture imported above
    receiver = receivers(fail=2)
    secret = new_secret()
    settings = make_settings(
        tmp_path, [RULE_HOT], webhooks=[{"url": receiver.url, "secret": secret}],
        alerts={"retry_min_s": 0.05, "retry_max_s": 0.2, "timeout_s": 2.0, "max_attempts": 5},
    )
    with open_store(settings) as store:
        monitor = RiskMonitor(settings, store, poll_s=0.05).start()
        try:
            feed(store, monitor, range(31))  # opened 4, peak 5, closed 13, opened 25, peak 26, closed 30
            events = alert_rows(store)[1]["events"]
            assert events_of(store) == EXPECTED_EVENTS[:6]
            assert wait_for(lambda: sum(s == 204 for s, _, _ in receiver.requests) == len(events))
        finally:
            assert monitor.stop(5.0)
        statuses = [s for s, _, _ in receiver.requests]
        assert statuses == [500, 500] + [204] * len(events)
        ids = [h["webhook-id"] for _, h, _ in receiver.requests]
        assert ids[:3] == [events[0]["event_id"]] * 3  # the same id on every retry
        assert ids[2:] == [e["event_id"] for e in events]  # each change once, in the stored order
        hook = standardwebhooks.Webhook(secret)
        for (_, headers, body), event in zip(receiver.requests[2:], events, strict=True):
            doc = hook.verify(body, headers)  # raises unless the signature is the standard one
            assert doc["type"] == event["type"]
            assert doc["data"] == json.loads(event["data"])
            assert doc["data"]["id"] == event["alert_id"]
        assert [s for _, s, _ in outbox_states(store)] == ["delivered"] * len(events)
        assert outbox_states(store)[0][2] == 2  # two failed attempts recorded
        d = monitor.delivery()
        assert (d["delivered"], d["retried"], d["failed"]) == (len(events), 2, 0)
        assert "HTTP Error 500" in (d["last_error"] or "")


def test_a_hanging_receiver_never_slows_observe(tmp_path, receivers):  # noqa: F811 - the fixture imported above
    receiver = receivers(hang=True)
    settings = make_settings(
        tmp_path, [RULE_HOT], webhooks=[{"url": receiver.url, "secret": new_secret()}],
        alerts={"retry_min_s": 0.05, "retry_max_s": 0.2, "timeout_s": 3.0},
    )
    with open_store(settings) as store:
        monitor = RiskMonitor(settings, store, poll_s=0.05).start()
        try:
            took = feed(store, monitor, range(61))
            assert receiver.requests == []  # the receiver has answered nothing yet
            assert events_of(store) == EXPECTED_EVENTS  # every minute evaluated while the receiver hangs
            assert max(took) < 0.5, f"slowest observe {max(took):.3f} s"
            assert sum(took) < 3.0  # all 61 observes together: less than the one POST's timeout
        finally:
            receiver.release.set()
            assert monitor.stop(5.0)
        assert outbox_states(store)[0][0] == alert_rows(store)[1]["events"][0]["event_id"]


def test_a_backfill_without_delivery_stores_episodes_and_queues_nothing(tmp_path, receivers):  # noqa: F811 - the fixture imported above
    receiver = receivers()
    settings = make_settings(tmp_path, [RULE_HOT], webhooks=[{"url": receiver.url, "secret": new_secret()}])
    offsets, values, ships = hand_made()
    frame = minutes_df("messina", [T0 + m * MIN for m in offsets], values, ships)
    with open_store(settings) as store:
        monitor = RiskMonitor(settings, store, deliver=False).start()
        store.write(frame, ships_df(frame))
        monitor.observe(frame, ships_df(frame), until=T0 + 60 * MIN)
        assert monitor.deliverer is None and monitor.stop()
        assert events_of(store) == EXPECTED_EVENTS
        assert outbox_states(store) == []
        # a later live run with delivery sends nothing of it (nothing was queued)
        live = RiskMonitor(settings, store, poll_s=0.05).start()
        time.sleep(0.3)
        assert live.stop(5.0)
    assert receiver.requests == []
