"""The README's main job, `deci run`, as a user starts it: a real process, real HTTP, a clean stop."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import httpx

PROJECT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_deci_run_serves_live_minutes_from_the_built_in_feed_and_stops_cleanly(tmp_path: Path) -> None:
    port = free_port()
    cfg = tmp_path / "deci.toml"
    cfg.write_text(textwrap.dedent(f"""
        [store]
        data_dir = "{tmp_path / 'var'}"
        database_url = "sqlite:///{tmp_path / 'var' / 'deci.sqlite'}"
        [simulate]
        ships = 20
        [[areas]]
        name = "messina"
        bbox = [15.45, 37.90, 15.80, 38.35]
        timezone = "Europe/Rome"
    """), encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": str(PROJECT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "run", "--config", str(cfg), "--warmup", "5", "--port", str(port)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        live = None
        deadline = time.monotonic() + 90
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as client:
            while time.monotonic() < deadline and proc.poll() is None:
                try:
                    r = client.get("/api/v1/areas/messina/live")
                except httpx.TransportError:
                    time.sleep(0.3)
                    continue
                if r.status_code == 200:
                    live = r.json()
                    break
                time.sleep(0.3)
            assert live is not None, "no live minute within 90 s"
            assert live["n_ships"] > 0 and live["minute"].endswith("+00:00")
            # The warm-up minutes lie in the last five minutes, so the newest is at most a few minutes old.
            assert 0 <= live["age_s"] < 6 * 60
            page = client.get("/")
            assert page.status_code == 200 and "<html" in page.text.lower()
            assert (tmp_path / "var" / "parquet").is_dir()
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 130, out  # the shell's code for an interrupted command, after a clean shutdown
        assert "dashboard and API on http://127.0.0.1:" in out
        assert "Application shutdown complete" in out and "Traceback" not in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
