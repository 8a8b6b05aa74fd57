"""Snapshot building throughput for a year of Messina-scale traffic.

About 23 million position reports a year (the thesis's count), ~30 ships in
the Strait at any time, Class A and B reporting rates, some reports outside
the area. Positions are generated directly as columns with numpy (no NMEA).
The builder runs chunk by chunk (``build_snapshots_chunked``, one chunk of
minutes at a time with its history), and is compared with the bare pandas
``groupby(["mmsi", "minute"]).last()`` on the same rows, measured in the same
run.

``DECI_BENCH_QUICK=1`` runs one month instead of a year.
``python -m tests.benchmarks snapshots``
"""

from __future__ import annotations

import os
import time

import numpy as np
import pandas as pd

from ingest.areas import Area
from ingest.schema import POSITION_COLUMNS
from ingest.snapshots import SnapshotParams, build_snapshots_chunked
from ingest.units import MINUTE_MS

YEAR_START_MS = 1_672_531_200_000  # 2023-01-01 UTC
REPORTS_PER_YEAR = 23_000_000
SLOTS = 38          # ship "slots": a slot holds one ship at a time, ships change every few hours
MESSINA = (15.45, 37.90, 15.80, 38.35)


def _reflect(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    span = hi - lo
    u = np.mod(x - lo, 2 * span)
    return lo + span - np.abs(u - span)


def synthetic_positions(days: int, seed: int = 7) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Columnar positions (sorted by time) and one static per ship."""
    rng = np.random.default_rng(seed)
    span_ms = days * 86_400_000
    target = int(REPORTS_PER_YEAR * days / 365)
    # ship visits: per slot, consecutive visits of 1-6 h
    visit_ms = rng.uniform(3_600_000, 6 * 3_600_000, size=(SLOTS, int(span_ms / 3_600_000) + 2))
    starts = np.cumsum(visit_ms, axis=1) - visit_ms
    keep = starts < span_ms
    v_start = starts[keep]
    v_len = np.minimum(visit_ms[keep], span_ms - v_start)
    nv = v_start.size
    is_b = rng.random(nv) < 0.3
    sog = np.where(rng.random(nv) < 0.15, rng.uniform(0, 0.5, nv), rng.uniform(4, 22, nv))
    # mean interval so that the total is about `target`
    base = np.where(is_b, 2.0, 1.0) * (v_len.sum() / target) * (1.0 - 0.5 * is_b.mean())
    counts = np.maximum(1, (v_len / base).astype(np.int64))
    n = int(counts.sum())
    visit = np.repeat(np.arange(nv), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    k = np.arange(n) - first
    t = v_start[visit] + (k + rng.uniform(0, 0.9, n)) * base[visit]
    mmsi = 247_000_000 + visit  # one MMSI per visit
    lon0 = rng.uniform(MESSINA[0] - 0.02, MESSINA[2] + 0.02, nv)
    lat0 = rng.uniform(MESSINA[1], MESSINA[3], nv)
    heading = rng.uniform(0, 2 * np.pi, nv)
    step = sog / 3600.0 / 60.0 / 1000.0  # degrees per ms, roughly
    dt = t - v_start[visit]
    # straight tracks reflected at the box edges (lon slightly wider: some reports fall outside)
    lon = _reflect(lon0[visit] + np.sin(heading[visit]) * step[visit] * dt, MESSINA[0] - 0.02, MESSINA[2] + 0.02)
    lat = _reflect(lat0[visit] + np.cos(heading[visit]) * step[visit] * dt, MESSINA[1], MESSINA[3])
    order = np.argsort(t, kind="stable")
    positions = pd.DataFrame({
        "time_ms": (YEAR_START_MS + t[order]).astype(np.int64),
        "mmsi": mmsi[order].astype(np.int64),
        "msg_type": np.where(is_b[visit[order]], 18, 1).astype(np.int16),
        "lat": lat[order], "lon": lon[order],
        "sog_knots": (sog[visit] + rng.normal(0, 0.2, n).clip(-0.2, 0.2)).clip(0)[order],
        "cog_deg": np.degrees(heading[visit[order]]), "heading_deg": np.nan,
        "nav_status": np.where(sog[visit[order]] < 0.5, 1, 0).astype(np.int16),
        "ship_class": np.where(is_b[visit[order]], "B", "A").astype(object),
    }).astype(POSITION_COLUMNS)
    statics = pd.DataFrame({
        "time_ms": (YEAR_START_MS + v_start).astype(np.int64), "mmsi": (247_000_000 + np.arange(nv)).astype(np.int64),
        "length_m": np.where(rng.random(nv) < 0.1, np.nan, rng.uniform(10, 300, nv)),
    })
    return positions, statics


def baseline_groupby_last(positions: pd.DataFrame) -> int:
    frame = positions.assign(minute=positions["time_ms"] // MINUTE_MS)
    return len(frame.groupby(["mmsi", "minute"], sort=False).last())


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK", "") not in ("", "0")
    days = 31 if quick else 365
    t0 = time.perf_counter()
    positions, statics = synthetic_positions(days)
    gen_s = time.perf_counter() - t0
    area = Area.from_bbox("messina", list(MESSINA))
    params = SnapshotParams()
    print(f"data: {days} days, {len(positions):,} position reports, {positions['mmsi'].nunique():,} ships "
          f"(generated in {gen_s:.1f} s)", flush=True)

    t0, c0 = time.perf_counter(), time.process_time()
    rows = minutes = 0
    for chunk in build_snapshots_chunked(positions, statics, [area], params, chunk_ms=7 * 86_400_000):
        rows += len(chunk)
        minutes += chunk["minute"].nunique()
    ours_s, ours_cpu = time.perf_counter() - t0, time.process_time() - c0

    t0, c0 = time.perf_counter(), time.process_time()
    groups = baseline_groupby_last(positions)
    base_s, base_cpu = time.perf_counter() - t0, time.process_time() - c0

    n = len(positions)
    print(f"snapshots: {minutes:,} minutes, {rows:,} ship rows ({rows / max(minutes, 1):.1f} ships a minute)")
    print(f"build_snapshots (weekly chunks, radii included): {ours_s:.2f} s wall ({ours_cpu:.2f} s CPU) = "
          f"{n / ours_s:,.0f} reports/s, {minutes / ours_s:,.0f} minutes/s")
    print(f"baseline pandas groupby(mmsi, minute).last(): {base_s:.2f} s wall ({base_cpu:.2f} s CPU) = "
          f"{n / base_s:,.0f} reports/s ({groups:,} groups)")
    print(f"ratio build/baseline time: {ours_s / base_s:.2f}x wall, {ours_cpu / base_cpu:.2f}x CPU")
    if not quick:
        print(f"year budget for the snapshot step: 45 s; used {ours_s:.1f} s")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
