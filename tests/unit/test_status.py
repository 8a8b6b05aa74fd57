"""Component health across processes: heartbeat files, the worst state wins, /readyz and /metrics."""

from __future__ import annotations

import json
import os
import time
from datetime import UTC, datetime, timedelta

import pytest

from service import status
from service.api.app import create_app
from service.settings import load_settings
from tests.api_helpers import TestClient, assert_api_error, fill_store, simulated_minutes

AREA = "messina"


def test_a_state_keeps_its_since_until_it_changes(tmp_path):
    board = status.StatusBoard(tmp_path, process="w1")
    board.set("source:a", "degraded", "reconnecting")
    first = board.snapshot()["source:a"].since_s
    time.sleep(0.01)
    board.set("source:a", "degraded", "reconnecting, attempt 2")
    assert board.snapshot()["source:a"].since_s == first
    board.set("source:a", "down", "refused")
    assert board.snapshot()["source:a"].since_s > first
    with pytest.raises(ValueError, match="state must be one of"):
        board.set("source:a", "broken")


def test_other_processes_are_read_from_their_files_and_the_worst_state_wins(tmp_path):
    worker = status.StatusBoard(tmp_path, process="worker-1")
    worker.set("source:tcp", "down", "connection refused")
    worker.ok("store", "writing")
    api = status.StatusBoard(tmp_path, process="api-1")
    api.ok("source:tcp")
    seen = status.read_status(tmp_path, api)
    assert seen["source:tcp"].state == "down" and seen["source:tcp"].process == "worker-1"
    assert seen["store"].state == "ok"
    on_disk = json.loads((tmp_path / "worker-1.json").read_text())
    assert on_disk["pid"] == os.getpid() and len(on_disk["components"]) == 2
    worker.close()
    assert status.read_status(tmp_path, api)["source:tcp"].state == "ok"


def test_stale_and_broken_files_are_ignored(tmp_path):
    gone = status.StatusBoard(tmp_path, process="gone")
    gone.set("source:x", "down", "refused")
    payload = json.loads((tmp_path / "gone.json").read_text())
    payload["written_s"] -= status.STALE_AFTER_S + 1
    (tmp_path / "gone.json").write_text(json.dumps(payload))
    (tmp_path / "junk.json").write_text("{not json")
    assert status.read_status(tmp_path) == {}


def test_an_unwritable_folder_keeps_the_board_in_process(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("")
    board = status.StatusBoard(blocker / "status", process="w")  # a folder below a file: cannot exist
    board.set("store", "down", "read-only")
    board.set("store", "down", "read-only")
    assert board.snapshot()["store"].state == "down"
    assert sum("cannot write" in r.getMessage() for r in caplog.records) == 1  # said once, not per write


@pytest.fixture
def fresh_settings(tmp_path):
    url = f"sqlite:///{tmp_path / 'deci.sqlite'}"
    now = datetime.now(UTC).replace(second=0, microsecond=0)
    fill_store(url, simulated_minutes(AREA, now - timedelta(minutes=5), now, keep_fraction=1.0),
               {AREA: "Europe/Rome"}).dispose()
    return load_settings().with_overrides(store={"database_url": url, "data_dir": str(tmp_path / "var")})


def test_readyz_and_metrics_show_a_worker_component_that_is_down(fresh_settings):
    folder = status.status_dir(fresh_settings)
    with TestClient(create_app(fresh_settings), client=("127.0.0.1", 40011)) as c:
        assert c.get("/readyz").status_code == 200
        worker = status.StatusBoard(folder, process="worker-77")
        worker.set("source:tcp://127.0.0.1:9", "down", "connection refused")
        body = assert_api_error(c.get("/readyz"), 503, "not_ready")
        assert "source:tcp://127.0.0.1:9" in body["message"] and "connection refused" in body["message"]
        comp = body["details"]["components"]["source:tcp://127.0.0.1:9"]
        assert comp["state"] == "down" and comp["process"] == "worker-77"
        text = c.get("/metrics").text
        assert 'deci_component_up{component="source:tcp://127.0.0.1:9",state="down"} 0.0' in text
        worker.ok("source:tcp://127.0.0.1:9", "connected")
        ready = c.get("/readyz")
        assert ready.status_code == 200, ready.text
        assert ready.json()["components"]["source:tcp://127.0.0.1:9"]["state"] == "ok"
        assert 'deci_component_up{component="source:tcp://127.0.0.1:9",state="ok"} 1.0' in c.get("/metrics").text
