"""The API on PostgreSQL against the API on SQLite, over the same year of minutes.

One area, 525,600 minutes (a year, the rows of tests.benchmarks.bench_api),
written through :class:`service.store.Store` into a SQLite file and into a
throw-away PostgreSQL server (tests.pgserver: ``fsync`` off, loopback). For
each store in turn a real ``deci serve`` process answers 50 concurrent
loopback clients (keep-alive, bench_api's bare asyncio client):

* ``/healthz``: the HTTP stack alone, the baseline of each run;
* ``/monthly`` and ``/hourly`` over the year: answered from the API's result
  cache once computed (the steady state of a dashboard);
* the same while a writer appends one minute a second: each write makes the
  next request of each kind recompute the aggregate from SQL;
* cold: the first request after a write, one client, the aggregate computed
  from the year of rows (median and worst of ``COLD_ROUNDS`` writes).

Both servers run at once and each line is measured on SQLite and right after on
PostgreSQL, so that a busy machine slows both alike.

Printed: write time, req/s, p50/p99 per endpoint, and PostgreSQL's figures as a
ratio of SQLite's. ``api.stream_poll_s`` is 0.2 s in both servers (how soon a
server on PostgreSQL sees a write). Run: ``python -m tests.benchmarks postgres``
(``DECI_BENCH_QUICK=1``: 5 s per load instead of 20 s).
"""

from __future__ import annotations

import asyncio
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from datetime import timedelta
from pathlib import Path

import httpx

from service.store import Store
from tests.benchmarks.bench_api import AREA, CLIENTS, TZ, YEAR_START, _free_port, _load, _minutes
from tests.pgserver import create_database, running_server

N_MINUTES = 525_600
COLD_ROUNDS = 7
POLL_S = 0.2
PATHS = {
    "healthz (baseline)": "/healthz",
    "monthly": f"/api/v1/areas/{AREA}/monthly",
    "hourly (year)": f"/api/v1/areas/{AREA}/hourly?start=2025-01&end=2025-12",
}


def write_store(folder: Path, url: str) -> float:
    """The year of minutes written to ``url`` (and Parquet under ``folder``); returns seconds."""
    frame = _minutes(YEAR_START, N_MINUTES, seed=1)
    started = time.perf_counter()
    with Store.open(data_dir=folder, database_url=url, area_timezones={AREA: TZ}) as store:
        store.write(frame)
    return time.perf_counter() - started


@contextmanager
def serving(folder: Path, url: str) -> Iterator[tuple[int, str]]:
    config = folder / "bench.toml"
    config.write_text(
        f'[store]\ndata_dir = "{folder}"\ndatabase_url = "{url}"\n[api]\nstream_poll_s = {POLL_S}\n'
        f'[[areas]]\nname = "{AREA}"\nbbox = [15.45, 37.90, 15.80, 38.35]\ntimezone = "{TZ}"\n',
        encoding="utf-8",
    )
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    log = (folder / "serve.log").open("w", encoding="utf-8")
    proc = subprocess.Popen([sys.executable, "-m", "service", "serve", "--config", str(config), "--port", str(port)],
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError(f"deci serve did not start: {(folder / 'serve.log').read_text()[-1000:]}")
            time.sleep(0.1)
        yield port, base
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


class MinuteWriter:
    """Appends the minutes after the year: one per :meth:`write_one`, or one a second in a thread."""

    def __init__(self, folder: Path, url: str) -> None:
        self._store = Store.open(data_dir=folder, database_url=url, area_timezones={AREA: TZ})
        self._next = YEAR_START + timedelta(minutes=N_MINUTES)
        self._seed = 100
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def write_one(self) -> None:
        self._seed += 1
        self._store.write(_minutes(self._next, 1, seed=self._seed))
        self._next += timedelta(minutes=1)

    def start(self, every_s: float = 1.0) -> None:
        self._stop.clear()

        def loop() -> None:
            while not self._stop.wait(every_s):
                self.write_one()

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(30)

    def close(self) -> None:
        self.stop()
        self._store.close()


def cold_ms(base: str, writer: MinuteWriter) -> dict[str, float]:
    """Time of the first /monthly and the first /hourly after one write."""
    out = {}
    with httpx.Client(base_url=base, timeout=60) as client:
        before = client.get(PATHS["monthly"]).json()["items"][-1]["minutes"]
        writer.write_one()
        time.sleep(POLL_S * 1.5)  # a server on PostgreSQL looks at the write counter every POLL_S
        for name in ("monthly", "hourly (year)"):
            t0 = time.perf_counter()
            resp = client.get(PATHS[name])
            out[name] = (time.perf_counter() - t0) * 1000
            resp.raise_for_status()
        after = client.get(PATHS["monthly"]).json()["items"][-1]["minutes"]
    if after != before + 1:
        raise RuntimeError(f"the server did not see the write: {before} + 1 != {after}")
    return out


def measure(stores: dict[str, tuple[Path, str]], duration_s: float) -> dict[str, dict[str, dict]]:
    """Every figure of both backends, the two measured one right after the other for each line."""
    results: dict[str, dict[str, dict]] = {b: {} for b in stores}
    with ExitStack() as stack:
        servers = {b: stack.enter_context(serving(folder, url)) for b, (folder, url) in stores.items()}
        writers = {b: MinuteWriter(folder, url) for b, (folder, url) in stores.items()}
        for w in writers.values():
            stack.callback(w.close)
        for _, base in servers.values():
            for path in PATHS.values():
                httpx.get(base + path, timeout=60).raise_for_status()  # warm: the aggregates in the cache
        for name, path in PATHS.items():
            for b, (port, _) in servers.items():
                results[b][name] = asyncio.run(_load(port, path, duration_s))
        for name in ("monthly", "hourly (year)"):
            for b, (port, _) in servers.items():
                writers[b].start(1.0)
                try:
                    results[b][f"{name}, 1 write/s"] = asyncio.run(_load(port, PATHS[name], duration_s))
                finally:
                    writers[b].stop()
        cold: dict[str, dict[str, list[float]]] = {b: {} for b in stores}
        for _ in range(COLD_ROUNDS):
            for b, (_, base) in servers.items():
                for name, ms in cold_ms(base, writers[b]).items():
                    cold[b].setdefault(name, []).append(ms)
        for b, by_name in cold.items():
            for name, times in by_name.items():
                results[b][f"{name}, cold"] = {"p50_ms": statistics.median(times), "max_ms": max(times)}
    return results


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK") == "1"
    duration_s = 5.0 if quick else 20.0
    with tempfile.TemporaryDirectory(prefix="deci-bench-") as tmp, running_server() as server:
        root = Path(tmp)
        stores = {"sqlite": (root / "sqlite", f"sqlite:///{root / 'sqlite' / 'deci.sqlite'}"),
                  "postgres": (root / "postgres", create_database(server))}
        written = {}
        for backend, (folder, url) in stores.items():
            folder.mkdir()
            written[backend] = write_store(folder, url)
        results = measure(stores, duration_s)
    print(f"store: {N_MINUTES} minutes of one area; write: SQLite {written['sqlite']:.1f} s, "
          f"PostgreSQL {written['postgres']:.1f} s (x{written['postgres'] / written['sqlite']:.2f}, "
          "Parquet included in both)")
    print(f"{CLIENTS} concurrent loopback clients, {duration_s:.0f} s per line; both servers up, "
          "each line measured on SQLite then at once on PostgreSQL")
    for name, lite in results["sqlite"].items():
        pg = results["postgres"][name]
        if "rps" in lite:
            print(f"  {name:24s} SQLite {lite['rps']:6.0f} req/s p50 {lite['p50_ms']:6.1f} p99 {lite['p99_ms']:6.1f} ms"
                  f" | PostgreSQL {pg['rps']:6.0f} req/s p50 {pg['p50_ms']:6.1f} p99 {pg['p99_ms']:6.1f} ms"
                  f"  (PG/SQLite: p99 x{pg['p99_ms'] / lite['p99_ms']:.2f}, throughput x{pg['rps'] / lite['rps']:.2f};"
                  f" errors {lite['errors']}/{pg['errors']})")
        else:
            print(f"  {name:24s} SQLite p50 {lite['p50_ms']:6.1f} max {lite['max_ms']:6.1f} ms"
                  f" | PostgreSQL p50 {pg['p50_ms']:6.1f} max {pg['max_ms']:6.1f} ms"
                  f"  (PG/SQLite: p50 x{pg['p50_ms'] / lite['p50_ms']:.2f}; first request after a write, "
                  f"one client, {COLD_ROUNDS} writes)")

if __name__ == "__main__":
    main(sys.argv[1:])
