"""`deci report` end to end, and the same report from the API and from the stores.

The store is a real SQLite + Parquet store in tmp_path written through
``Store.write``; the API is the real application (``create_app``) in a
TestClient, and once a real ``deci serve`` process on a loopback port.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from starlette.testclient import TestClient

from service import reports
from service.api.app import create_app
from service.settings import load_settings
from service.store import open_store
from tests import config_files
from tests.api_helpers import wait_healthy
from tests.unit.test_reports import (
    AREA,
    TZ,
    assert_same_report,
    make_minutes,
    make_ships,
    make_stats,
)

PROJECT_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def store_config(tmp_path):
    cfg = config_files.write_config(tmp_path, [{"name": AREA, "bbox": config_files.MESSINA_BBOX, "timezone": TZ}])
    settings = load_settings(cfg)
    minutes = make_minutes()
    with open_store(settings) as store:
        store.write(minutes, make_ships(minutes), make_stats())
    return cfg, settings


def deci(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT), "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, "-m", "service", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize("period", [reports.Period.month("2016-02"), reports.Period.year(2016)], ids=["month", "year"])
def test_report_from_the_api_equals_report_from_the_stores(store_config, period):
    _, settings = store_config
    with TestClient(create_app(settings), client=("127.0.0.1", 40000)) as client:
        from_api = reports.summarise(reports.data_from_api(client, AREA, period, settings=settings))
    from_rows = reports.summarise(reports.data_from_store(settings, AREA, period))
    from_parquet = reports.summarise(reports.data_from_store(settings, AREA, period, source="parquet"))
    assert_same_report(from_api, from_rows)
    assert_same_report(from_api, from_parquet)
    assert from_api["total"]["minutes"] > 1000 and len(from_api["hour_of_day"]) == 24


def test_deci_report_writes_idempotent_files_and_fails_clearly_without_data(store_config, tmp_path):
    cfg, settings = store_config
    out = tmp_path / "reports" / "{area}" / "{period}"
    args = ("report", "--config", str(cfg), "--area", AREA, "--month", "2016-02", "--out", str(out))
    first = deci(*args, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    folder = tmp_path / "reports" / AREA / "2016-02"
    assert sorted(p.name for p in folder.iterdir()) == sorted(reports.REPORT_FILES)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    second = deci(*args, cwd=tmp_path)
    assert second.returncode == 0, second.stderr
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before

    # The file holds what the pandas path computes from the stored rows.
    expected = reports.summarise(reports.data_from_store(settings, AREA, reports.Period.month("2016-02")))
    assert_same_report(json.loads(before["report.json"]), json.loads(json.dumps(expected)))

    empty = deci("report", "--config", str(cfg), "--area", AREA, "--month", "2016-06", "--out", str(out), cwd=tmp_path)
    assert empty.returncode == 3
    assert "no stored minutes in 2016-06" in empty.stderr
    assert not (tmp_path / "reports" / AREA / "2016-06").exists()

    bad = deci("report", "--config", str(cfg), "--area", AREA, "--month", "2016-6", cwd=tmp_path)
    assert bad.returncode == 2 and "YYYY-MM" in bad.stderr
    unknown = deci("report", "--config", str(cfg), "--area", "nowhere", "--month", "2016-02", cwd=tmp_path)
    assert unknown.returncode == 2 and "unknown area 'nowhere'" in unknown.stderr


def test_deci_report_from_a_running_server_matches_the_store(store_config, tmp_path):
    cfg, settings = store_config
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}
    log_path = tmp_path / "server.log"
    log = log_path.open("w")
    server = subprocess.Popen(
        [sys.executable, "-m", "service", "serve", "--config", str(cfg), "--host", "127.0.0.1", "--port", str(port)],
        cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, server, timeout_s=30, output=lambda: log_path.read_text()[-2000:])
        via_api = deci("report", "--config", str(cfg), "--area", AREA, "--month", "2016-02", "--api", base,
                       "--out", str(tmp_path / "api"), cwd=tmp_path)
        assert via_api.returncode == 0, via_api.stderr
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=5)
        log.close()
    expected = reports.summarise(reports.data_from_store(settings, AREA, reports.Period.month("2016-02")))
    assert_same_report(json.loads((tmp_path / "api" / "report.json").read_text()), json.loads(json.dumps(expected)))


def test_report_of_real_ais_matches_the_rows_and_the_backfill_counters(tmp_path):
    """simpleais (Southern California, 2016-01-10): backfill, report, check against sqlite3 and the summary."""
    import sqlite3

    import numpy as np

    from tests.conftest import ais_corpus

    sample = ais_corpus("simpleais") / "sample.ais"
    db = tmp_path / "var" / "deci.sqlite"
    socal = {"name": "socal", "bbox": [-121.5, 32.0, -117.0, 34.6], "timezone": "America/Los_Angeles"}
    cfg = config_files.write_config(tmp_path, [socal])
    backfill = deci("backfill", "--config", str(cfg), "--no-progress", "--summary", str(tmp_path / "summary.json"),
                    str(sample), cwd=tmp_path)
    assert backfill.returncode == 0, backfill.stderr
    out = tmp_path / "out"
    run = deci("report", "--config", str(cfg), "--area", "socal", "--month", "2016-01", "--out", str(out), cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    report = json.loads((out / "report.json").read_text())

    with sqlite3.connect(db) as conn:
        ln = np.array([r[0] for r in conn.execute("SELECT ln_deci FROM minutes WHERE area = 'socal'")])
        n_ships = np.array([r[0] for r in conn.execute("SELECT n_ships FROM minutes WHERE area = 'socal'")])
        mmsis = conn.execute("SELECT COUNT(DISTINCT mmsi) FROM ships WHERE area = 'socal'").fetchone()[0]
    assert len(ln) > 0
    row = report["table10"][0]
    assert row["month"] == "2016-01" and row["minutes"] == len(ln)
    assert (row["max"], row["min"]) == (ln.max(), ln.min())
    assert row["mean"] == pytest.approx(ln.mean(), rel=1e-12)
    assert report["ships"]["max_n_ships"] == n_ships.max()
    assert report["ships"]["distinct_mmsi"] == mmsis > 0

    summary = json.loads((tmp_path / "summary.json").read_text())
    ingest = report["ingest"]
    assert (ingest["positions"], ingest["statics"], ingest["duplicates"]) == (
        summary["positions"], summary["statics"], summary["duplicates"])
    assert ingest["rejects_by_reason"] == summary["rejected"]
    assert ingest["rejected"] == sum(summary["rejected"].values())
    html = (out / "report.html").read_text()
    assert "socal" in html and "America/Los_Angeles" in html
