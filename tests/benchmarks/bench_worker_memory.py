"""The live worker's resident memory over a long feed: per-ship rows, and Arrow's allocator.

``python -m tests.benchmarks worker_memory`` feeds one :class:`service.live.LiveWorker` a
simulated feed of 500 ships (``DECI_BENCH_MEMORY_MINUTES`` simulated minutes, default 600,
starting 4 hours before a UTC midnight, so the Parquet day rolls over) as fast as it goes, in a
fresh process for each case, and prints its RSS every 100,000 lines:

* minutes only (``store.write_ships = false``), with what ``deci ingest``, ``deci run`` and
  ``deci serve`` set (:func:`service.commands._common.limit_memory_growth`): the baseline;
* with per-ship rows and Arrow's default pool (mimalloc in the wheels), glibc as it comes;
* with per-ship rows and what the commands set (Arrow's buffers from the system allocator,
  glibc's arenas capped).

The figure is the spread of RSS after the first 100,000 lines against the baseline's.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

LINES_PER_SAMPLE = 100_000
START_MS = 1_514_764_800_000 + 20 * 3_600_000  # 2018-01-01T20:00Z: the day rolls over after 4 hours

CASES = (
    ("minutes only", {"ships": "0", "pool": "commands"}),
    ("per-ship rows, Arrow's default pool", {"ships": "1", "pool": "default"}),
    ("per-ship rows, as the commands set", {"ships": "1", "pool": "commands"}),
)


def _rss_mib() -> float:
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _child(minutes: int, ships: bool, pool: str) -> None:
    """One case, in this (fresh) process: prints one RSS figure (MiB) per sample."""
    from service.commands._common import limit_memory_growth

    if pool == "commands":
        limit_memory_growth()
    from ingest.simulate import simulate
    from service.live import LiveWorker
    from service.pipeline import Pipeline
    from service.settings import load_settings
    from tests.benchmarks.bench_pipeline import MESSINA, _config

    with tempfile.TemporaryDirectory() as d:
        settings = load_settings(_config(Path(d), write_ships=ships))
        pipeline = Pipeline.open(settings)
        worker = LiveWorker(pipeline, "memory", publish=lambda area, row: None)
        n = 0
        for _, line in simulate(MESSINA, ships=500, seed=3, start_ms=START_MS, duration_s=minutes * 60):
            worker.feed(line, None)
            n += 1
            if n % LINES_PER_SAMPLE == 0:
                print(f"{_rss_mib():.0f}", flush=True)
        worker.drain(final=True)
        worker.finish_writes()
        pipeline.store.close()


def main(argv: list[str]) -> None:
    minutes = int(os.environ.get("DECI_BENCH_MEMORY_MINUTES", "600"))
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    env.pop("ARROW_DEFAULT_MEMORY_POOL", None)
    spreads = {}
    for label, case in CASES:
        out = subprocess.run(
            [sys.executable, "-m", "tests.benchmarks.bench_worker_memory", "--child", str(minutes), case["ships"],
             case["pool"]], env=env, cwd=root, capture_output=True, text=True, check=True, timeout=3600,
        ).stdout.split()
        rss = [float(x) for x in out]
        spreads[label] = (min(rss[1:] or rss), max(rss[1:] or rss)) if rss else (float("nan"), float("nan"))
        print(f"worker RSS, {label} ({minutes} simulated minutes of 500 ships), MiB every "
              f"{LINES_PER_SAMPLE:,} lines: {' '.join(f'{x:.0f}' for x in rss)}", flush=True)
    base = spreads["minutes only"][1]
    for label, (lo, hi) in spreads.items():
        print(f"  {label}: {lo:.0f}-{hi:.0f} MiB after the first sample, peak {hi - base:+.0f} MiB against "
              "minutes only")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        _child(int(sys.argv[2]), sys.argv[3] == "1", sys.argv[4])
    else:
        main(sys.argv[1:])
