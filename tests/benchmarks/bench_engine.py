"""Benchmark of the DECI engine on snapshots shaped like the thesis's Strait of Messina case.

``python -m tests.benchmarks engine`` prints, in one run:

* over one year of minutes (525,600 snapshots of 20-40 ships;
  ``DECI_BENCH_QUICK=1`` for a tenth), fed one month (43,800 minutes) per call
  as a backfill would, the time and snapshots per second of

  - the *baseline*: the batch engine as it was before the compiled kernel
    (:mod:`tests.benchmarks.engine_baseline`, a frozen copy);
  - the engine with its default kernel (:func:`service.engine.kernel_in_use`,
    the compiled one when numba is installed) and with the numpy kernel;
  - the *floor*: the simplest numpy pass the baseline's algorithm must make
    over the same snapshots (pairwise offsets and distances, the
    neighbourhood mask, and the five masked sums; no validation, no sorting,
    no entropy), run with the same stacking;

  with the ratios baseline/engine and engine/floor, and how far the engine's
  results are from the baseline's (neighbourhood sizes must be equal, values
  within rounding);
* for single snapshots of 1,000, 5,000 and 20,000 ships, the time and the peak
  memory of :func:`compute_deci` (``tracemalloc``) against the baseline and
  the floor.

The compiled kernel is compiled (or loaded from numba's cache) once, before
any timing; that time is printed on its own.

Positions are uniform in the area's bbox [15.45, 37.90, 15.80, 38.35] (degrees);
radii come from :func:`ingest.radius.radius_terms_batch` (Eq. 25-26) with a
realistic mix of ships: 45 % stationary (r = 0), moving ones at 2-25 kn with
the ITU-R M.1371 nominal report interval of their speed, lengths 15-300 m, 10 %
of lengths unknown. Targets (2-core machine): a year in under 20 s, 5,000 ships
in under 0.5 s, the engine at least 3x faster than the baseline in the same run.

The machine's load changes from minute to minute on a shared machine: the year
is measured month by month with every variant in turn, so read the ratios.
Profiles of one month (43,800 snapshots): ``python -m cProfile -s tottime`` on
a script calling :func:`compute_deci_batch` once per kernel.
"""

from __future__ import annotations

import os
import time
import tracemalloc

import numpy as np

from ingest.radius import radius_terms_batch
from service.engine import BLOCK_ELEMENTS, compute_deci, compute_deci_batch, kernel_in_use
from tests.benchmarks import engine_baseline

BBOX = (15.45, 37.90, 15.80, 38.35)
MINUTES_PER_YEAR = 525_600
MINUTES_PER_MONTH = 43_800
SHIPS_MIN, SHIPS_MAX = 20, 40
SINGLE_SIZES = (1_000, 5_000, 20_000)


def synthetic_minutes(rng: np.random.Generator, minutes: int):
    """Columnar snapshots: minute key, x, y (degrees) and radius (degrees) per row."""
    sizes = rng.integers(SHIPS_MIN, SHIPS_MAX + 1, size=minutes)
    keys = np.repeat(np.arange(minutes, dtype=np.int64), sizes)
    x, y, r = _ships(rng, keys)
    return keys, x, y, r


def _ships(rng: np.random.Generator, keys: np.ndarray):
    n = keys.shape[0]
    x = rng.uniform(BBOX[0], BBOX[2], n)
    y = rng.uniform(BBOX[1], BBOX[3], n)
    moving = rng.random(n) >= 0.45
    sog = np.where(moving, rng.uniform(2.0, 25.0, n), 0.0)
    interval = np.select([~moving, sog <= 14.0, sog <= 23.0], [180.0, 10.0, 6.0], 2.0)
    length = np.where(rng.random(n) < 0.10, 0.0, rng.uniform(15.0, 300.0, n))
    radius = radius_terms_batch(keys, x, y, sog, interval, length).radius_deg
    return x, y, radius


def floor_moments(keys: np.ndarray, x: np.ndarray, y: np.ndarray, r: np.ndarray) -> float:
    """The minimal pass: per snapshot, pairwise offsets, distances, mask and five masked sums.

    Rows must be sorted by key (as :func:`synthetic_minutes` makes them). Snapshots of equal
    size are stacked as the engine stacks them. Returns a checksum so nothing is optimised away.
    """
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    sizes = np.diff(np.r_[starts, keys.shape[0]])
    check = 0.0
    for size in np.unique(sizes):
        group = starts[sizes == size]
        per_block = max(1, BLOCK_ELEMENTS // (int(size) * int(size)))
        for b in range(0, group.shape[0], per_block):
            idx = group[b : b + per_block, None] + np.arange(size)
            check += _floor_block(x[idx], y[idx], r[idx])
    return check


def _floor_block(x: np.ndarray, y: np.ndarray, r: np.ndarray) -> float:
    dx = x[..., None, :] - x[..., :, None]
    dy = y[..., None, :] - y[..., :, None]
    mask = dx * dx + dy * dy <= (r * r)[..., :, None]
    mdx = np.where(mask, dx, 0.0)
    mdy = np.where(mask, dy, 0.0)
    sums = (mdx.sum(-1), mdy.sum(-1), (mdx * dx).sum(-1), (mdy * dy).sum(-1), (mdx * dy).sum(-1))
    return float(sum(s[..., 0].sum() for s in sums))


def floor_single(x: np.ndarray, y: np.ndarray, r: np.ndarray) -> float:
    """The same minimal pass over one large snapshot, row block by row block."""
    n = x.shape[0]
    step = max(1, BLOCK_ELEMENTS // n)
    check = 0.0
    for start in range(0, n, step):
        sl = slice(start, start + step)
        dx = x[None, :] - x[sl, None]
        dy = y[None, :] - y[sl, None]
        mask = dx * dx + dy * dy <= (r[sl] * r[sl])[:, None]
        mdx = np.where(mask, dx, 0.0)
        mdy = np.where(mask, dy, 0.0)
        sums = (mdx.sum(1), mdy.sum(1), (mdx * dx).sum(1), (mdy * dy).sum(1), (mdx * dy).sum(1))
        check += float(sum(s[0] for s in sums))
    return check


def _best_of(repeats: int, fn, *args) -> float:
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        fn(*args)
        best = min(best, time.perf_counter() - started)
    return best


def bench_year(rng: np.random.Generator, minutes: int) -> None:
    months = []
    for start in range(0, minutes, MINUTES_PER_MONTH):
        months.append(synthetic_minutes(rng, min(MINUTES_PER_MONTH, minutes - start)))
    rows = sum(m[0].shape[0] for m in months)
    moving = sum(int(np.count_nonzero(m[3] > 0)) for m in months) / rows
    r_pos = np.concatenate([m[3][m[3] > 0] for m in months])
    print(
        f"year: {minutes:,} minutes, {rows:,} ship rows, {moving:.0%} moving, "
        f"radius median {np.median(r_pos):.3f} deg (p10 {np.quantile(r_pos, 0.1):.3f}, "
        f"p90 {np.quantile(r_pos, 0.9):.3f})",
        flush=True,
    )
    kernel = kernel_in_use()
    runs = {
        "baseline engine": lambda k, x, y, r: engine_baseline.compute_deci_batch(k, x, y, r),
        f"engine ({kernel})": lambda k, x, y, r: compute_deci_batch(k, x, y, r),
        "engine (numpy)": lambda k, x, y, r: compute_deci_batch(k, x, y, r, kernel="numpy"),
        "floor pass": floor_moments,
    }
    timings = dict.fromkeys(runs, 0.0)
    gaps = {name: Gap() for name in runs}
    # Month by month, every variant in turn: a change of the machine's load hits them all alike.
    for month in months:
        want = None
        for name, fn in runs.items():
            started = time.perf_counter()
            res = fn(*month)
            timings[name] += time.perf_counter() - started
            if name == "floor pass":
                continue
            assert int(res.n.sum()) == month[0].shape[0]
            if want is None:
                want = res
            else:
                gaps[name].add(want, res)
    scale = MINUTES_PER_YEAR / minutes
    base_s = timings["baseline engine"]
    floor_s = timings["floor pass"]
    for name, seconds in timings.items():
        versus = "" if name == "floor pass" else (
            f"; baseline/this {base_s / seconds:5.2f}, this/floor {seconds / floor_s:4.2f}; "
            + ("the reference" if name == "baseline engine" else gaps[name].text()))
        print(
            f"  {name + ':':18s}{seconds:6.2f} s, {minutes / seconds:9,.0f} snapshots/s "
            f"(a year: {seconds * scale:5.1f} s){versus}",
            flush=True,
        )


class Gap:
    """How far an engine's results are from the baseline's: k must be equal, values within rounding."""

    def __init__(self) -> None:
        self.same_k = True
        self.rel = 0.0

    def add(self, want, got) -> None:
        self.same_k &= bool(np.array_equal(want.neighbours, got.neighbours))
        for u, v in ((want.values, got.values), (want.index, got.index)):
            scale = np.maximum(np.abs(u), np.finfo(np.float64).tiny)
            self.rel = max(self.rel, float(np.max(np.abs(u - v) / scale, initial=0.0)))

    def text(self) -> str:
        return f"k {'identical' if self.same_k else 'DIFFERENT'}, max relative difference {self.rel:.1e}"


def bench_single(rng: np.random.Generator, n: int) -> None:
    keys = np.zeros(n, dtype=np.int64)
    x, y, r = _ships(rng, keys)
    points = np.column_stack((x, y))
    repeats = 3 if n <= 5_000 else 1
    engine_s = _best_of(repeats, compute_deci, points, r)
    base_s = _best_of(repeats, _baseline_single, x, y, r)
    floor_s = _best_of(repeats, floor_single, x, y, r)
    tracemalloc.start()
    compute_deci(points, r)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    target = " (target < 0.5 s)" if n == 5_000 else ""
    print(
        f"single snapshot of {n:,} ships ({np.count_nonzero(r > 0) / n:.0%} moving): "
        f"{engine_s:.3f} s{target} ({kernel_in_use()}), peak memory {peak / 2**20:.1f} MiB; "
        f"baseline {base_s:.3f} s, baseline/engine {base_s / engine_s:.2f}; floor {floor_s:.3f} s, "
        f"engine/floor {engine_s / floor_s:.2f}",
        flush=True,
    )


def _baseline_single(x: np.ndarray, y: np.ndarray, r: np.ndarray) -> None:
    engine_baseline.compute_deci_batch(np.zeros(x.shape[0], dtype=np.int64), x, y, r)


def warm_up() -> None:
    """Compile (or load from numba's cache) the default kernel, and say how long it took."""
    started = time.perf_counter()
    compute_deci([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], 2.0)
    print(f"kernel: {kernel_in_use()}, ready in {time.perf_counter() - started:.2f} s "
          "(compilation or numba's cache; DECI_ENGINE__KERNEL=numpy for the numpy one)", flush=True)


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK", "") not in ("", "0")
    rng = np.random.default_rng(2016)
    minutes = MINUTES_PER_YEAR // 10 if quick else MINUTES_PER_YEAR
    print(f"mode: {'quick (a tenth of a year)' if quick else 'full year'}; DECI_BENCH_QUICK=1 for quick")
    warm_up()
    bench_year(rng, minutes)
    for n in SINGLE_SIZES:
        bench_single(rng, n)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
