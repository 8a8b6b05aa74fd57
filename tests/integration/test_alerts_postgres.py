"""The alert tables' writer, reads and outbox on SQLite and on a real PostgreSQL server (tests.pgserver),
and the risk monitor's episodes the same on both."""

from __future__ import annotations

import json

import pytest
import sqlalchemy as sa

from service.risk.alerts import AlertEngine, AlertMinute, AlertRule
from service.risk.webhooks import Webhook, outbox_messages
from service.store import open_store
from tests.pgserver import new_store_url, postgres_url  # noqa: F401
from tests.unit.test_risk_monitor import (
    EXPECTED_EPISODES,
    EXPECTED_EVENTS,
    MIN,
    RULE_HOT,
    T0,
    episodes_of,
    events_of,
    make_settings,
    minutes_df,
    run_hand_made,
)

HOOKS = [Webhook("http://127.0.0.1:9/a", "whsec_" + "A" * 43), Webhook("http://127.0.0.1:9/b", "whsec_" + "B" * 43)]


def engine_events():
    """opened at 1 (from 0), peak at 2, closed at 5, of rule hot in messina; and one opened in socal."""
    eng = AlertEngine([AlertRule("hot", above_ln_deci=5.0, for_minutes=2, clear_minutes=3)])
    seq = [("messina", 0, 6.0), ("messina", 1, 6.0), ("messina", 2, 7.0), ("messina", 5, 1.0),
           ("socal", 0, 6.0), ("socal", 1, 6.5)]
    return eng.run((a, AlertMinute(T0 + i * MIN, x, 3, "normal", 42.0, ({"mmsi": 7, "share": 1.0},))) for a, i, x in seq)


def table(store, sql):
    with store.sql.engine.connect() as conn:
        return [tuple(r) for r in conn.execute(sa.text(sql))]


def test_record_alert_changes_is_one_idempotent_write(tmp_path, new_store_url):  # noqa: F811 - fixture
    settings = make_settings(tmp_path, [RULE_HOT], database_url=new_store_url(tmp_path))
    events = engine_events()
    assert [e.kind for e in events] == ["opened", "peak", "closed", "opened"]
    episodes = [e.episode for e in events]
    rows = outbox_messages(events, HOOKS)
    with open_store(settings) as store:
        writes_before = int(store.sql.get_meta("writes") or 0)
        store.record_alert_changes(episodes, events, rows, {"version": 1, "tracks": [], "through_ms": {"messina": 5}})
        # the same changes again (a replay after a restart): nothing is duplicated
        store.record_alert_changes(episodes, events, rows, {"version": 1, "tracks": [], "through_ms": {"messina": 6}})
        assert store.alert_state() == {"version": 1, "tracks": [], "through_ms": {"messina": 6}}
        assert int(store.sql.get_meta("writes") or 0) == writes_before + 2
        alerts = table(store, "SELECT id, area, state, peak_ln_deci, peak_percentile, top FROM alerts ORDER BY area")
        assert alerts == [
            (events[2].episode.id, "messina", "closed", 7.0, 42.0, json.dumps([{"mmsi": 7, "share": 1.0}], separators=(",", ":"))),
            (events[3].episode.id, "socal", "open", 6.5, 42.0, '[{"mmsi":7,"share":1.0}]'),
        ]
        stored = table(store, "SELECT event_id, type, alert_id FROM alert_events ORDER BY seq")
        assert stored == [(e.id, e.type, e.episode.id) for e in events]
        data = table(store, "SELECT data FROM alert_events ORDER BY seq")
        assert [json.loads(d) for (d,) in data] == [e.episode.as_dict() for e in events]
        queued = table(store, "SELECT event_id, url, state, attempts FROM webhook_outbox ORDER BY seq")
        assert queued == [(e.id, h.url, "pending", 0) for e in events for h in HOOKS]
        # the reads the monitor starts from
        assert [e.id for e in store.open_alerts()] == [events[3].episode.id]
        assert store.open_alerts("messina") == []
        latest = store.latest_alerts()
        assert latest == sorted([events[2].episode, events[3].episode], key=lambda e: e.area)
        assert store.newest_minute_ms("messina") is None
        store.write(minutes_df("messina", [T0, T0 + 3 * MIN], [1.0, 2.0]))
        assert store.newest_minute_ms("messina") == T0 + 3 * MIN
        assert store.newest_minute_ms("messina", before_ms=T0 + 3 * MIN) == T0


def test_the_sql_outbox_keeps_order_attempts_and_states(tmp_path, new_store_url):  # noqa: F811 - fixture
    settings = make_settings(tmp_path, [RULE_HOT], database_url=new_store_url(tmp_path))
    events = engine_events()
    rows = outbox_messages(events, HOOKS[:1])
    with open_store(settings) as store:
        store.record_alert_changes([e.episode for e in events], events, rows, "{}", )
        outbox = store.outbox()
        pending = outbox.pending(10)
        assert [(m.msg_id, m.url, m.body) for m in pending] == rows
        assert [m.seq for m in pending] == sorted(m.seq for m in pending)
        assert outbox.pending(2) == pending[:2]
        outbox.mark_failed(pending[0].seq, 1, 1234.5, "http://127.0.0.1:9/a: HTTP Error 500")
        outbox.mark_delivered(pending[1].seq, 1000.0)
        outbox.mark_failed(pending[2].seq, 8, None, "given up")
        after = outbox.pending(10)
        assert [m.seq for m in after] == [pending[0].seq, pending[3].seq]
        assert (after[0].attempts, after[0].next_attempt_s) == (1, 1234.5)
        assert outbox.counts() == {"pending": 2, "delivered": 1, "failed": 1}
        errors = table(store, "SELECT last_error FROM webhook_outbox ORDER BY seq")
        assert errors[0] == ("http://127.0.0.1:9/a: HTTP Error 500",) and errors[2] == ("given up",)


@pytest.mark.parametrize("style", ["batch", "live"])
def test_the_monitor_gives_the_hand_made_episodes_on_both_backends(tmp_path, new_store_url, style):  # noqa: F811
    settings = make_settings(tmp_path, [RULE_HOT], database_url=new_store_url(tmp_path))
    with open_store(settings) as store:
        run_hand_made(settings, store, style, restart_at=20)  # live: a restart in the middle
        assert episodes_of(store) == EXPECTED_EPISODES
        assert events_of(store) == EXPECTED_EVENTS
