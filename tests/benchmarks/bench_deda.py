"""Benchmark of DEDA (:func:`service.deda.deviation`) on two scanned-sphere clouds.

``python -m tests.benchmarks deda`` prints, for a model and a test cloud of
500,000 points each (``DECI_BENCH_QUICK=1``: 100,000 each) on a sphere of
50 mm radius, with a radius that holds ~30 neighbours in each cloud (~60 in
the joint cloud):

* the time of :func:`service.deda.deviation` and its throughput in joint
  points per second (target: under 2 minutes at 500 k + 500 k on 2 cores);
* the time of the *floor*: the plainest cKDTree-plus-numpy pass any
  implementation must make (one k-d tree of the joint cloud, its neighbour
  pairs within the radius chunk by chunk, and the ten moment sums of the
  joint neighbourhoods by ``np.bincount``; no union, no own-cloud moments,
  no validation, no entropy), and the ratio deviation/floor.

The test cloud is an independent sampling of the same sphere with 0.02 mm of
normal noise, so the clouds share no point and the joint cloud has 1 M points.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
from scipy.spatial import cKDTree

from service.deda import PAIRS_PER_CHUNK, deviation

SPHERE_MM = 50.0
NEIGHBOURS = 30


def sphere(rng: np.random.Generator, n: int, noise_mm: float) -> np.ndarray:
    """``n`` points uniform on a sphere of ``SPHERE_MM``, with normal noise along the radius."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return v * (SPHERE_MM + rng.normal(scale=noise_mm, size=n))[:, None]


def radius_for(n: int, neighbours: int) -> float:
    """Radius whose disc on the sphere holds ``neighbours`` of ``n`` points on average."""
    return SPHERE_MM * math.sqrt(4.0 * neighbours / n)


def floor_pass(points: np.ndarray, radius: float) -> float:
    """The minimal pass: k-d tree, neighbour pairs chunk by chunk, ten bincount sums. A checksum."""
    tree = cKDTree(points)
    n = points.shape[0]
    check = 0.0
    step = max(1, PAIRS_PER_CHUNK // (2 * NEIGHBOURS))
    for start in range(0, n, step):
        stop = min(n, start + step)
        pairs = cKDTree(points[start:stop]).sparse_distance_matrix(tree, radius, output_type="ndarray")
        i = pairs["i"].astype(np.int64)
        u = points[pairs["j"]] - points[start + i]
        ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
        m = stop - start
        check += float(np.bincount(i, minlength=m)[0])
        for w in (ux, uy, uz, ux * ux, uy * uy, uz * uz, ux * uy, ux * uz, uy * uz):
            check += float(np.bincount(i, weights=w, minlength=m)[0])
    return check


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK", "") not in ("", "0")
    n = 100_000 if quick else 500_000
    rng = np.random.default_rng(33)
    model = sphere(rng, n, 0.0)
    test = sphere(rng, n, 0.02)
    r = radius_for(n, NEIGHBOURS)
    print(
        f"mode: {'quick' if quick else 'full'} ({n:,} + {n:,} points; DECI_BENCH_QUICK=1 for 100 k), "
        f"sphere {SPHERE_MM:g} mm, radius {r:.3f} mm",
        flush=True,
    )
    started = time.perf_counter()
    res = deviation(model, test, r)
    deda_s = time.perf_counter() - started
    started = time.perf_counter()
    floor_pass(res.points, r)
    floor_s = time.perf_counter() - started
    k = res.neighbours_joint
    print(
        f"  deviation: {deda_s:.1f} s, {res.n_joint / deda_s:,.0f} joint points/s; Q = {res.Q:.4g}; "
        f"joint k median {np.median(k):.0f} (p10 {np.quantile(k, 0.1):.0f}, p90 {np.quantile(k, 0.9):.0f})"
        + ("; target < 120 s" if not quick else f"; 500 k + 500 k extrapolated {deda_s * 5:.0f} s (target < 120 s)")
    )
    print(f"  floor pass: {floor_s:.1f} s; ratio deviation/floor {deda_s / floor_s:.2f}", flush=True)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
