"""The whole service under load: 50 HTTP clients on every endpoint, 20 SSE and 3 WebSocket subscribers,
while the live worker ingests 2,000 lines a second.

A real ``deci serve`` and a real ``deci ingest`` (fed simulated traffic over
loopback TCP) share one SQLite store; see :mod:`tests.load.driver` for the
phases and :func:`tests.load.driver.problems` for the criteria (no 5xx, every
minute delivered to every subscriber in order, memory and descriptors flat,
feed clients back to 0). Prints latency p50/p95/p99/max per endpoint with
the p99 as a ratio of ``/healthz``'s (the baseline: the HTTP stack alone,
measured in the same run).

``--workers 1,2`` runs the same load once per ``deci serve --workers N`` (one
after the other, in this process) and ends with p50/p99 per endpoint for each
N side by side, with the ratio to the first N's.

Run: ``python -m tests.benchmarks load`` (300 s; 30 s with ``DECI_BENCH_QUICK=1``),
``make load``, or ``python -m tests.benchmarks.bench_load --duration 60 --strict``
(``--strict``: exit status 1 when a criterion fails), or
``python -m tests.benchmarks.bench_load --duration 60 --workers 1,2``.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from tests.load.driver import (
    LoadConfig,
    feed_delays_s,
    latency_table,
    problems,
    request_rate,
    run_load,
    summary,
)


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="bench_load")
    quick = os.environ.get("DECI_BENCH_QUICK") == "1"
    parser.add_argument("--duration", type=float, default=30.0 if quick else 300.0, help="main phase, seconds")
    parser.add_argument("--rate", type=float, default=2000.0, help="lines a second fed to the worker")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a criterion fails")
    parser.add_argument("--workers", default="1", help="deci serve --workers, one run each: e.g. 1,2")
    args = parser.parse_args(argv)
    counts = [int(w) for w in str(args.workers).split(",") if w.strip()]
    tables: dict[int, dict[str, dict]] = {}
    extra: dict[int, str] = {}
    any_failed = False
    for n in counts:
        cfg = LoadConfig(duration_s=args.duration, warmup_s=min(10.0, max(3.0, args.duration / 30)),
                         rate_per_s=args.rate, sample_every_s=2.0 if args.duration >= 60 else 1.0, workers=n)
        print(f"--- deci serve --workers {n}", flush=True)
        report = run_load(cfg, log=lambda text: print(text, flush=True))
        print(summary(report))
        rows = {r["endpoint"]: r for r in latency_table(report.mix)}
        tables[n] = rows
        delays = feed_delays_s(report)
        extra[n] = (f"{request_rate(report)[0]:.0f} req/s, SSE delay p50 "
                    f"{np.median(delays) if delays.size else float('nan'):.2f} s")
        base = rows.get("healthz")
        if base:
            print(f"p99 as a ratio of /healthz's ({base['p99_ms']:.1f} ms): " + ", ".join(
                f"{name} x{r['p99_ms'] / base['p99_ms']:.1f}" for name, r in rows.items() if name != "healthz"))
        failed = problems(report)
        any_failed = any_failed or bool(failed)
        print("criteria: all met" if not failed else "criteria FAILED:\n  " + "\n  ".join(failed))
    if len(counts) > 1:
        first = counts[0]
        print(f"same load, deci serve --workers {', '.join(map(str, counts))} (one after the other); "
              f"p50 / p99 ms, and the p99 as a ratio of --workers {first}'s")
        print("  " + " ".join(f"N={n}: {extra[n]};" for n in counts))
        head = f"  {'endpoint':18s}" + "".join(f" {'N=' + str(n) + ' p50':>10s} {'p99':>8s}" for n in counts)
        print(head + "".join(f" {'x N=' + str(n):>8s}" for n in counts[1:]))
        for name in sorted(tables[first]):
            cells = "".join(f" {tables[n].get(name, {}).get('p50_ms', float('nan')):10.1f}"
                            f" {tables[n].get(name, {}).get('p99_ms', float('nan')):8.1f}" for n in counts)
            ratios = "".join(f" {tables[n].get(name, {}).get('p99_ms', float('nan')) / tables[first][name]['p99_ms']:8.2f}"
                             for n in counts[1:])
            print(f"  {name:18s}{cells}{ratios}")
    if any_failed and args.strict:
        raise SystemExit(1)


if __name__ == "__main__":
    main(sys.argv[1:])
