"""End-to-end pipeline benchmark: a simulated year of Messina-scale traffic through backfill, and the live worker.

Backfill: ~23 million position reports (the thesis's year of the Strait of
Messina) stored as a Parquet export -> ``deci backfill`` -> SQLite + Parquet.
Prints reports/s and minutes/s, the time of each stage, and the ratio against
the baseline of the same run: reading the same Parquet file with pyarrow plus
the engine alone on the same snapshots (the least any pipeline must do). The
same input is run with per-ship rows (``store.write_ships = true``, SQL keeping
``store.sql_ships_days`` of them, the default 31, Parquet all) and with minutes
only; the ratio of the two is printed (goal: at most 1.3x).

Live: simulated NMEA (pyais-encoded) fed to :class:`service.live.LiveWorker`
as fast as it takes it: sustained input rate in messages/s and the
minute-close latency (from the look at the decoder's output that closes a
minute to the minute being written), against the bare decode rate of the same
lines (the fast decoder in batches of 1000 lines), with a look every 1000
lines and with ``deci live``'s wall-clock spacing of looks
(:data:`service.live.LIVE_DRAIN_MIN_S`), which closes a backlog's minutes in
batches; the latter also without per-ship rows (``store.write_ships = false``).
The decoder's and the backlog's runs take turns, best of three each.

``DECI_BENCH_QUICK=1`` runs a month instead of a year, with the SQL window of
ship rows scaled by the same factor (31 days of 365: 2.6 days), so that the
share of the ship rows that go to SQL is the year's, and each variant twice
(alternating; the best time of each). A month is one write, so unlike the year
it cannot overlap writing with computing the next month.
"""

from __future__ import annotations

import math
import os
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ingest.nmea import NmeaDecoder
from ingest.simulate import simulate
from service.backfill import backfill
from service.live import LIVE_DRAIN_MIN_S, LiveWorker
from service.pipeline import Pipeline
from service.settings import load_settings
from tests.benchmarks.bench_snapshots import MESSINA, synthetic_positions


def _config(tmp: Path, *, write_ships: bool = True, sql_ships_days: float = 31.0) -> Path:
    path = tmp / "deci.toml"
    path.write_text(textwrap.dedent(f"""
        [store]
        data_dir = "{tmp / 'var'}"
        database_url = "sqlite:///{tmp / 'var' / 'deci.sqlite'}"
        write_ships = {'true' if write_ships else 'false'}
        sql_ships_days = {sql_ships_days!r}
        [[areas]]
        name = "messina"
        bbox = {list(MESSINA)}
        timezone = "Europe/Rome"
    """), encoding="utf-8")
    return path


def _export(tmp: Path, days: int) -> tuple[Path, int]:
    positions, statics = synthetic_positions(days)
    length = positions["mmsi"].map(statics.set_index("mmsi")["length_m"])
    table = pa.table({
        "timestamp": positions["time_ms"].to_numpy(),
        "mmsi": positions["mmsi"].to_numpy(),
        "lat": positions["lat"].to_numpy(),
        "lon": positions["lon"].to_numpy(),
        "sog": positions["sog_knots"].to_numpy(),
        "cog": positions["cog_deg"].to_numpy(),
        "heading": np.full(len(positions), 511.0),
        "status": positions["nav_status"].to_numpy(np.int64),
        "length": length.to_numpy(np.float64),
    })
    path = tmp / "messina.parquet"
    pq.write_table(table, path, row_group_size=1_000_000)
    return path, len(positions)


def bench_backfill(days: int, sql_ships_days: float = 31.0, rounds: int = 1) -> None:
    """Backfill ``days`` with and without per-ship rows; with ``rounds`` > 1 the two alternate
    (ships, minutes, minutes, ships, ...) and the best time of each is compared (a shared machine's
    load changes within minutes)."""
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        t0 = time.perf_counter()
        export, n = _export(tmp, days)
        print(f"backfill input: {days} days, {n:,} reports as Parquet ({export.stat().st_size / 1e6:.0f} MB, "
              f"made in {time.perf_counter() - t0:.1f} s)", flush=True)
        totals: dict[bool, float] = {}
        cpu: dict[bool, float] = {}
        stages: dict[bool, dict[str, float]] = {}
        order = [(True, False), (False, True)]
        for i, write_ships in enumerate(w for r in range(rounds) for w in order[r % 2]):
            run_dir = tmp / f"{'ships' if write_ships else 'minutes'}-{i}"
            run_dir.mkdir()
            settings = load_settings(_config(run_dir, write_ships=write_ships, sql_ships_days=sql_ships_days))
            t0, c0 = time.perf_counter(), time.process_time()
            report = backfill(settings, [str(export)], progress=False)
            total = time.perf_counter() - t0
            if total < totals.get(write_ships, np.inf):
                totals[write_ships], stages[write_ships] = total, dict(report.timings)
            cpu[write_ships] = min(cpu.get(write_ships, np.inf), time.process_time() - c0)
            t = report.timings
            label = (f"minutes + per-ship rows (SQL keeps {sql_ships_days:g} days of them)" if write_ships
                     else "minutes only (store.write_ships = false)")
            print(f"backfill, {label}: {total:.1f} s = {report.positions / total:,.0f} reports/s, "
                  f"{report.minutes / total:,.0f} minutes/s ({report.minutes:,} minutes)")
            print("  stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in sorted(t.items())), flush=True)
        best = f"best of {rounds} each, " if rounds > 1 else ""
        print(f"per-ship rows / minutes only ({best}same run): {totals[True]:.1f} / {totals[False]:.1f} s = "
              f"{totals[True] / totals[False]:.2f}x (goal <= 1.3x); CPU time of the process "
              f"{cpu[True]:.1f} / {cpu[False]:.1f} s = {cpu[True] / cpu[False]:.2f}x", flush=True)

        # Baseline in the same process: read the file, and the engine alone on the same snapshots.
        t0 = time.perf_counter()
        pq.read_table(export)
        read_s = time.perf_counter() - t0
        engine_s = stages[False].get("engine_s", 0.0)
        floor = read_s + engine_s
        print(f"baseline (pyarrow read {read_s:.1f} s + engine {engine_s:.1f} s) = {floor:.1f} s; "
              f"ratio backfill/baseline {totals[False] / floor:.2f}x (minutes only)")


def bench_live(minutes: int, ships: int) -> None:
    start_ms = 1_514_764_800_000
    lines = [line for _, line in simulate(MESSINA, ships=ships, seed=3, start_ms=start_ms, duration_s=minutes * 60)]
    NmeaDecoder().feed_lines(lines[:2000])  # the compiled kernels loaded (or compiled) before any timing
    # The decoder's kernels are loaded before its timing; so are the worker's: the first worker of a
    # process also loads the engine's compiled kernel and the modules of its first write and alert
    # evaluation, a cost paid once per process that the cold figure below shows.
    cold_s = _live_run(lines, LIVE_DRAIN_MIN_S)[0]
    # Best of three, the decoders and the backlog runs taking turns: this machine's speed drifts within
    # a minute, and a ratio of two bests taken at different moments would carry the drift.
    bare_s: dict[str, float] = {}
    best: dict[bool, tuple[float, LiveWorker | None]] = {True: (math.inf, None), False: (math.inf, None)}
    for _ in range(3):
        for decoder in ("pyais", "fast"):
            t0 = time.perf_counter()
            dec = NmeaDecoder(decoder=decoder)
            for k in range(0, len(lines), 1000):  # in batches, as the live worker gives them
                dec.feed_lines(lines[k : k + 1000])
            dec.finish()
            dec.take_positions()
            dec.take_statics()
            bare_s[decoder] = min(bare_s.get(decoder, math.inf), time.perf_counter() - t0)
        for write_ships in (True, False):
            run = _live_run(lines, LIVE_DRAIN_MIN_S, write_ships=write_ships)
            best[write_ships] = min(best[write_ships], run, key=lambda r: r[0])
    print(f"decoder alone on the live lines (batches of 1000): pyais path {len(lines) / bare_s['pyais']:,.0f}/s, "
          f"fast {len(lines) / bare_s['fast']:,.0f}/s")
    every_s, every_worker = _live_run(lines, 0.0)  # each minute closed and stored on its own: ~100 closes
    runs = [("a look every 1000 lines", every_s, every_worker),
            (f"deci live's ({LIVE_DRAIN_MIN_S} s between looks)", *best[True])]
    for label, live_s, worker in runs:
        assert worker is not None
        lat = np.array(worker.status.close_latency_s)
        rate = len(lines) / live_s
        print(f"live worker, {label}: {len(lines):,} lines ({ships} ships, {minutes} minutes) in {live_s:.2f} s = "
              f"{rate:,.0f} messages/s sustained (target 5,000); {bare_s['fast'] / live_s:.0%} of the fast "
              f"decoder's throughput (goal >= 50 %)")  # fmt: skip
        print(f"  minute close -> written: p50 {np.percentile(lat, 50) * 1000:.0f} ms, "
              f"p99 {np.percentile(lat, 99) * 1000:.0f} ms, max {lat.max() * 1000:.0f} ms over {lat.size} closes "
              f"of {worker.status.minutes_closed} minutes (goal p99 < 100 ms)")  # fmt: skip
    print(f"  the first worker of the process (cold), {runs[1][0]}: {cold_s:.2f} s = "
          f"{len(lines) / cold_s:,.0f} messages/s, {bare_s['fast'] / cold_s:.0%} of the fast decoder's")
    minutes_only_s = best[False][0]
    print(f"  with store.write_ships = false (minutes only), {runs[1][0]}: {minutes_only_s:.2f} s = "
          f"{len(lines) / minutes_only_s:,.0f} messages/s, {bare_s['fast'] / minutes_only_s:.0%} of the fast "
          "decoder's")


def _live_run(lines: list[str], drain_min_s: float, *, write_ships: bool = True) -> tuple[float, LiveWorker]:
    """Seconds of one :meth:`LiveWorker.run` over ``lines`` into a new store, and the worker."""
    with tempfile.TemporaryDirectory() as d:
        settings = load_settings(_config(Path(d), write_ships=write_ships))
        pipeline = Pipeline.open(settings)
        worker = LiveWorker(pipeline, "bench", publish=lambda area, row: None, drain_min_s=drain_min_s)
        t0 = time.perf_counter()
        worker.run((line, 0) for line in lines)
        live_s = time.perf_counter() - t0
        pipeline.store.close()
    return live_s, worker


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK", "") not in ("", "0")
    only = set(argv)
    if not only or "live" in only:
        bench_live(minutes=10 if quick else 120, ships=150 if quick else 300)
    if not only or "backfill" in only:
        bench_backfill(31, sql_ships_days=round(31 * 31 / 365, 2), rounds=2) if quick else bench_backfill(365)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
