"""End-to-end pipeline benchmark: a simulated year of Messina-scale traffic through backfill, and the live worker.

Backfill: ~23 million position reports (the thesis's year of the Strait of
Messina) stored as a Parquet export -> ``deci backfill`` -> SQLite + Parquet.
Prints reports/s and minutes/s, the time of each stage, and the ratio against
the baseline of the same run: reading the same Parquet file with pyarrow plus
the engine alone on the same snapshots (the least any pipeline must do).

Live: simulated NMEA (pyais-encoded) fed to :class:`service.live.LiveWorker`
as fast as it takes it: sustained input rate in messages/s and the
minute-close latency (from the look at the decoder's output that closes a
minute to the minute being written), against the bare decode rate of the same
lines (the fast decoder in batches of 1000 lines), with a look every 1000
lines and with ``deci live``'s wall-clock spacing of looks
(:data:`service.live.LIVE_DRAIN_MIN_S`), which closes a backlog's minutes in
batches.

``DECI_BENCH_QUICK=1`` runs a month instead of a year.
"""

from __future__ import annotations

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


def _config(tmp: Path, *, write_ships: bool = True) -> Path:
    path = tmp / "deci.toml"
    path.write_text(textwrap.dedent(f"""
        [store]
        data_dir = "{tmp / 'var'}"
        database_url = "sqlite:///{tmp / 'var' / 'deci.sqlite'}"
        write_ships = {'true' if write_ships else 'false'}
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


def bench_backfill(days: int) -> None:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        t0 = time.perf_counter()
        export, n = _export(tmp, days)
        print(f"backfill input: {days} days, {n:,} reports as Parquet ({export.stat().st_size / 1e6:.0f} MB, "
              f"made in {time.perf_counter() - t0:.1f} s)", flush=True)
        for write_ships in (True, False):
            run_dir = tmp / ("ships" if write_ships else "minutes")
            run_dir.mkdir()
            settings = load_settings(_config(run_dir, write_ships=write_ships))
            t0 = time.perf_counter()
            report = backfill(settings, [str(export)], progress=False)
            total = time.perf_counter() - t0
            t = report.timings
            label = "minutes + per-ship rows" if write_ships else "minutes only (store.write_ships = false)"
            print(f"backfill, {label}: {total:.1f} s = {report.positions / total:,.0f} reports/s, "
                  f"{report.minutes / total:,.0f} minutes/s ({report.minutes:,} minutes)")
            print("  stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in sorted(t.items())))

        # Baseline in the same process: read the file, and the engine alone on the same snapshots.
        t0 = time.perf_counter()
        pq.read_table(export)
        read_s = time.perf_counter() - t0
        engine_s = t.get("engine_s", 0.0)
        floor = read_s + engine_s
        print(f"baseline (pyarrow read {read_s:.1f} s + engine {engine_s:.1f} s) = {floor:.1f} s; "
              f"ratio backfill/baseline {total / floor:.2f}x (minutes only)")


def bench_live(minutes: int, ships: int) -> None:
    start_ms = 1_514_764_800_000
    lines = [line for _, line in simulate(MESSINA, ships=ships, seed=3, start_ms=start_ms, duration_s=minutes * 60)]
    bare_s = {}
    for decoder in ("pyais", "fast"):
        t0 = time.perf_counter()
        dec = NmeaDecoder(decoder=decoder)
        for k in range(0, len(lines), 1000):  # in batches, as the live worker gives them
            dec.feed_lines(lines[k : k + 1000])
        dec.finish()
        dec.take_positions()
        dec.take_statics()
        bare_s[decoder] = time.perf_counter() - t0
    print(f"decoder alone on the live lines (batches of 1000): pyais path {len(lines) / bare_s['pyais']:,.0f}/s, "
          f"fast {len(lines) / bare_s['fast']:,.0f}/s")
    for label, drain_min_s in (("a look every 1000 lines", 0.0), (f"deci live's ({LIVE_DRAIN_MIN_S} s between looks)",
                                                                   LIVE_DRAIN_MIN_S)):
        with tempfile.TemporaryDirectory() as d:
            settings = load_settings(_config(Path(d)))
            pipeline = Pipeline.open(settings)
            worker = LiveWorker(pipeline, "bench", publish=lambda area, row: None, drain_min_s=drain_min_s)
            t0 = time.perf_counter()
            worker.run((line, 0) for line in lines)
            live_s = time.perf_counter() - t0
            pipeline.store.close()
        lat = np.array(worker.status.close_latency_s)
        rate = len(lines) / live_s
        print(f"live worker, {label}: {len(lines):,} lines ({ships} ships, {minutes} minutes) in {live_s:.1f} s = "
              f"{rate:,.0f} messages/s sustained (target 5,000); {bare_s['fast'] / live_s:.0%} of the fast "
              f"decoder's throughput (goal >= 50 %)")  # fmt: skip
        print(f"  minute close -> written: p50 {np.percentile(lat, 50) * 1000:.0f} ms, "
              f"p99 {np.percentile(lat, 99) * 1000:.0f} ms, max {lat.max() * 1000:.0f} ms over {lat.size} closes "
              f"of {worker.status.minutes_closed} minutes (goal p99 < 100 ms)")  # fmt: skip


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK", "") not in ("", "0")
    bench_live(minutes=10 if quick else 30, ships=150 if quick else 300)
    bench_backfill(31 if quick else 365)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
