"""The real server process: `python -m service serve --config C --port P` on loopback, spoken to over HTTP."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime

import httpx
import pytest

from tests.api_helpers import fill_store, pandas_monthly, simulated_minutes, wait_healthy

START_TIMEOUT_S = 30.0
AREA = "messina"
TZ = "Europe/Rome"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def server(tmp_path):
    db = tmp_path / "deci.sqlite"
    frame = simulated_minutes(AREA, datetime(2026, 3, 1, tzinfo=UTC), datetime(2026, 3, 3, tzinfo=UTC))
    fill_store(f"sqlite:///{db}", frame, {AREA: TZ}).dispose()
    config = tmp_path / "deci.toml"
    config.write_text(
        f'[store]\ndata_dir = "{tmp_path}"\ndatabase_url = "sqlite:///{db}"\n'
        '[api]\nstream_poll_s = 0.1\n'
        f'[[areas]]\nname = "{AREA}"\nbbox = [15.45, 37.90, 15.80, 38.35]\ntimezone = "{TZ}"\n',
        encoding="utf-8",
    )
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "serve", "--config", str(config), "--port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    base = f"http://127.0.0.1:{port}"
    wait_healthy(base, proc, timeout_s=START_TIMEOUT_S, output=lambda: proc.communicate()[1])
    try:
        yield base, proc, frame
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)


def test_real_server_answers_and_stops_cleanly(server):
    base, proc, frame = server
    with httpx.Client(base_url=base, timeout=5.0) as c:
        areas = c.get("/api/v1/areas").json()
        assert [a["name"] for a in areas] == [AREA]
        live = c.get(f"/api/v1/areas/{AREA}/live").json()
        assert live["minute"] == frame["minute"].iloc[-1].isoformat()
        monthly = c.get(f"/api/v1/areas/{AREA}/monthly").json()["items"]
        want = pandas_monthly(frame, TZ)
        assert [m["minutes"] for m in monthly] == want["minutes"].tolist()
        assert [m["mean"] for m in monthly] == pytest.approx(want["mean"].tolist(), rel=1e-12)
        assert "deci_http_requests_total" in c.get("/metrics").text
        assert c.get("/docs").status_code == 200

    # an open SSE stream must not keep the server from stopping
    first_event = threading.Event()

    def listen() -> None:
        try:
            with httpx.stream("GET", f"{base}/api/v1/areas/{AREA}/stream", timeout=10.0) as resp:
                for line in resp.iter_lines():
                    if line.startswith("id:"):
                        first_event.set()
        except httpx.HTTPError:
            pass

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    assert first_event.wait(10.0)
    stopped_at = time.monotonic()
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=15)
    assert time.monotonic() - stopped_at < 5.0
    listener.join(10.0)
    assert not listener.is_alive()
    err = proc.stderr.read()
    assert proc.returncode == 130, err  # uvicorn re-raises SIGINT after a clean shutdown: `deci` reports 130
    assert "Application shutdown complete" in err and "Traceback" not in err
    assert "loopback clients only" in err
