"""The soak: ``deci serve`` and ``deci ingest`` under the load of :mod:`tests.load.driver` for half an hour.

One :func:`tests.load.driver.run_load` with a long main phase (``SOAK_MINUTES``,
default 30): the worker fed 2,000 lines a second, 50 HTTP clients on every
endpoint, 20 SSE subscribers (all connected for the whole phase) and 3
WebSocket ones. Every ``SOAK_SAMPLE_S`` seconds (default 30; 10 when the run
is shorter than 10 minutes) the driver samples the server and the worker:
resident memory, open file descriptors, threads; the SQLite WAL's size; and,
per endpoint, p50/p99 of the requests answered since the previous sample.
The samples go to ``var/soak/soak.csv`` and a chart to ``var/soak/soak.png``.

Criteria (:func:`judge`; the exit status is 1 when one fails), over the main
phase, whose *second half* is the samples at or after its middle:

1. every criterion of :func:`tests.load.driver.problems` but its 20-second
   memory trend (no status but 200, every minute delivered, fds back to the
   baseline, ...);
2. memory: the least-squares slope of RSS over the second half, as a share of
   the second half's mean RSS, is below ``RSS_SLOPE_MAX`` (1 %) per 10
   minutes, for the server and for the worker (:func:`rss_slope_pct_per_10min`);
3. descriptors and threads flat, for both processes: over the second half,
   descriptors max - min <= ``FD_FLAT_MAX`` (:func:`spread`); threads: the
   second half's median at most ``THREADS_FLAT_MAX`` above the first half's
   (:func:`median_rise`). The server's thread pool (up to 40 threads) starts
   threads on demand and retires the ones idle for 10 s, so its count moves
   by tens from one sample to the next under a steady load without leaking,
   and a single busy moment sets a new peak (in one soak one sample of 45
   against a first-half peak of 37, back to 28-36 at once); a leak lifts the
   count for good, its median with it;
4. latency does not drift: per endpoint, the p99 of the requests of the last
   window is at most ``P99_RATIO_MAX`` (1.5) times that of the first window
   (:func:`p99_ratio`). A window is 5 minutes (a quarter of the main phase
   when that is shorter); the first starts after a warm-up of 60 s (a tenth
   of the main phase when shorter) from the start of the main phase, which
   itself follows the driver's own warm-up, so pools, caches and the thread
   pool are full before it.

Run: ``make soak`` (``SOAK_MINUTES=4 make soak`` for a short check), or
``python -m tests.load.soak``.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tests.load.driver import LoadConfig, LoadReport, problems, run_load, summary

RSS_SLOPE_MAX = 0.01
"""RSS may grow by at most 1 % of its second-half mean per 10 minutes (least-squares slope)."""
FD_FLAT_MAX = 4
"""Open descriptors over the second half: max - min at most this."""
THREADS_FLAT_MAX = 4
"""Threads: the second half's median at most this above the first half's (idle pool threads come and go)."""
P99_RATIO_MAX = 1.5
"""Per endpoint: p99 of the last window <= 1.5 x p99 of the first."""
WINDOW_S = 300.0
WARMUP_S = 60.0


# --------------------------------------------------------------------------- criteria


def rss_slope_pct_per_10min(t_s: Sequence[float], rss: Sequence[float]) -> float:
    """Least-squares slope of ``rss`` against ``t_s``, in percent of the mean ``rss`` per 10 minutes.

    Parameters
    ----------
    t_s : sequence of float
        Sample times, seconds (any origin).
    rss : sequence of float
        Resident memory at those times (any unit: the result is relative).

    Returns
    -------
    float
        ``100 * slope_per_s * 600 / mean(rss)``; NaN for fewer than 2 samples or equal times.
    """
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(rss, dtype=np.float64)
    if t.size < 2 or np.ptp(t) == 0:
        return math.nan
    tc = t - t.mean()
    slope = float(np.dot(tc, y - y.mean()) / np.dot(tc, tc))
    return 100.0 * slope * 600.0 / float(y.mean())


def spread(values: Sequence[float]) -> float:
    """``max - min`` (0 for an empty series)."""
    return float(max(values) - min(values)) if len(values) else 0.0


def median_rise(first: Sequence[float], second: Sequence[float]) -> float:
    """How far the second half's median exceeds the first half's (negative when below; 0 for an empty half)."""
    if not len(first) or not len(second):
        return 0.0
    return float(np.median(second) - np.median(first))


def p99_ratio(first_s: Sequence[float], last_s: Sequence[float]) -> float:
    """p99 of ``last_s`` over p99 of ``first_s`` (linear interpolation, numpy's default); NaN when either is empty."""
    if not len(first_s) or not len(last_s):
        return math.nan
    a, b = np.percentile(first_s, 99), np.percentile(last_s, 99)
    return float(b / a) if a > 0 else math.inf


def windows(main_s: tuple[float, float]) -> tuple[tuple[float, float], tuple[float, float]]:
    """The first window (after the warm-up) and the last one of a main phase ``(t0, t1)``, monotonic seconds."""
    t0, t1 = main_s
    span = t1 - t0
    width = min(WINDOW_S, span / 4)
    warm = min(WARMUP_S, span / 10)
    return (t0 + warm, t0 + warm + width), (t1 - width, t1)


@dataclass(frozen=True)
class Verdict:
    name: str
    value: float
    limit: float
    ok: bool

    def line(self) -> str:
        return f"  [{'ok' if self.ok else 'FAILED'}] {self.name}: {self.value:.3g} (limit {self.limit:g})"


def _in(times: Sequence[float], values: Sequence[float], lo: float, hi: float) -> list[float]:
    return [v for t, v in zip(times, values, strict=True) if lo <= t < hi]


def judge(report: LoadReport) -> list[Verdict]:
    """The soak criteria of the module docstring, each with its value and limit."""
    out = []
    t0, t1 = report.main_s
    mid = (t0 + t1) / 2
    main = [s for s in report.samples if s.phase == "main"]
    second = [s for s in main if s.t_s >= mid]
    for who in ("server", "worker"):
        figs = [(s.t_s, getattr(s, who)) for s in second if getattr(s, who) is not None]
        early = [getattr(s, who).threads for s in main if s.t_s < mid and getattr(s, who) is not None]
        t = [x for x, _ in figs]
        slope = rss_slope_pct_per_10min(t, [f.rss_kib for _, f in figs])
        out.append(Verdict(f"{who} RSS slope over the second half, % per 10 min", slope, 100 * RSS_SLOPE_MAX,
                           bool(slope < 100 * RSS_SLOPE_MAX)))
        fd = spread([f.fds for _, f in figs])
        out.append(Verdict(f"{who} fds max - min over the second half", fd, FD_FLAT_MAX, fd <= FD_FLAT_MAX))
        th = median_rise(early, [f.threads for _, f in figs])
        out.append(Verdict(f"{who} threads: second half's median - first half's", th, THREADS_FLAT_MAX,
                           th <= THREADS_FLAT_MAX))
    (a0, a1), (b0, b1) = windows(report.main_s)
    for label in sorted(report.mix.latencies_s):
        lat, done = report.mix.latencies_s[label], report.mix.done_s[label]
        ratio = p99_ratio(_in(done, lat, a0, a1), _in(done, lat, b0, b1))
        out.append(Verdict(f"p99 last / first window, {label}", ratio, P99_RATIO_MAX, bool(ratio <= P99_RATIO_MAX)))
    return out


# --------------------------------------------------------------------------- output


def interval_rows(report: LoadReport) -> list[dict]:
    """One row per sample of the main phase: process figures, WAL size, and p50/p99 (ms) per endpoint since
    the previous sample."""
    main = [s for s in report.samples if s.phase == "main"]
    labels = sorted(report.mix.latencies_s)
    rows = []
    prev = report.main_s[0]
    for s in main:
        row: dict = {
            "t_s": round(s.t_s - report.main_s[0], 1),
            "server_rss_mib": round(s.server.rss_kib / 1024, 1),
            "server_fds": s.server.fds,
            "server_threads": s.server.threads,
            "worker_rss_mib": round(s.worker.rss_kib / 1024, 1) if s.worker else "",
            "worker_fds": s.worker.fds if s.worker else "",
            "worker_threads": s.worker.threads if s.worker else "",
            "wal_mib": round(s.wal_bytes / 2**20, 2),
            "feed_clients": s.feed_clients,
        }
        for label in labels:
            lat = _in(report.mix.done_s[label], report.mix.latencies_s[label], prev, s.t_s)
            key = label.replace(" ", "_").replace("(", "").replace(")", "")
            p50, p99 = np.percentile(lat, [50, 99]) * 1000 if lat else (math.nan, math.nan)
            row[f"{key}_p50_ms"] = round(float(p50), 1)
            row[f"{key}_p99_ms"] = round(float(p99), 1)
        rows.append(row)
        prev = s.t_s
    return rows


def write_csv(rows: list[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["t_s"])
        writer.writeheader()
        writer.writerows(rows)


def write_chart(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [r["t_s"] / 60 for r in rows]
    fig, axes = plt.subplots(4, 1, figsize=(10, 12), sharex=True)
    axes[0].plot(t, [r["server_rss_mib"] for r in rows], label="server")
    axes[0].plot(t, [r["worker_rss_mib"] or math.nan for r in rows], label="worker")
    axes[0].set_ylabel("RSS, MiB")
    axes[1].plot(t, [r["server_fds"] for r in rows], label="server fds")
    axes[1].plot(t, [r["server_threads"] for r in rows], label="server threads")
    axes[1].plot(t, [r["worker_fds"] or math.nan for r in rows], label="worker fds")
    axes[1].plot(t, [r["worker_threads"] or math.nan for r in rows], label="worker threads")
    axes[1].set_ylabel("count")
    axes[2].plot(t, [r["wal_mib"] for r in rows], label="SQLite WAL")
    axes[2].set_ylabel("MiB")
    for key in [k for k in (rows[0] if rows else {}) if k.endswith("_p99_ms")]:
        axes[3].plot(t, [r[key] for r in rows], label=key[: -len("_p99_ms")])
    axes[3].set_ylabel("p99 per interval, ms")
    axes[3].set_yscale("log")
    axes[3].set_xlabel("minutes into the main phase")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
    fig.suptitle("deci serve + deci ingest soak")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str]) -> int:
    minutes = float(os.environ.get("SOAK_MINUTES", "30"))
    sample_s = float(os.environ.get("SOAK_SAMPLE_S", "30" if minutes >= 10 else "10"))
    out = Path(os.environ.get("SOAK_DIR", "var/soak"))
    cfg = LoadConfig(duration_s=60.0 * minutes, warmup_s=10.0, sample_every_s=sample_s, steady_feeds=True,
                     settle_timeout_s=30.0)
    print(f"soak: {minutes:g} minutes, a sample every {sample_s:g} s, output in {out}", flush=True)
    t = time.monotonic()
    report = run_load(cfg, log=lambda text: print(text, flush=True))
    print(summary(report))
    rows = interval_rows(report)
    write_csv(rows, out / "soak.csv")
    write_chart(rows, out / "soak.png")
    print(f"wrote {out / 'soak.csv'} ({len(rows)} samples) and {out / 'soak.png'} in {time.monotonic() - t:.0f} s")
    failed = [p for p in problems(report) if not p.startswith("server RSS grew")]
    verdicts = judge(report)
    print("soak criteria:")
    for p in failed:
        print(f"  [FAILED] {p}")
    for v in verdicts:
        print(v.line())
    bad = failed or [v for v in verdicts if not v.ok]
    print("soak: all criteria met" if not bad else "soak: FAILED")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
