"""service.engine against docs/method.md §1-2: hand-computed cases, precision, bad input, references.

Every expected number here is computed in the test itself: by hand with
``fractions.Fraction`` (exact covariances), with ``mpmath`` at 50 digits (the
formula in exact arithmetic), or with a plain loop over points using
``numpy.cov`` (centred, divisor ``k - 1``) written below.
"""

from __future__ import annotations

import math
from fractions import Fraction

import mpmath
import numpy as np
import pytest

from ingest.errors import InputError
from ingest.units import metres_to_degrees
from service import engine
from service.engine import ENTROPY_CONSTANT, compute_deci, compute_deci_batch, ln_deci

C = (2 * math.pi * math.e) ** 2

# Every test here runs with each engine kernel (numpy, the reference, and numba when installed).
pytestmark = pytest.mark.usefixtures("engine_kernel")


def exact_cov(points: list[tuple[float, float]]) -> tuple[Fraction, Fraction, Fraction]:
    """Sample covariance (divisor k - 1) of the points, exactly."""
    pts = [(Fraction(x), Fraction(y)) for x, y in points]
    k = len(pts)
    mx = sum(p[0] for p in pts) / k
    my = sum(p[1] for p in pts) / k
    cxx = sum((p[0] - mx) ** 2 for p in pts) / (k - 1)
    cyy = sum((p[1] - my) ** 2 for p in pts) / (k - 1)
    cxy = sum((p[0] - mx) * (p[1] - my) for p in pts) / (k - 1)
    return cxx, cyy, cxy


def h_of(points: list[tuple[float, float]]) -> float:
    """h of one neighbourhood by docs/method.md §1, from the exact covariance."""
    if len(points) < 2:
        return 0.0
    cxx, cyy, cxy = exact_cov(points)
    arg = (cxx + cyy) ** 2 if len(points) == 2 else max(cxx * cyy - cxy * cxy, Fraction(0))
    return 0.5 * math.log1p(C * float(arg))


def reference_deci(points: np.ndarray, radii: np.ndarray):
    """Plain loop per point: neighbourhood by norm, numpy.cov, trace²/det, log1p."""
    n = points.shape[0]
    h = np.zeros(n)
    k = np.zeros(n, dtype=np.int64)
    for i in range(n):
        dist = np.linalg.norm(points - points[i], axis=1)
        nb = points[dist <= radii[i]]
        k[i] = nb.shape[0]
        if radii[i] <= 0 or k[i] < 2:
            continue
        cov = np.cov(nb[:, 0], nb[:, 1])  # centred, divisor k - 1
        if k[i] == 2:
            arg = (cov[0, 0] + cov[1, 1]) ** 2
        else:
            arg = max(float(np.linalg.det(cov)), 0.0)
        h[i] = 0.5 * math.log1p(C * arg)
    deci = np.array([1.0 / v if v > 0 else 0.0 for v in h])
    return deci, h, k


# --------------------------------------------------------------------------- hand-computed


def test_entropy_constant_is_two_pi_e_squared():
    assert ENTROPY_CONSTANT == pytest.approx(float(mpmath.mpf(2) * mpmath.pi * mpmath.e) ** 2, rel=1e-15)


def test_k1_isolated_points_have_zero_entropy_and_zero_deci():
    res = compute_deci([[0.0, 0.0], [100.0, 0.0]], 10.0)
    assert res.neighbours.tolist() == [1, 1]
    assert res.entropy.tolist() == [0.0, 0.0]
    assert res.values.tolist() == [0.0, 0.0]
    assert res.index == 0.0
    assert res.ln_index == 0.0


def test_k2_uses_the_squared_trace_and_the_inclusive_boundary():
    # (0,0) and (3,4) are exactly 5 apart: a radius of 5 includes the other point.
    pts = [(0.0, 0.0), (3.0, 4.0)]
    res = compute_deci(pts, 5.0)
    # var x = (1.5² + 1.5²)/1 = 4.5, var y = (2² + 2²)/1 = 8, trace 12.5.
    h = 0.5 * math.log1p(C * 12.5**2)
    assert h == pytest.approx(h_of(pts), rel=1e-15)
    assert res.neighbours.tolist() == [2, 2]
    np.testing.assert_allclose(res.entropy, [h, h], rtol=1e-14)
    np.testing.assert_allclose(res.values, [1 / h, 1 / h], rtol=1e-14)
    assert res.index == pytest.approx(1 / h, rel=1e-14)
    # Just below the distance, each point is alone.
    assert compute_deci(pts, math.nextafter(5.0, 0.0)).neighbours.tolist() == [1, 1]


def test_k3_uses_the_determinant():
    pts = [(0.0, 0.0), (2.0, 0.0), (0.0, 2.0)]
    # mean (2/3, 2/3); cxx = cyy = 4/3, cxy = -2/3 (divisor 2); det = 16/9 - 4/9 = 4/3.
    cxx, cyy, cxy = exact_cov(pts)
    assert (cxx, cyy, cxy) == (Fraction(4, 3), Fraction(4, 3), Fraction(-2, 3))
    h = 0.5 * math.log1p(C * 4 / 3)
    res = compute_deci(pts, 3.0)  # 3 > 2·sqrt(2): every point reaches the other two
    assert res.neighbours.tolist() == [3, 3, 3]
    np.testing.assert_allclose(res.entropy, [h] * 3, rtol=1e-14)
    assert res.index == pytest.approx(1 / h, rel=1e-14)


def test_mixed_neighbourhood_sizes_in_one_cloud():
    pts = [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (5.0, 5.0), (5.0, 6.5), (50.0, 50.0)]
    radii = [1.5, 1.0, 1.0, 2.0, 2.0, 7.0]
    res = compute_deci(pts, radii)
    # By hand: point 0 sees 0,1,2; 1 sees 0,1 (|(0,1)-(1,0)| = 1.41 > 1); 2 sees 0,2;
    # 3 sees 3,4; 4 sees 3,4; 5 sees only itself.
    groups = [[0, 1, 2], [0, 1], [0, 2], [3, 4], [3, 4], [5]]
    assert res.neighbours.tolist() == [len(g) for g in groups]
    want_h = [h_of([pts[j] for j in g]) for g in groups]
    np.testing.assert_allclose(res.entropy, want_h, rtol=1e-14)
    want = [1 / v if v > 0 else 0.0 for v in want_h]
    assert res.index == pytest.approx(sum(want) / 6, rel=1e-14)


@pytest.mark.parametrize(
    "pts",
    [
        [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0)],  # on the x axis
        [(0.0, 0.0), (1.0, 0.5), (2.0, 1.0), (-3.0, -1.5)],  # on y = x/2
        [(15.5, 38.0), (15.5, 38.1), (15.5, 38.25)],  # on a meridian, degree-valued
    ],
)
def test_collinear_neighbourhoods_of_three_or_more_give_h_zero(pts):
    res = compute_deci(pts, math.inf)
    assert all(k >= 3 for k in res.neighbours)
    assert res.entropy.tolist() == [0.0] * len(pts)
    assert res.index == 0.0
    assert res.ln_index == 0.0


def test_radius_zero_gives_h_zero_even_with_duplicates():
    pts = [(1.0, 1.0), (1.0, 1.0), (2.0, 2.0)]
    res = compute_deci(pts, 0.0)
    assert res.entropy.tolist() == [0.0, 0.0, 0.0]
    assert res.index == 0.0
    # The neighbourhood is still the inclusive ball of radius 0: the two duplicates see each other.
    assert res.neighbours.tolist() == [2, 2, 1]


def test_radius_inf_is_one_over_h_of_the_whole_cloud():
    rng = np.random.default_rng(7)
    pts = rng.uniform(0, 500, size=(40, 2))
    res = compute_deci(pts, math.inf)
    h = h_of([tuple(p) for p in pts.tolist()])
    assert res.neighbours.tolist() == [40] * 40
    np.testing.assert_allclose(res.entropy, h, rtol=1e-12)
    assert res.index == pytest.approx(1 / h, rel=1e-12)
    # A per-point radius array of inf is the same thing.
    assert compute_deci(pts, np.full(40, np.inf)).index == res.index


def test_duplicate_points():
    # Two ships at one spot: k = 2 with zero spread, so h = 0 (never an infinite deci).
    res = compute_deci([(15.6, 38.0), (15.6, 38.0)], 1.0)
    assert res.neighbours.tolist() == [2, 2]
    assert res.entropy.tolist() == [0.0, 0.0]
    assert res.index == 0.0
    # Two at one spot and a third elsewhere: exactly collinear (rank 1), so h = 0 exactly,
    # whatever rounding the determinant suffers. Generic degree coordinates:
    rng = np.random.default_rng(11)
    for _ in range(200):
        a, b = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(2, 2))
        res = compute_deci([a, a, b], math.inf)
        assert res.entropy.tolist() == [0.0, 0.0, 0.0]
        assert res.index == 0.0
    # A duplicate inside a proper triangle counts twice in the covariance.
    pts = [(0.0, 0.0), (0.0, 0.0), (2.0, 0.0), (0.0, 2.0)]
    res = compute_deci(pts, math.inf)
    assert res.neighbours.tolist() == [4] * 4
    np.testing.assert_allclose(res.entropy, h_of(pts), rtol=1e-14)


def test_empty_cloud_has_no_index():
    res = compute_deci(np.empty((0, 2)), 1.0)
    assert res.index is None
    assert res.ln_index is None
    assert res.n == 0
    assert res.values.shape == res.entropy.shape == res.neighbours.shape == (0,)
    assert compute_deci(np.empty((0, 2)), np.empty(0)).index is None


def test_single_point_has_index_zero():
    res = compute_deci([(15.6, 38.0)], math.inf)
    assert res.index == 0.0
    assert res.neighbours.tolist() == [1]
    assert res.ln_index == 0.0


def test_ln_deci():
    assert ln_deci(0.0) == 0.0
    assert ln_deci(1.0) == 0.0
    assert ln_deci(0.5) == pytest.approx(-math.log(2), rel=1e-15)  # below 1: negative, kept
    assert ln_deci(math.e**2) == pytest.approx(2.0, rel=1e-15)
    np.testing.assert_array_equal(engine.ln_deci_array([0.0, 1.0, math.e]), [0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- precision


def _two_ships_5m_apart():
    """Ship A at 15.6 E, 38 N; ship B 3 m east and 4 m north of it, in degree units."""
    ax, ay = 15.6, 38.0
    bx, by = ax + metres_to_degrees(3.0), ay + metres_to_degrees(4.0)
    return [(ax, ay), (bx, by)]


def _exact_deci_k2(pts) -> mpmath.mpf:
    """deci of a two-point neighbourhood in exact arithmetic (50 digits) on the given doubles."""
    with mpmath.workdps(50):
        (ax, ay), (bx, by) = [(mpmath.mpf(x), mpmath.mpf(y)) for x, y in pts]
        dx, dy = bx - ax, by - ay
        trace = (dx * dx + dy * dy) / 2  # var x + var y with divisor k - 1 = 1
        c = (2 * mpmath.pi * mpmath.e) ** 2
        h = mpmath.log1p(c * trace**2) / 2
        return 1 / h


def test_degree_scale_two_ships_5m_apart_match_exact_arithmetic():
    pts = _two_ships_5m_apart()
    distance = math.dist(*pts)
    assert distance == pytest.approx(metres_to_degrees(5.0), rel=1e-9)
    exact = _exact_deci_k2(pts)
    res = compute_deci(pts, metres_to_degrees(10.0))
    assert res.neighbours.tolist() == [2, 2]
    for v in res.values:
        assert abs(mpmath.mpf(float(v)) / exact - 1) < 1e-13
    assert abs(mpmath.mpf(res.index) / exact - 1) < 1e-13


def test_degree_scale_naive_implementations_fail_the_same_check():
    """The check above has teeth: log(1 + x) and raw (uncentred) sums both miss by far more."""
    pts = np.array(_two_ships_5m_apart())
    exact = _exact_deci_k2(pts.tolist())
    k = 2

    # 1. Correct covariance, but log(1 + x) instead of log1p(x).
    cov = np.cov(pts[:, 0], pts[:, 1])
    arg = (cov[0, 0] + cov[1, 1]) ** 2
    assert C * arg < 1e-14  # the size that breaks log(1 + x)
    naive_log = 1.0 / (0.5 * math.log(1.0 + C * arg))
    assert abs(mpmath.mpf(naive_log) / exact - 1) > 1e-3

    # 2. log1p, but the covariance from raw sums of squares of degree coordinates.
    sx, sy = pts.sum(axis=0)
    sxx, syy = (pts**2).sum(axis=0)
    cxx = (sxx - sx * sx / k) / (k - 1)
    cyy = (syy - sy * sy / k) / (k - 1)
    arg_raw = (cxx + cyy) ** 2
    naive_sums = 1.0 / (0.5 * math.log1p(C * arg_raw)) if arg_raw > 0 else math.inf
    assert not abs(mpmath.mpf(naive_sums) / exact - 1) < 1e-6


def test_degree_scale_three_ships_match_exact_arithmetic():
    # Three ships within 50 m near 38 N: det of order 1e-15 deg⁴; exact det from Fractions.
    base = np.array([15.6, 38.0])
    offsets_m = np.array([[0.0, 0.0], [30.0, 5.0], [12.0, 41.0]])
    pts = [tuple(p) for p in (base + metres_to_degrees(offsets_m)).tolist()]
    cxx, cyy, cxy = exact_cov(pts)
    with mpmath.workdps(50):
        det = mpmath.mpf(cxx.numerator) / cxx.denominator * (mpmath.mpf(cyy.numerator) / cyy.denominator)
        det -= (mpmath.mpf(cxy.numerator) / cxy.denominator) ** 2
        h = mpmath.log1p((2 * mpmath.pi * mpmath.e) ** 2 * det) / 2
        exact = 1 / h
    res = compute_deci(pts, math.inf)
    assert abs(mpmath.mpf(res.index) / exact - 1) < 1e-9


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("points", "radii", "parameter"),
    [
        ([[0.0, 0.0], [np.nan, 1.0]], 1.0, "points"),
        ([[0.0, 0.0], [np.inf, 1.0]], 1.0, "points"),
        ([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], 1.0, "points"),  # 3-D
        ([0.0, 1.0], 1.0, "points"),  # 1-D
        ([[0.0, 0.0], [1.0, 1.0]], -1.0, "radii"),
        ([[0.0, 0.0], [1.0, 1.0]], [1.0, np.nan], "radii"),
        ([[0.0, 0.0], [1.0, 1.0]], [1.0, 2.0, 3.0], "radii"),  # mismatched
        ([[0.0, 0.0], [1.0, 1.0]], [-np.inf, 1.0], "radii"),
    ],
)
def test_bad_input_raises_value_error_naming_the_parameter(points, radii, parameter):
    with pytest.raises(ValueError, match=parameter) as info:
        compute_deci(points, radii)
    assert isinstance(info.value, InputError)
    assert info.value.details["parameter"] == parameter


@pytest.mark.parametrize(
    ("keys", "x", "y", "radius", "parameter"),
    [
        ([1, 1], [0.0, np.nan], [0.0, 0.0], [1.0, 1.0], "x/y"),
        ([1, 1], [0.0, 1.0], [0.0], [1.0, 1.0], "x/y"),
        ([1, 1], [0.0, 1.0], [0.0, 1.0], [1.0, -2.0], "radius"),
        ([1, 1], [0.0, 1.0], [0.0, 1.0], [np.nan, 1.0], "radius"),
        ([1, 1], [0.0, 1.0], [0.0, 1.0], [1.0], "radius"),
        ([[1, 1]], [0.0, 1.0], [0.0, 1.0], [1.0, 1.0], "keys"),
        ([1.0, np.nan], [0.0, 1.0], [0.0, 1.0], [1.0, 1.0], "keys"),
    ],
)
def test_batch_bad_input_raises_value_error_naming_the_parameter(keys, x, y, radius, parameter):
    with pytest.raises(ValueError, match=parameter.split("/")[0]):
        compute_deci_batch(keys, x, y, radius)


# --------------------------------------------------------------------------- reference loop


def _random_cloud(rng, n, scale, offset=(0.0, 0.0)):
    pts = rng.uniform(0, scale, size=(n, 2)) + np.asarray(offset)
    radii = rng.uniform(0, 0.6 * scale, size=n)
    radii[rng.random(n) < 0.1] = 0.0
    radii[rng.random(n) < 0.1] = np.inf
    return pts, radii


def _assert_matches_reference(pts, radii, got_values, got_entropy, got_k):
    want_v, want_h, want_k = reference_deci(pts, radii)
    np.testing.assert_array_equal(got_k, want_k)
    np.testing.assert_array_equal(got_values == 0, want_v == 0)
    np.testing.assert_allclose(got_entropy, want_h, rtol=1e-9, atol=0)
    np.testing.assert_allclose(got_values, want_v, rtol=1e-9, atol=0)


@pytest.mark.parametrize("seed", range(6))
def test_small_clouds_agree_with_a_loop_per_point(seed):
    rng = np.random.default_rng(seed)
    for n in (2, 3, 5, 17, 40, 120):
        for scale, offset in ((500.0, (0.0, 0.0)), (0.35, (15.45, 37.90))):
            pts, radii = _random_cloud(rng, n, scale, offset)
            res = compute_deci(pts, radii)
            _assert_matches_reference(pts, radii, res.values, res.entropy, res.neighbours)
            assert res.index == pytest.approx(np.mean(reference_deci(pts, radii)[0]), rel=1e-9)


def _large_cloud(rng, n, small_radii):
    pts = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(n, 2))
    if small_radii:  # neighbourhoods of a few points: the cKDTree path
        radii = rng.uniform(0, 0.02, size=n)
    else:  # neighbourhoods of a good part of the cloud: the dense path
        radii = rng.uniform(0.1, 0.6, size=n)
        radii[rng.random(n) < 0.1] = np.inf
    radii[rng.random(n) < 0.1] = 0.0
    return pts, radii


@pytest.mark.parametrize("small_radii", [True, False], ids=["kdtree", "dense"])
def test_large_clouds_agree_with_a_loop_per_point(small_radii):
    rng = np.random.default_rng(42 if small_radii else 43)
    n = 700
    assert n > engine.SMALL_SNAPSHOT_MAX
    pts, radii = _large_cloud(rng, n, small_radii)
    # The engine picks the path from the number of pairs within the largest finite radius.
    tree = engine.cKDTree(pts)
    finite = np.isfinite(radii)
    pairs = tree.count_neighbors(tree, float(radii[finite].max()))
    assert (pairs < 0.1 * n * n) == small_radii
    res = compute_deci(pts, radii)
    _assert_matches_reference(pts, radii, res.values, res.entropy, res.neighbours)


def test_large_cloud_kernels_agree_with_each_other_and_the_reference():
    """Both large-snapshot kernels, called directly on the same finite-radius rows."""
    rng = np.random.default_rng(5)
    n = 400
    pts, radii = _large_cloud(rng, n, small_radii=True)
    x, y = pts[:, 0].copy(), pts[:, 1].copy()
    rows = np.arange(n)
    dense = engine._moments_rows(x, y, radii * radii, rows)
    sparse = engine._moments_sparse(x, y, radii, rows, engine.cKDTree(pts))
    np.testing.assert_array_equal(dense[0], sparse[0])
    for a, b in zip(dense[1:], sparse[1:], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)
    for moments in (dense, sparse):
        h = engine.entropy_from_moments(*moments, radii)
        _assert_matches_reference(pts, radii, engine.deci_from_entropy(h), h, moments[0])


# --------------------------------------------------------------------------- batch


def test_batch_equals_single_bit_for_bit():
    rng = np.random.default_rng(2024)
    sizes = [1, 2, 3, 30, 30, 30, 31, 256, 257, 300, 300] + list(rng.integers(15, 45, size=200))
    clouds = []
    for i, n in enumerate(sizes):
        small = i % 2 == 0
        if n > 256:
            pts, radii = _large_cloud(rng, n, small_radii=small)
        else:
            pts, radii = _random_cloud(rng, n, 0.35, (15.45, 37.90))
        clouds.append((pts, radii))
    keys = np.concatenate([np.full(len(c[0]), 1000 + 3 * i) for i, c in enumerate(clouds)])
    x = np.concatenate([c[0][:, 0] for c in clouds])
    y = np.concatenate([c[0][:, 1] for c in clouds])
    r = np.concatenate([c[1] for c in clouds])
    perm = rng.permutation(keys.shape[0])  # rows of different snapshots interleaved
    keys, x, y, r = keys[perm], x[perm], y[perm], r[perm]
    res = compute_deci_batch(keys, x, y, r)
    assert res.keys.tolist() == [1000 + 3 * i for i in range(len(clouds))]
    assert res.n.tolist() == [int(s) for s in sizes]
    for i, key in enumerate(res.keys):
        rows = np.flatnonzero(keys == key)  # the snapshot's rows, in input order
        one = compute_deci(np.column_stack((x[rows], y[rows])), r[rows])
        assert res.index[i] == one.index  # exact equality, not approx
        np.testing.assert_array_equal(res.values[rows], one.values)
        np.testing.assert_array_equal(res.entropy[rows], one.entropy)
        np.testing.assert_array_equal(res.neighbours[rows], one.neighbours)


def test_batch_of_nothing_and_string_keys():
    empty = compute_deci_batch([], [], [], [])
    assert empty.keys.shape == empty.index.shape == empty.values.shape == (0,)
    res = compute_deci_batch(["b", "a", "b"], [0.0, 0.0, 3.0], [0.0, 0.0, 4.0], [5.0, 5.0, 5.0])
    assert res.keys.tolist() == ["a", "b"]
    assert res.n.tolist() == [1, 2]
    h = 0.5 * math.log1p(C * 12.5**2)
    assert res.index[1] == pytest.approx(1 / h, rel=1e-14)
    assert res.index[0] == 0.0
    np.testing.assert_allclose(res.ln_index, [0.0, math.log(1 / h)], rtol=1e-14)
