"""The engine's kernels against each other and against plain computations: the compiled one
(numba) must give the neighbourhoods of the numpy reference exactly and its values to rounding.

The general cases (hand-computed clouds, exact arithmetic, the reference loop, batch == single)
run with both kernels in test_engine.py and test_engine_noise.py. Here: the shortcuts of the
compiled kernel (whole-snapshot neighbourhoods found by the bounding-box corner, zero radii),
its formula against ``entropy_from_moments``, and the choice of kernel.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pandas as pd
import pytest

from ingest.errors import ConfigError
from ingest.units import metres_to_degrees
from service import engine
from service.engine import compute_deci, compute_deci_batch

needs_numba = pytest.mark.skipif("numba" not in engine.available_kernels(), reason="numba is not installed")
C = (2 * math.pi * math.e) ** 2


def loop_k(pts: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Neighbourhood sizes by the engine's test written plainly: dx² + dy² <= r² per pair."""
    out = np.zeros(pts.shape[0], dtype=np.int64)
    for i in range(pts.shape[0]):
        count = 0
        for j in range(pts.shape[0]):
            dx = float(pts[j, 0]) - float(pts[i, 0])
            dy = float(pts[j, 1]) - float(pts[i, 1])
            count += dx * dx + dy * dy <= float(radii[i]) * float(radii[i])
        out[i] = count
    return out


def exact_h(points: list[tuple[float, float]]) -> float:
    """h of one neighbourhood from its exact covariance (Fractions), docs/method.md §1."""
    pts = [(Fraction(x), Fraction(y)) for x, y in points]
    k = len(pts)
    if k < 2:
        return 0.0
    mx = sum(p[0] for p in pts) / k
    my = sum(p[1] for p in pts) / k
    cxx = sum((p[0] - mx) ** 2 for p in pts) / (k - 1)
    cyy = sum((p[1] - my) ** 2 for p in pts) / (k - 1)
    cxy = sum((p[0] - mx) * (p[1] - my) for p in pts) / (k - 1)
    arg = (cxx + cyy) ** 2 if k == 2 else max(cxx * cyy - cxy * cxy, Fraction(0))
    return 0.5 * math.log1p(C * float(arg))


def corner_radii(pts: np.ndarray) -> np.ndarray:
    """Each point's radius to the farthest corner of the bounding box, as the kernel rounds it."""
    far_x = np.maximum(pts[:, 0] - pts[:, 0].min(), pts[:, 0].max() - pts[:, 0])
    far_y = np.maximum(pts[:, 1] - pts[:, 1].min(), pts[:, 1].max() - pts[:, 1])
    return np.sqrt(far_x * far_x + far_y * far_y)


@needs_numba
def test_radius_at_the_farthest_corner_is_inclusive_and_one_ulp_less_is_not():
    # (0, 0) and (3, 4) are the corners: 5 apart exactly, so r = 5 reaches all and 5⁻ misses one.
    pts = np.array([[0.0, 0.0], [3.0, 4.0], [1.0, 2.0], [2.0, 1.0]])
    for r0, want in ((5.0, 4), (math.nextafter(5.0, 0.0), 3)):
        radii = np.array([r0, 0.0, 10.0, 10.0])
        for kernel in engine.available_kernels():
            res = compute_deci(pts, radii, kernel=kernel)
            assert res.neighbours[0] == want, kernel
            assert res.neighbours.tolist() == loop_k(pts, radii).tolist()
        members = [tuple(p) for p in pts.tolist()] if want == 4 else [tuple(p) for p in pts[[0, 2, 3]].tolist()]
        assert compute_deci(pts, radii, kernel="numba").entropy[0] == pytest.approx(exact_h(members), rel=1e-14)


@needs_numba
@pytest.mark.parametrize("seed", range(4))
def test_radii_on_the_boundary_give_the_reference_neighbourhoods(seed):
    """Radii exactly at the corner distance, one ulp either side, and at ship-to-ship distances."""
    rng = np.random.default_rng(seed)
    for n in (2, 3, 7, 30, 64):
        pts = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(n, 2))
        corner = corner_radii(pts)
        partner = rng.integers(0, n, size=n)
        to_ship = np.hypot(pts[partner, 0] - pts[:, 0], pts[partner, 1] - pts[:, 1])
        for radii in (corner, np.nextafter(corner, 0.0), np.nextafter(corner, np.inf), to_ship,
                      np.nextafter(to_ship, 0.0), np.where(rng.random(n) < 0.5, 0.0, corner)):
            want = loop_k(pts, radii)
            fast = compute_deci(pts, radii, kernel="numba")
            ref = compute_deci(pts, radii, kernel="numpy")
            np.testing.assert_array_equal(fast.neighbours, want)
            np.testing.assert_array_equal(ref.neighbours, want)
            np.testing.assert_allclose(fast.entropy, ref.entropy, rtol=1e-10, atol=0)
            np.testing.assert_array_equal(fast.values == 0, ref.values == 0)


@needs_numba
def test_whole_snapshot_rows_share_the_exact_covariance_at_degree_scale():
    # Thirty ships within 60 m near 38 N, every radius reaching the whole snapshot: one
    # covariance for all, computed once from offsets from the mean; exact (Fractions) to 1e-9.
    rng = np.random.default_rng(8)
    pts = np.array([15.6, 38.0]) + metres_to_degrees(rng.uniform(0, 60.0, size=(30, 2)))
    radii = corner_radii(pts) * 1.5
    res = compute_deci(pts, radii, kernel="numba")
    assert res.neighbours.tolist() == [30] * 30
    assert np.unique(res.entropy).shape == (1,)  # the same bits for every row
    assert res.entropy[0] == pytest.approx(exact_h([tuple(p) for p in pts.tolist()]), rel=1e-9)
    np.testing.assert_allclose(res.entropy, compute_deci(pts, radii, kernel="numpy").entropy, rtol=1e-9)


@needs_numba
def test_degree_scale_close_pairs_in_partial_neighbourhoods():
    # Pairs of ships 3-8 m apart, the pairs kilometres from each other: each neighbourhood is
    # its pair (k = 2), a partial one, summed from offsets from the ship itself.
    rng = np.random.default_rng(21)
    centres = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(12, 2))
    gap = metres_to_degrees(rng.uniform(3.0, 8.0, size=(12, 2)))
    pts = np.concatenate([centres, centres + gap])
    radii = np.full(24, metres_to_degrees(20.0))
    res = compute_deci(pts, radii, kernel="numba")
    assert res.neighbours.tolist() == [2] * 24
    for i in range(24):
        j = (i + 12) % 24
        want = exact_h([tuple(pts[i]), tuple(pts[j])])
        assert res.entropy[i] == pytest.approx(want, rel=1e-9)


@needs_numba
@pytest.mark.parametrize("noisy", [False, True], ids=["thesis", "noise"])
def test_compiled_formula_is_entropy_from_moments_to_the_last_bit_or_two(noisy):
    """The same moments give the same h and deci in the compiled kernel and in numpy, to 2 ulp.

    Equal bits where numpy's ``log`` and ``exp`` are the C library's; on a CPU with AVX-512
    numpy uses its own vectorised ones, which differ from the C library's (the compiled kernel's)
    by at most one unit in the last place.
    """
    from service import engine_numba

    assert engine_numba.ENTROPY_CONSTANT == engine.ENTROPY_CONSTANT
    rng = np.random.default_rng(5)
    sizes = rng.integers(1, 40, size=300).astype(np.int64)
    starts = np.r_[0, np.cumsum(sizes)[:-1]].astype(np.int64)
    n = int(sizes.sum())
    x = rng.uniform(15.45, 15.80, n)
    y = rng.uniform(37.90, 38.35, n)
    r = np.where(rng.random(n) < 0.4, 0.0, rng.uniform(0.0, 0.5, n))
    r[rng.random(n) < 0.1] = np.inf
    s = rng.uniform(0, metres_to_degrees(30.0), n) ** 2 if noisy else np.zeros(n)
    moments = [np.zeros(n, dtype=np.int64)] + [np.zeros(n) for _ in range(5)]
    everything = np.ones(n, dtype=bool)
    engine_numba.dense_moments(x, y, r, r * r, starts, sizes, everything, *moments)
    k, h, v = np.zeros(n, dtype=np.int64), np.zeros(n), np.zeros(n)
    engine_numba.dense_deci(x, y, r, r * r, s, starts, sizes, everything, k, h, v)
    want_h = engine.entropy_from_moments(*moments, r, s if noisy else None)
    np.testing.assert_array_equal(k, moments[0])
    np.testing.assert_array_max_ulp(h, want_h, maxulp=2)
    np.testing.assert_array_max_ulp(v, engine.deci_from_entropy(want_h), maxulp=2)
    assert np.array_equal(h == 0, want_h == 0)  # the empty and single-ship cases exactly


@pytest.mark.parametrize("kernel", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_rows_sorted_by_key_or_not_give_the_same_bits(kernel):
    # The same rows in the same order, keyed once in increasing order (no sort needed) and once
    # by a shuffled relabelling of the snapshots (sorted first): the same snapshots, the same bits.
    rng = np.random.default_rng(13)
    sizes = rng.integers(1, 45, size=400)
    snapshot = np.repeat(np.arange(400, dtype=np.int64), sizes)
    n = snapshot.shape[0]
    x = rng.uniform(15.45, 15.80, n)
    y = rng.uniform(37.90, 38.35, n)
    r = np.where(rng.random(n) < 0.45, 0.0, rng.uniform(0.05, 0.9, n))
    noise = rng.uniform(0, 1e-4, n)
    label = rng.permutation(400) * 7
    in_order = compute_deci_batch(snapshot * 7, x, y, r, position_noise=noise, kernel=kernel)
    relabelled = compute_deci_batch(label[snapshot], x, y, r, position_noise=noise, kernel=kernel)
    np.testing.assert_array_equal(in_order.values, relabelled.values)
    np.testing.assert_array_equal(in_order.entropy, relabelled.entropy)
    np.testing.assert_array_equal(in_order.neighbours, relabelled.neighbours)
    by_label = dict(zip(relabelled.keys.tolist(), relabelled.index.tolist(), strict=True))
    assert [by_label[int(v)] for v in label] == in_order.index.tolist()


@needs_numba
def test_kernels_agree_on_a_month_shaped_batch():
    """Messina-shaped minutes (the benchmark's mix): equal k, values to rounding."""
    from tests.benchmarks.bench_engine import synthetic_minutes

    keys, x, y, r = synthetic_minutes(np.random.default_rng(3), 2_000)
    fast = compute_deci_batch(keys, x, y, r, kernel="numba")
    ref = compute_deci_batch(keys, x, y, r, kernel="numpy")
    np.testing.assert_array_equal(fast.neighbours, ref.neighbours)
    np.testing.assert_allclose(fast.values, ref.values, rtol=1e-10, atol=0)
    np.testing.assert_allclose(fast.index, ref.index, rtol=1e-10, atol=0)


def test_kernel_choice_and_its_errors(monkeypatch):
    previous = engine.kernel_in_use()
    try:
        assert engine.use_kernel("numpy") == "numpy" == engine.kernel_in_use()
        assert engine.use_kernel("auto") == ("numba" if "numba" in engine.available_kernels() else "numpy")
        with pytest.raises(ConfigError, match="numba, numpy"):
            engine.use_kernel("fortran")
        with pytest.raises(ConfigError, match="one of auto"):
            compute_deci([[0.0, 0.0]], 1.0, kernel="fast")
        if "numba" not in engine.available_kernels():
            with pytest.raises(ConfigError, match="pip install numba"):
                engine.use_kernel("numba")
        # engine.kernel from the settings (and their DECI_ENGINE__KERNEL override) is applied by every command.
        from service.commands._common import load

        monkeypatch.setenv("DECI_ENGINE__KERNEL", "numpy")
        engine.use_kernel("auto")
        assert load(argparse.Namespace(config=None)).engine.kernel == "numpy"
        assert engine.kernel_in_use() == "numpy"
    finally:
        engine.use_kernel(previous)


def test_environment_sets_the_kernel_at_import_and_numpy_stands_in_without_numba():
    code = "from service import engine; print(engine.kernel_in_use())"
    env = {**os.environ, "DECI_ENGINE__KERNEL": "numpy"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "numpy"
    # numba made unimportable: auto falls back, and asking for numba says how to get it.
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "from service import engine\n"
        "print(engine.kernel_in_use(), ','.join(engine.available_kernels()))\n"
        "print(engine.compute_deci([[0.0, 0.0], [3.0, 4.0]], 5.0).neighbours.tolist())\n"
        "try:\n    engine.use_kernel('numba')\nexcept Exception as exc:\n    print(type(exc).__name__, exc)\n"
    )
    env["DECI_ENGINE__KERNEL"] = "auto"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "numpy numpy"
    assert lines[1] == "[2, 2]"
    assert lines[2].startswith("ConfigError engine kernel 'numba' was asked for but numba cannot be imported")
    assert "pip install numba" in lines[2]


@pytest.mark.usefixtures("engine_kernel")
def test_warm_up_runs_the_default_kernel_and_says_which():
    assert engine.warm_up() == engine.kernel_in_use()


@needs_numba
@pytest.mark.parametrize("corpus", ["simpleais", "stonesoup_solent"])
def test_kernels_agree_on_real_snapshots(shared_ais, corpus):
    """Real minutes (quantised positions, ships at one spot, in port and under way): the same
    neighbourhoods, the values to 1e-9, with and without position noise."""
    from tests.benchmarks import study_position_noise as study

    folder = shared_ais(corpus)
    snaps = study.california_snapshots(folder) if corpus == "simpleais" else study.solent_snapshots(folder)
    assert len(snaps) > 100
    keys = pd.factorize(snaps["area"].astype(str) + "|" + snaps["minute"].astype(str))[0]
    columns = (keys, snaps["x_deg"].to_numpy(), snaps["y_deg"].to_numpy(), snaps["radius_deg"].to_numpy())
    for sigma in (0.0, float(metres_to_degrees(10.0))):
        fast = compute_deci_batch(*columns, position_noise=sigma, kernel="numba")
        ref = compute_deci_batch(*columns, position_noise=sigma, kernel="numpy")
        np.testing.assert_array_equal(fast.neighbours, ref.neighbours)
        np.testing.assert_array_equal(fast.values == 0, ref.values == 0)
        np.testing.assert_allclose(fast.values, ref.values, rtol=1e-9, atol=0)
        np.testing.assert_allclose(fast.index, ref.index, rtol=1e-9, atol=0)
