"""`deci serve` and `deci run` on loopback: a busy port is refused before start-up, -q quiets them,
and `deci report --api` prints no HTTP client log lines without -v. Real processes and a real store."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.settings import load_settings
from service.store import open_store
from tests import config_files
from tests.api_helpers import wait_healthy
from tests.unit.test_reports import AREA, TZ, make_minutes, make_ships, make_stats

PROJECT_ROOT = Path(__file__).resolve().parents[2]


def env() -> dict[str, str]:
    out = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT), "MPLBACKEND": "Agg"}
    out.pop("DECI_CONFIG", None)
    return out


def deci(*args: str, cwd: Path, timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service", *args], cwd=cwd, env=env(), capture_output=True,
                          text=True, timeout=timeout_s, check=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def store_config(tmp_path) -> Path:
    cfg = config_files.write_config(tmp_path, [{"name": AREA, "bbox": config_files.MESSINA_BBOX, "timezone": TZ}])
    minutes = make_minutes()
    with open_store(load_settings(cfg)) as store:
        store.write(minutes, make_ships(minutes), make_stats())
    return cfg


def start_serve(cfg: Path, port: int, cwd: Path, *extra: str) -> tuple[subprocess.Popen[bytes], Path]:
    log_path = cwd / f"serve-{port}.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "service", "serve", "--config", str(cfg), "--host", "127.0.0.1",
             "--port", str(port), *extra], cwd=cwd, env=env(), stdout=log, stderr=subprocess.STDOUT,
        )
    wait_healthy(f"http://127.0.0.1:{port}", proc, timeout_s=60, output=lambda: log_path.read_text()[-2000:])
    return proc, log_path


def stop(proc: subprocess.Popen[bytes]) -> int:
    proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(timeout=5)


@pytest.fixture
def running(store_config, tmp_path) -> Iterator[tuple[Path, int, Path]]:
    port = free_port()
    proc, log = start_serve(store_config, port, tmp_path)
    try:
        yield store_config, port, log
    finally:
        stop(proc)


@pytest.mark.parametrize("command", ["serve", "run"])
def test_a_second_server_on_a_busy_port_says_how_to_pick_another(running, tmp_path, command) -> None:
    cfg, port, _ = running
    done = deci(command, "--config", str(cfg), "--port", str(port), cwd=tmp_path, timeout_s=60)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "dashboard and API on" not in done.stdout and "Traceback" not in done.stderr
    assert "Errno 98" not in done.stderr and "Application startup" not in done.stderr
    error = done.stderr.strip().splitlines()
    assert len(error) == 1 and error[0].startswith(f"deci {command}: error: port {port} ")
    assert "--port" in error[0] and "DECI_API__PORT" in error[0]
    # The environment variable it names is the one that works.
    other = free_port()
    moved = subprocess.Popen([sys.executable, "-m", "service", command, "--config", str(cfg)], cwd=tmp_path,
                             env={**env(), "DECI_API__PORT": str(other)}, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        wait_healthy(f"http://127.0.0.1:{other}", moved, timeout_s=60)
    finally:
        stop(moved)


def test_serve_logs_routine_lines_at_info_and_q_leaves_them_out(store_config, tmp_path) -> None:
    port = free_port()
    proc, log = start_serve(store_config, port, tmp_path)
    stop(proc)
    text = log.read_text()
    assert "INFO service.commands.serve: serving sqlite:///" in text and "Application startup complete" in text
    port = free_port()
    proc, log = start_serve(store_config, port, tmp_path, "-q")
    stop(proc)
    text = log.read_text()
    assert " INFO " not in text and "INFO:" not in text, text
    assert "WARNING service.api.auth: API access: no API key configured" in text  # warnings stay


def test_report_from_the_api_prints_no_http_client_lines_without_v(running, tmp_path) -> None:
    cfg, port, _ = running
    base = f"http://127.0.0.1:{port}"
    args = ("report", "--config", str(cfg), "--area", AREA, "--month", "2016-02", "--api", base)
    plain = deci(*args, "--out", str(tmp_path / "plain"), cwd=tmp_path)
    assert plain.returncode == 0, plain.stderr
    assert "HTTP Request" not in plain.stderr and "httpx" not in plain.stderr
    assert plain.stderr.strip().splitlines()[-1].startswith(f"deci report: {AREA} 2016-02")
    verbose = deci(*args, "--out", str(tmp_path / "verbose"), "-v", cwd=tmp_path)
    assert verbose.returncode == 0, verbose.stderr
    assert f"INFO httpx: HTTP Request: GET {base}/api/v1/areas/{AREA}/" in verbose.stderr


def _children(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def test_serve_with_two_workers_shares_the_port_sums_the_metrics_and_stops_on_sigint(store_config, tmp_path) -> None:
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    port = free_port()
    proc, log_path = start_serve(store_config, port, tmp_path, "--workers", "2")
    base = f"http://127.0.0.1:{port}"
    try:
        workers = _children(proc.pid)
        assert len(workers) == 2
        sent = 60
        for _ in range(sent):  # a new connection each: the kernel hands them to either worker
            assert httpx.get(f"{base}/healthz", headers={"Connection": "close"}, timeout=10).status_code == 200
        # both workers answered some: each maps the counter file of its own pid (prometheus_client's multiprocess
        # mode), in one folder
        mapped = {w: {line.split()[-1] for line in Path(f"/proc/{w}/maps").read_text().splitlines()
                      if line.endswith(f"counter_{w}.db")} for w in workers}
        assert all(len(files) == 1 for files in mapped.values()), mapped
        folders = {Path(next(iter(files))).parent for files in mapped.values()}
        assert len(folders) == 1
        folder = folders.pop()
        with httpx.stream("GET", f"{base}/api/v1/areas/{AREA}/stream", timeout=10) as feed:  # the feed, in a worker
            lines = feed.iter_lines()
            assert any(line.startswith("event: minute") for _, line in zip(range(20), lines, strict=False))
        for _ in range(3):  # whichever worker answers the scrape: the sum over both
            text = httpx.get(f"{base}/metrics", headers={"Connection": "close"}, timeout=10).text
            healthz = sum(s.value for f in text_string_to_metric_families(text) for s in f.samples
                          if s.name == "deci_http_requests_total" and s.labels.get("route") == "/healthz")
            assert healthz >= sent
            assert "deci_store_up 1.0" in text
    finally:
        code = stop(proc)
    assert code == 0, log_path.read_text()[-2000:]
    assert not any(Path(f"/proc/{w}").exists() for w in workers)
    assert not folder.exists()
