"""Distributed backfill benchmark: a simulated month of five areas, one process vs a 2-worker Dask cluster.

Input: five areas of Messina's size (a config with five ``[[areas]]`` in a
temporary folder), each with its own simulated month of Messina-scale
traffic (:func:`tests.benchmarks.bench_snapshots.synthetic_positions`, moved
into the area), as one Parquet export per area. The same files go through
:func:`service.backfill.backfill` (the baseline, in this process) and
:func:`service.distributed.backfill_distributed` on a ``LocalCluster`` of two
worker processes with one thread each, into fresh stores. Printed: seconds
of each (the cluster's start-up apart), the speed-up ratio, the stages, and
the peak resident memory of each worker process. Both stores are checked to
hold the same minutes.

``DECI_BENCH_QUICK=1`` runs three days instead of a month;
``DECI_STORE__WRITE_SHIPS=false`` leaves out the per-ship rows (the client's
writes are then a smaller part of the run).
"""

from __future__ import annotations

import importlib
import os
import resource
import sqlite3
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pyarrow as pa
import pyarrow.parquet as pq

from service.backfill import backfill
from service.distributed import backfill_distributed
from service.settings import load_settings
from tests.benchmarks.bench_snapshots import MESSINA, synthetic_positions

AREAS = 5
WORKERS = 2


def _offsets(i: int) -> tuple[float, float]:
    """Area ``i`` is Messina's box moved by this many degrees (lon, lat), apart from the others."""
    return 2.0 * i, -1.0 * i


def _config(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    areas = []
    for i in range(AREAS):
        dlon, dlat = _offsets(i)
        bbox = [round(MESSINA[0] + dlon, 6), round(MESSINA[1] + dlat, 6),
                round(MESSINA[2] + dlon, 6), round(MESSINA[3] + dlat, 6)]
        areas.append(f'[[areas]]\nname = "area{i}"\nbbox = {bbox}\ntimezone = "UTC"\n')
    path = folder / "deci.toml"
    path.write_text(textwrap.dedent(f"""
        [store]
        data_dir = "{folder / 'var'}"
        database_url = "sqlite:///{folder / 'var' / 'deci.sqlite'}"
    """) + "\n".join(areas), encoding="utf-8")
    return path


def _exports(folder: Path, days: int) -> tuple[list[str], int]:
    files, total = [], 0
    for i in range(AREAS):
        positions, statics = synthetic_positions(days, seed=7 + i)
        dlon, dlat = _offsets(i)
        length = positions["mmsi"].map(statics.set_index("mmsi")["length_m"])
        table = pa.table({
            "timestamp": positions["time_ms"].to_numpy(),
            "mmsi": positions["mmsi"].to_numpy() + 1_000_000 * i,
            "lat": positions["lat"].to_numpy() + dlat,
            "lon": positions["lon"].to_numpy() + dlon,
            "sog": positions["sog_knots"].to_numpy(),
            "cog": positions["cog_deg"].to_numpy(),
            "heading": np.full(len(positions), 511.0),
            "status": positions["nav_status"].to_numpy(np.int64),
            "length": length.to_numpy(np.float64),
        })
        path = folder / f"area{i}.parquet"
        pq.write_table(table, path, row_group_size=1_000_000)
        files.append(str(path))
        total += len(positions)
    return files, total


def _minutes(folder: Path) -> list[tuple]:
    with sqlite3.connect(folder / "var" / "deci.sqlite") as con:
        return con.execute("SELECT area, minute, deci, n_ships FROM minutes ORDER BY area, minute").fetchall()


class _PeakRss:
    """Samples the resident memory of some processes every ``every_s`` seconds and keeps each one's peak."""

    def __init__(self, pids: dict[str, int], every_s: float = 0.1) -> None:
        self._procs = {name: psutil.Process(pid) for name, pid in pids.items()}
        self.peak = {name: 0 for name in pids}
        self._stop = threading.Event()
        self._every_s = every_s
        self._thread = threading.Thread(target=self._run, name="deci-bench-rss", daemon=True)

    def _run(self) -> None:
        while True:
            for name, proc in self._procs.items():
                try:
                    self.peak[name] = max(self.peak[name], proc.memory_info().rss)
                except psutil.Error:
                    pass
            if self._stop.wait(self._every_s):
                return

    def __enter__(self) -> _PeakRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def _stages(timings: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.1f}" for k, v in timings.items())


def main(argv: list[str]) -> None:
    from dask.distributed import Client, LocalCluster

    quick = os.environ.get("DECI_BENCH_QUICK", "") not in ("", "0")
    days = 3 if quick else 31
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        t0 = time.perf_counter()
        files, n = _exports(tmp, days)
        print(f"input: {AREAS} areas x {days} days, {n:,} reports in {AREAS} Parquet exports "
              f"(made in {time.perf_counter() - t0:.1f} s)", flush=True)

        settings = load_settings(_config(tmp / "single"))
        print(f"store.write_ships = {settings.store.write_ships} (DECI_STORE__WRITE_SHIPS=false: minutes only)")
        single = backfill(settings, files, progress=False)
        print(f"single process: {single.seconds:.1f} s, {n / single.seconds:,.0f} reports/s, "
              f"{single.minutes:,} minutes ({_stages(single.timings)})", flush=True)

        t0 = time.perf_counter()
        with LocalCluster(n_workers=WORKERS, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None) as cluster, Client(cluster) as client:
            client.run(importlib.import_module, "service.distributed")  # the workers' imports: start-up too
            startup_s = time.perf_counter() - t0
            pids = client.run(os.getpid)
            idle = {addr: psutil.Process(pid).memory_info().rss for addr, pid in pids.items()}
            with _PeakRss(pids) as rss:
                dist = backfill_distributed(load_settings(_config(tmp / "dask")), files,
                                            scheduler=cluster.scheduler_address, progress=False)
        print(f"dask, {WORKERS} workers x 1 thread: {dist.seconds:.1f} s (+ {startup_s:.1f} s cluster start-up), "
              f"{n / dist.seconds:,.0f} reports/s ({_stages(dist.timings)}; snapshots/engine summed over workers)",
              flush=True)
        for addr in sorted(rss.peak):
            print(f"  worker {addr}: peak RSS {rss.peak[addr] / 2**20:,.0f} MB "
                  f"(idle before the run {idle[addr] / 2**20:,.0f} MB)")
        print(f"  client (this process, both runs and the input): peak RSS "
              f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:,.0f} MB")
        same = _minutes(tmp / "single") == _minutes(tmp / "dask")
        print(f"speed-up vs single process: {single.seconds / dist.seconds:.2f}x "
              f"({single.seconds / (dist.seconds + startup_s):.2f}x with the start-up); "
              f"same minutes in both stores: {same}")
        if not same:
            raise SystemExit("the distributed backfill wrote other minutes than the single-process one")
