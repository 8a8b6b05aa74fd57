"""The whole service under load: 50 HTTP clients on every endpoint, 20 SSE and 3 WebSocket subscribers,
while the live worker ingests 2,000 lines a second.

A real ``deci serve`` and a real ``deci ingest`` (fed simulated traffic over
loopback TCP) share one SQLite store; see :mod:`tests.load.driver` for the
phases and :func:`tests.load.driver.problems` for the criteria (no 5xx, every
minute delivered to every subscriber in order, memory and descriptors flat,
feed clients back to 0). Prints latency p50/p95/p99/max per endpoint with
the p99 as a ratio of ``/healthz``'s (the baseline: the HTTP stack alone,
measured in the same run).

Run: ``python -m tests.benchmarks load`` (300 s; 30 s with ``DECI_BENCH_QUICK=1``),
``make load``, or ``python -m tests.benchmarks.bench_load --duration 60 --strict``
(``--strict``: exit status 1 when a criterion fails).
"""

from __future__ import annotations

import argparse
import os
import sys

from tests.load.driver import LoadConfig, latency_table, problems, run_load, summary


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="bench_load")
    quick = os.environ.get("DECI_BENCH_QUICK") == "1"
    parser.add_argument("--duration", type=float, default=30.0 if quick else 300.0, help="main phase, seconds")
    parser.add_argument("--rate", type=float, default=2000.0, help="lines a second fed to the worker")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a criterion fails")
    args = parser.parse_args(argv)
    cfg = LoadConfig(duration_s=args.duration, warmup_s=min(10.0, max(3.0, args.duration / 30)),
                     rate_per_s=args.rate, sample_every_s=2.0 if args.duration >= 60 else 1.0)
    report = run_load(cfg, log=lambda text: print(text, flush=True))
    print(summary(report))
    rows = {r["endpoint"]: r for r in latency_table(report.mix)}
    base = rows.get("healthz")
    if base:
        print(f"p99 as a ratio of /healthz's ({base['p99_ms']:.1f} ms): " + ", ".join(
            f"{name} x{r['p99_ms'] / base['p99_ms']:.1f}" for name, r in rows.items() if name != "healthz"))
    failed = problems(report)
    print("criteria: all met" if not failed else "criteria FAILED:\n  " + "\n  ".join(failed))
    if failed and args.strict:
        raise SystemExit(1)


if __name__ == "__main__":
    main(sys.argv[1:])
