"""API latency under load, and the live feed's delay, against a real `deci serve` process.

A SQLite store holds a year of minutes (525,600 rows) for one area, written
through :class:`service.store.Store`. 50 concurrent loopback clients (keep-alive
connections, a bare asyncio client) hit each endpoint for 60 s (10 s with ``DECI_BENCH_QUICK=1``):
``/healthz`` (the baseline: the cost of the HTTP stack alone), ``/monthly``,
``/hourly``, ``/minutes`` (one day, 1440 rows), ``/minutes?context=true`` (one
page of 1000 minutes with their context), ``/live`` (with its context over the
28-day baseline and the explanation of the newest minute's 40 stored ships) and
``/overview`` (every configured area: the one with a year of minutes and one
with none). Then a writer appends one minute a second while an SSE client
follows the feed: the delay is from the write's commit to the event's arrival.

To compare ``/live`` before and after a change, run this file of both versions
on the same machine: the ``live`` line is measured the same way in both.

Targets: p99 < 100 ms for the aggregates and /overview, < 50 ms for /live, feed
delay < 1 s, no errors. Run: ``python -m tests.benchmarks api``.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import numpy as np
import pandas as pd

from service.compute import compute_minutes
from service.store import Store

AREA = "messina"
TZ = "Europe/Rome"
YEAR_START = datetime(2025, 1, 1, tzinfo=UTC)
CLIENTS = 50


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _minutes(start: datetime, n: int, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    minute = pd.date_range(start, periods=n, freq="60s", tz="UTC")
    deci = np.exp(rng.normal(-2.0, 0.5, n))
    n_ships = rng.integers(1, 41, n)
    return pd.DataFrame({
        "area": AREA, "minute": minute, "deci": deci, "ln_deci": np.log(deci),
        "n_ships": n_ships, "n_moving": n_ships // 2, "n_no_length": 0, "n_no_interval": 0,
        "coord_mode": "degrees",
    })


def _snapshot(minute: pd.Timestamp, n: int, seed: int) -> pd.DataFrame:
    """One snapshot of ``n`` ships in the strait (the engine's input), for the newest minute's explanation."""
    rng = np.random.default_rng(seed)
    lon = 15.55 + rng.random(n) * 0.1
    lat = 38.10 + rng.random(n) * 0.1
    return pd.DataFrame({
        "area": AREA, "minute": minute, "mmsi": 247_000_000 + np.arange(n, dtype=np.int64), "lon": lon, "lat": lat,
        "x_deg": lon, "y_deg": lat, "sog_knots": rng.random(n) * 15, "ship_class": "A",
        "length_m": rng.integers(20, 300, n).astype(float), "interval_s": 10.0, "d_min_deg": 0.001,
        "radius_deg": 0.005 + rng.random(n) * 0.02,
    })


def build_store(folder: Path, n: int) -> tuple[str, float]:
    url = f"sqlite:///{folder / 'deci.sqlite'}"
    started = time.perf_counter()
    with Store.open(data_dir=folder, database_url=url, area_timezones={AREA: TZ}) as store:
        minutes = _minutes(YEAR_START, n, seed=1)
        last_minute, ships = compute_minutes(_snapshot(minutes["minute"].iloc[-1], 40, seed=3), {AREA: "degrees"})
        store.write(pd.concat([minutes.iloc[:-1], last_minute], ignore_index=True), ships)
    return url, time.perf_counter() - started


def start_server(config: Path, port: int, *, timeout_s: float = 60.0,
                 stderr: int | None = subprocess.PIPE, workers: int = 1) -> subprocess.Popen:
    """A real ``deci serve`` process on 127.0.0.1:``port`` (``--workers``), returned once ``/healthz`` answers 200."""
    proc = subprocess.Popen([sys.executable, "-m", "service", "serve", "--config", str(config), "--port", str(port),
                             *(["--workers", str(workers)] if workers != 1 else [])],
                            stdout=subprocess.DEVNULL, stderr=stderr, text=True)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline or proc.poll() is not None:
            stop_process(proc)
            raise RuntimeError("server did not start")
        time.sleep(0.1)


def stop_process(proc: subprocess.Popen, *, timeout_s: float = 15.0) -> int:
    """SIGINT (a clean stop), then SIGKILL after ``timeout_s``; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


async def read_chunk(reader: asyncio.StreamReader) -> bytes:
    """The next chunk of a ``Transfer-Encoding: chunked`` body (``b""`` at its end)."""
    size = int((await reader.readuntil(b"\r\n")).split(b";", 1)[0], 16)
    data = await reader.readexactly(size + 2) if size else b""
    if not size:
        await reader.readuntil(b"\r\n")  # the empty trailer
    return data[:-2]


async def http_get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, request: bytes) -> tuple[int, bytes]:
    """One keep-alive HTTP/1.1 GET: ``(status, body)``, the body sized by Content-Length or chunked."""
    writer.write(request)
    await writer.drain()
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.split(b"\r\n")
    status = int(lines[0].split(b" ", 2)[1])
    headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(b":") for ln in lines[1:] if ln)}
    if b"content-length" in headers:
        return status, await reader.readexactly(int(headers[b"content-length"]))
    if headers.get(b"transfer-encoding", b"").lower() != b"chunked":
        raise ValueError(f"a response without Content-Length nor chunked body: {head[:200]!r}")
    parts = []
    while chunk := await read_chunk(reader):
        parts.append(chunk)
    return status, b"".join(parts)


async def _get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, request: bytes) -> int:
    """One keep-alive HTTP/1.1 GET; returns the status (the body is read and dropped)."""
    return (await http_get(reader, writer, request))[0]


async def _load(port: int, path: str, duration_s: float) -> dict:
    """``CLIENTS`` keep-alive connections, each sending the next request when the last is answered.

    A bare asyncio client: httpx's per-request cost at this concurrency is
    several times the server's and would measure the client instead.
    """
    latencies: list[float] = []
    errors = 0
    stop_at = time.perf_counter() + duration_s
    request = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode()

    async def worker() -> None:
        nonlocal errors
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            while time.perf_counter() < stop_at:
                t0 = time.perf_counter()
                try:
                    ok = await asyncio.wait_for(_get(reader, writer, request), 10.0) == 200
                except (TimeoutError, OSError, asyncio.IncompleteReadError, ValueError, StopIteration):
                    ok = False
                    writer.close()
                    reader, writer = await asyncio.open_connection("127.0.0.1", port)
                latencies.append(time.perf_counter() - t0)
                errors += not ok
        finally:
            writer.close()

    await asyncio.gather(*(worker() for _ in range(CLIENTS)))
    lat = np.array(latencies) * 1000
    return {"n": len(lat), "rps": len(lat) / duration_s, "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)), "errors": errors}


def feed_delay(base: str, url: str, folder: Path, last: datetime, n: int) -> dict:
    received: dict[str, float] = {}
    written: dict[str, float] = {}
    ready = threading.Event()
    done = threading.Event()
    want = {(last + timedelta(minutes=k + 1)).isoformat() for k in range(n)}

    def listen() -> None:
        with httpx.stream("GET", f"{base}/api/v1/areas/{AREA}/stream", timeout=30.0) as resp:
            for line in resp.iter_lines():
                if line.startswith("id:"):
                    ready.set()
                    key = line[3:].strip()
                    received.setdefault(key, time.perf_counter())
                    if want <= received.keys():
                        done.set()
                        return

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    ready.wait(30)
    with Store.open(data_dir=folder, database_url=url, area_timezones={AREA: TZ}) as store:
        rows = _minutes(last + timedelta(minutes=1), n, seed=2)
        for i in range(n):
            store.write(rows.iloc[[i]].reset_index(drop=True))
            written[rows["minute"].iloc[i].isoformat()] = time.perf_counter()
            time.sleep(1.0)
    done.wait(30)
    delays = [received[k] - written[k] for k in written if k in received]
    return {"events": len(delays), "missing": n - len(delays), "p50_s": statistics.median(delays) if delays else None,
            "max_s": max(delays) if delays else None}


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK") == "1"
    duration_s = 10.0 if quick else 60.0
    n = 525_600
    with tempfile.TemporaryDirectory(prefix="deci-bench-") as tmp:
        folder = Path(tmp)
        url, build_s = build_store(folder, n)
        print(f"store: {n} minutes of one area written in {build_s:.1f} s")
        config = folder / "bench.toml"
        config.write_text(
            f'[store]\ndata_dir = "{folder}"\ndatabase_url = "{url}"\n'
            f'[[areas]]\nname = "{AREA}"\nbbox = [15.45, 37.90, 15.80, 38.35]\ntimezone = "{TZ}"\n'
            '[[areas]]\nname = "solent"\nbbox = [-1.60, 50.50, -0.70, 50.95]\ntimezone = "Europe/London"\n',
            encoding="utf-8",
        )
        port = _free_port()
        base = f"http://127.0.0.1:{port}"
        proc = start_server(config, port)
        try:
            day = "2025-06-15"
            paths = {
                "healthz (baseline)": "/healthz",
                "monthly": f"/api/v1/areas/{AREA}/monthly",
                "hourly (year)": f"/api/v1/areas/{AREA}/hourly?start=2025-01&end=2025-12",
                "minutes (one day)": f"/api/v1/areas/{AREA}/minutes?start={day}T00:00:00Z&end=2025-06-16T00:00:00Z",
                "minutes+context (1000)": f"/api/v1/areas/{AREA}/minutes?start={day}T00:00:00Z&limit=1000&context=true",
                "live": f"/api/v1/areas/{AREA}/live",
                "overview": "/api/v1/overview",
            }
            for path in paths.values():  # warm up (first aggregate fills the cache)
                httpx.get(base + path, timeout=30)
            first = time.perf_counter()
            httpx.get(base + f"/api/v1/areas/{AREA}/monthly?scale=linear", timeout=30)
            cold_ms = (time.perf_counter() - first) * 1000
            print(f"cold /monthly?scale=linear over the year (no cache): {cold_ms:.0f} ms")
            print(f"{CLIENTS} concurrent clients, {duration_s:.0f} s each")
            baseline = None
            for name, path in paths.items():
                r = asyncio.run(_load(port, path, duration_s))
                baseline = baseline or r
                print(f"  {name:22s} {r['rps']:7.0f} req/s  p50 {r['p50_ms']:6.1f} ms  p99 {r['p99_ms']:6.1f} ms  "
                      f"errors {r['errors']}  (p99 x{r['p99_ms'] / baseline['p99_ms']:.2f} of baseline, "
                      f"throughput x{r['rps'] / baseline['rps']:.2f})")
            last = YEAR_START + timedelta(minutes=n - 1)
            f = feed_delay(base, url, folder, last, 5 if quick else 20)
            print(f"  feed: {f['events']} events, {f['missing']} missing, delay p50 {f['p50_s']:.3f} s, "
                  f"max {f['max_s']:.3f} s (write commit -> SSE event; poll every api.stream_poll_s)")
        finally:
            stop_process(proc)


if __name__ == "__main__":
    main(sys.argv[1:])
