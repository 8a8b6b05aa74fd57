"""The shipped Prometheus alerting rules (config/prometheus/deci-alerts.yml): their structure, and that
every metric they name is one a real /metrics scrape of the API exposes."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
import sqlalchemy as sa
import yaml

from service.api.app import create_app
from service.settings import load_settings
from service.store import Store
from service.store import schema as store_schema
from tests.api_helpers import TestClient, simulated_minutes

RULES = Path(__file__).resolve().parents[2] / "config" / "prometheus" / "deci-alerts.yml"
DURATION = re.compile(r"^([0-9]+(ms|s|m|h|d|w|y))+$")
RULE_KEYS = {"alert", "expr", "for", "labels", "annotations", "keep_firing_for"}
METRIC = re.compile(r"\b(deci_[a-z_]+)\b")


def _doc() -> dict:
    return yaml.safe_load(RULES.read_text(encoding="utf-8"))


def test_rule_file_has_the_prometheus_structure():
    doc = _doc()
    assert set(doc) == {"groups"} and isinstance(doc["groups"], list) and doc["groups"]
    names = [g["name"] for g in doc["groups"]]
    assert len(set(names)) == len(names)
    alerts = []
    for group in doc["groups"]:
        assert set(group) <= {"name", "interval", "rules", "limit"} and group["rules"]
        for rule in group["rules"]:
            assert set(rule) <= RULE_KEYS, set(rule) - RULE_KEYS
            assert re.fullmatch(r"[A-Z][A-Za-z0-9]+", rule["alert"]), rule["alert"]
            assert isinstance(rule["expr"], str) and rule["expr"].strip()
            assert DURATION.match(str(rule["for"])), rule["for"]
            assert isinstance(rule["labels"], dict) and rule["labels"]["severity"] in {"warning", "critical"}
            assert all(isinstance(v, str) for v in rule["labels"].values())
            assert isinstance(rule["annotations"], dict) and rule["annotations"]["summary"]
            for text in rule["annotations"].values():
                assert text.count("{{") == text.count("}}"), text
            alerts.append(rule["alert"])
    assert len(set(alerts)) == len(alerts)
    exprs = " ".join(r["expr"] for g in doc["groups"] for r in g["rules"])
    for gauge in ("deci_area_level", "deci_alerts_open", "deci_webhook_deliveries_total"):
        assert gauge in exprs, gauge


def test_every_metric_in_the_rules_is_exposed(tmp_path):
    url = f"sqlite:///{tmp_path / 'deci.sqlite'}"
    store = Store.open(data_dir=tmp_path, database_url=url, area_timezones={"messina": "Europe/Rome"})
    t0 = datetime(2026, 3, 1, tzinfo=UTC)
    frame = simulated_minutes("messina", t0, t0 + timedelta(hours=2), keep_fraction=1.0)
    store.write(frame[list(store_schema.MINUTE_INPUT_COLUMNS)])
    store.close()
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        conn.execute(store_schema.alerts.insert().values(
            id="al_1", area="messina", rule="high-any", state="open", opened_minute=t0, peak_minute=t0,
            peak_ln_deci=1.0, top="[]", updated_at=t0))
        conn.execute(store_schema.webhook_outbox.insert().values(
            event_id="msg_1", url="https://example.org/h", body="{}", state="pending", attempts=0,
            next_attempt_s=0.0, created_at=t0))
    engine.dispose()
    settings = load_settings().with_overrides(store={"database_url": url, "data_dir": str(tmp_path)})
    with TestClient(create_app(settings), client=("127.0.0.1", 40000)) as client:
        text = client.get("/metrics").text
    exposed = {line.split("{")[0].split(" ")[0] for line in text.splitlines() if line and not line.startswith("#")}
    named = {m for g in _doc()["groups"] for r in g["rules"] for m in METRIC.findall(r["expr"])}
    assert named and named <= exposed, named - exposed


def test_promtool_accepts_the_rules():
    promtool = shutil.which("promtool") or shutil.which("promtool", path=str(Path(sys.executable).parent))
    if promtool is None:
        pytest.skip("promtool is not installed (Prometheus's own checker); the structure test above still runs")
    out = subprocess.run([promtool, "check", "rules", str(RULES)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
