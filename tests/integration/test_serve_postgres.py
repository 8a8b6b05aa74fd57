"""Two `deci serve` processes on one PostgreSQL store while `deci ingest` writes it.

The set-up of several API replicas (docker/compose.yaml): two real uvicorn
processes on loopback ports serve one PostgreSQL database while the live worker
replays a simulated feed into it (`deci ingest --source replay:...`). Both
must answer every request with 200 while the minutes arrive, never show a
minute count that goes back, log no error, and at the end serve a /monthly
equal to the aggregate computed here from the minutes table with pandas.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pandas as pd
import pytest
import sqlalchemy as sa

from ingest.simulate import simulate
from service.store import Store
from tests.api_helpers import pandas_monthly, read_minutes_frame
from tests.pgserver import create_database, postgres_url  # noqa: F401

pytestmark = pytest.mark.postgres

AREA = "messina"
TZ = "Europe/Rome"
BBOX = [15.45, 37.90, 15.80, 38.35]
FEED_START_MS = 1_514_764_800_000  # 2018-01-01T00:00Z
FEED_MINUTES = 20
REPLAY_SPEED = 200  # 20 feed minutes in about 6 s
START_TIMEOUT_S = 30.0
RUN_TIMEOUT_S = 60.0
SETTLE_TIMEOUT_S = 10.0
POLL_S = 0.05


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _deci(args: list[str], log: Path) -> subprocess.Popen:
    handle = log.open("w", encoding="utf-8")
    try:
        return subprocess.Popen([sys.executable, "-m", "service", *args], stdout=handle,
                                stderr=subprocess.STDOUT, text=True)
    finally:
        handle.close()  # the child keeps its own descriptor


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _wait_for(check, what: str, timeout_s: float, procs: list[tuple[subprocess.Popen, Path]]) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        for proc, log in procs:
            assert proc.poll() is None, f"{what}: a process ended early:\n{log.read_text()[-2000:]}"
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s} s"
        time.sleep(0.1)


def _stored_count(engine: sa.Engine) -> int:
    with engine.connect() as conn:
        return int(conn.execute(sa.text("SELECT count(*) FROM minutes")).scalar_one())


def _healthy(base: str) -> bool:
    try:
        return httpx.get(base + "/healthz", timeout=1.0).status_code == 200
    except httpx.TransportError:
        return False


def _error_lines(log: Path) -> list[str]:
    return [ln for ln in log.read_text(encoding="utf-8").splitlines()
            if "Traceback" in ln or "ERROR" in ln or "Exception" in ln]


def test_two_api_processes_follow_one_worker_on_postgres(tmp_path: Path, postgres_url) -> None:  # noqa: F811
    url = create_database(postgres_url)
    feed = tmp_path / "feed.nmea"
    lines = [ln for _, ln in simulate(BBOX, ships=20, seed=3, start_ms=FEED_START_MS, duration_s=FEED_MINUTES * 60)]
    feed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    config = tmp_path / "deci.toml"
    config.write_text(
        f'[store]\ndata_dir = "{tmp_path / "var"}"\ndatabase_url = "{url}"\n'
        "[api]\nstream_poll_s = 0.2\n"
        f'[[areas]]\nname = "{AREA}"\nbbox = {BBOX}\ntimezone = "{TZ}"\n',
        encoding="utf-8",
    )
    # the empty store first (tables, recorded time zone), so that the servers start on it
    Store.open(data_dir=tmp_path / "var", database_url=url, area_timezones={AREA: TZ}).close()
    engine = sa.create_engine(url)
    procs: list[tuple[subprocess.Popen, Path]] = []
    try:
        bases = []
        for i in range(2):
            port = _free_port()
            log = tmp_path / f"serve-{i}.log"
            procs.append((_deci(["serve", "--config", str(config), "--port", str(port)], log), log))
            bases.append(f"http://127.0.0.1:{port}")
        servers = list(procs)
        _wait_for(lambda: all(_healthy(b) for b in bases), "both servers healthy", START_TIMEOUT_S, servers)

        worker_log = tmp_path / "ingest.log"
        worker = _deci(["ingest", "--config", str(config), "--source", f"replay:{feed}?speed={REPLAY_SPEED}"],
                       worker_log)
        procs.append((worker, worker_log))
        _wait_for(lambda: _stored_count(engine) > 0, "first minute stored", START_TIMEOUT_S, procs)

        seen: dict[str, list[tuple[str, int]]] = {b: [] for b in bases}  # (live minute, monthly minutes)
        statuses: list[int] = []
        clients = [httpx.Client(base_url=b, timeout=10.0) for b in bases]
        try:
            def poll() -> None:
                for base, client in zip(bases, clients, strict=True):
                    live = client.get(f"/api/v1/areas/{AREA}/live")
                    monthly = client.get(f"/api/v1/areas/{AREA}/monthly")
                    statuses.extend([live.status_code, monthly.status_code])
                    if live.status_code == 200 and monthly.status_code == 200:
                        total = sum(m["minutes"] for m in monthly.json()["items"])
                        seen[base].append((live.json()["minute"], total))

            deadline = time.monotonic() + RUN_TIMEOUT_S
            while worker.poll() is None:
                assert time.monotonic() < deadline, "the worker did not finish the replay in time"
                for proc, log in servers:
                    assert proc.poll() is None, log.read_text()[-2000:]
                poll()
                time.sleep(POLL_S)
            assert worker.returncode == 0, worker_log.read_text()[-2000:]

            frame = read_minutes_frame(engine, AREA)
            assert len(frame) == FEED_MINUTES  # independent of the API: every replayed minute is stored
            last = frame["minute"].iloc[-1].isoformat()
            settle = time.monotonic() + SETTLE_TIMEOUT_S
            while not all(seen[b] and seen[b][-1] == (last, len(frame)) for b in bases):
                assert time.monotonic() < settle, {b: seen[b][-1:] for b in bases}
                poll()
                time.sleep(POLL_S)

            assert statuses and set(statuses) == {200}
            for base in bases:
                minutes_seen = [m for m, _ in seen[base]]
                totals = [t for _, t in seen[base]]
                assert minutes_seen == sorted(minutes_seen), base
                assert totals == sorted(totals), base
                assert len(set(totals)) >= 3, (base, sorted(set(totals)))  # it watched the minutes arrive
            for scale in ("log", "linear"):
                want = pandas_monthly(frame, TZ, scale)
                for client in clients:
                    got = client.get(f"/api/v1/areas/{AREA}/monthly", params={"scale": scale}).json()["items"]
                    assert [g["month"] for g in got] == want["month"].tolist()
                    assert [g["minutes"] for g in got] == want["minutes"].tolist()
                    for key in ("max", "min", "mean"):
                        assert [g[key] for g in got] == pytest.approx(want[key].tolist(), rel=1e-12, abs=1e-12)
        finally:
            for client in clients:
                client.close()
    finally:
        for proc, _ in reversed(procs):
            _stop(proc)
        engine.dispose()

    for _, log in procs:
        assert _error_lines(log) == [], log.read_text()[-2000:]
    for proc, log in servers:
        assert proc.returncode == 130, log.read_text()[-2000:]  # a clean stop on SIGINT
        assert "Application shutdown complete" in log.read_text()
    assert pd.Timestamp(last) == pd.Timestamp(FEED_START_MS + (FEED_MINUTES - 1) * 60_000, unit="ms", tz="UTC")
