"""/metrics: figures counted in-process by the worker hooks, and ingest_stats read from the store."""

from __future__ import annotations

import json
import re
from datetime import UTC, datetime, timedelta

from service import metrics
from service.api.app import create_app
from service.settings import load_settings
from service.store import schema
from tests.api_helpers import TestClient, create_store


def _value(text: str, name: str, default: float | None = None, **labels: str) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    pattern = re.compile(rf"^{re.escape(name)}\{{{re.escape(want)}\}} (\S+)$" if labels else rf"^{re.escape(name)} (\S+)$",
                         re.M)
    m = pattern.search(text)
    if m is None and default is not None:
        return default
    assert m, f"{name}{{{want}}} not in metrics"
    return float(m.group(1))


def test_worker_hooks_and_store_figures(tmp_path):
    url = f"sqlite:///{tmp_path / 'm.sqlite'}"
    engine = create_store(url)
    now = datetime.now(UTC).replace(second=0, microsecond=0)
    rows = [
        {"source": "live:tcp://127.0.0.1:1", "minute": now - timedelta(minutes=k), "messages": 100 + k, "positions": 90,
         "statics": 5, "duplicates": 1, "late": 0, "rejected": 3, "rejects_json": json.dumps({"bad_checksum": 2, "bad_mmsi": 1})}
        for k in range(3)
    ] + [  # older than the window, or a replay's minutes hours ahead of the clock: not counted
        {"source": "live:tcp://127.0.0.1:1", "minute": now + offset, "messages": 10_000, "positions": 1,
         "statics": 0, "duplicates": 0, "late": 0, "rejected": 500, "rejects_json": json.dumps({"bad_checksum": 500})}
        for offset in (-timedelta(hours=3), timedelta(hours=5))
    ]
    with engine.begin() as conn:
        conn.execute(schema.ingest_stats.insert(), rows)
    engine.dispose()
    app = create_app(load_settings().with_overrides(store={"database_url": url}))
    with TestClient(app, client=("127.0.0.1", 1)) as c:
        before = c.get("/metrics").text
        base_minutes = _value(before, "deci_minutes_computed_total", default=0.0, area="solent")
        metrics.minute_computed("solent", 2)
        metrics.ingest_counted("unit-test-source", messages=7, positions=5, rejects={"bad_mmsi": 2, "late": 0})
        metrics.feed_lag("solent", 1.5)
        text = c.get("/metrics").text
    assert _value(text, "deci_minutes_computed_total", area="solent") == base_minutes + 2
    assert _value(text, "deci_ingest_messages_total", source="unit-test-source") == 7
    assert _value(text, "deci_ingest_positions_total", source="unit-test-source") == 5
    assert _value(text, "deci_feed_lag_seconds", area="solent") == 1.5
    src = "live:tcp://127.0.0.1:1"
    assert _value(text, "deci_store_ingest_messages_last_hour", source=src) == 100 + 101 + 102
    assert _value(text, "deci_store_ingest_rejected_last_hour", source=src) == 9
    assert _value(text, "deci_store_ingest_rejects_last_hour", reason="bad_checksum") == 6
    assert _value(text, "deci_store_ingest_rejects_last_hour", reason="bad_mmsi") == 3
    assert _value(text, "deci_store_up") == 1
    assert text.count('deci_http_requests_total{method="GET",route="/metrics",status="200"}') == 1
    assert 'deci_http_request_duration_seconds_count{method="GET",route="/metrics"}' in text
    assert "_created" not in text  # no *_created series (see service.metrics)


def test_readyz_and_metrics_read_the_store_once_per_write(tmp_path):
    url = f"sqlite:///{tmp_path / 'f.sqlite'}"
    engine = create_store(url)
    now = datetime.now(UTC).replace(second=0, microsecond=0)

    def stats(messages: int) -> dict:
        return {"source": "facts-test", "minute": now, "messages": messages, "positions": 1, "statics": 0,
                "duplicates": 0, "late": 0, "rejected": 0, "rejects_json": "{}"}

    with engine.begin() as conn:
        conn.execute(schema.ingest_stats.insert(), [stats(5)])
    # a TTL far longer than the test: only a write makes the figures be read again
    app = create_app(load_settings().with_overrides(store={"database_url": url}, api={"stream_poll_s": 600.0}))
    facts = app.state.deci.facts
    with TestClient(app, client=("127.0.0.1", 1)) as c:
        texts = [c.get("/metrics").text for _ in range(5)]
        ready = [c.get("/readyz").status_code for _ in range(5)]
        assert facts.reads == 2  # one read for /metrics, one for /readyz
        assert all(_value(t, "deci_store_ingest_messages_last_hour", source="facts-test") == 5 for t in texts)
        assert set(ready) == {503}  # no minute stored: not ready, every time, from the same facts
        with engine.begin() as conn:
            conn.execute(schema.ingest_stats.insert(), [{**stats(7), "minute": now - timedelta(minutes=1)}])
        text = c.get("/metrics").text
        assert _value(text, "deci_store_ingest_messages_last_hour", source="facts-test") == 12
        assert facts.reads == 3
    engine.dispose()
