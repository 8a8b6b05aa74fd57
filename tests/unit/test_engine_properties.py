"""Property tests: every per-point deci is invariant under translation and rotation of the cloud.

How the tolerances are chosen
-----------------------------
A translated or rotated cloud is not the same set of doubles: each coordinate
is rounded once more, an absolute change of at most ``δ ≈ 4 ε R`` where ``R``
is the largest coordinate magnitude involved and ``ε = 2.2e-16``. Two things
follow, and the tests handle each explicitly instead of hiding it in a loose
tolerance:

* **membership**: a point within ``δ`` of a search circle may enter or leave
  it. Radii are therefore drawn *between* two consecutive distances of the
  point's sorted distances (an index, not a raw float), and an example whose
  gap is below ``1e-9`` is rejected, so ``k`` is exactly invariant;
* **value**: a change ``δ`` of the offsets moves the covariance entries by
  about ``δ sqrt(λmax)`` (``λmax ≥ λmin`` the eigenvalues of ``Σ``). For
  ``k = 2`` the trace then changes by a relative ``~δ / sqrt(trace)``; for
  ``k ≥ 3`` the determinant ``λmax λmin`` changes by a relative
  ``~δ sqrt(λmax) / λmin``, which grows without bound as the neighbourhood
  gets thin (nearly collinear). The per-point tolerance is that first-order
  bound times a safety factor of 64; neighbourhoods with
  ``λmax / λmin > 1e8`` (collinear to 8 digits, whose value double precision
  cannot pin down) are only required to stay finite. Exactly collinear clouds
  get their own property: ``h = 0`` before and after.

Coordinates are multiples of 1e-3 in [-100, 100] (so no two points are closer
than 1e-3 unless equal), translations up to 1e4 and any rotation angle.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from service.engine import compute_deci

EPS = np.finfo(np.float64).eps
SAFETY = 64.0
COND_LIMIT = 1e8

coordinate = st.integers(-100_000, 100_000).map(lambda v: v / 1000.0)


@st.composite
def clouds(draw, max_n: int = 24):
    """Points on a 1e-3 grid and per-point radii strictly between two neighbour distances."""
    n = draw(st.integers(1, max_n))
    pts = np.array(draw(st.lists(st.tuples(coordinate, coordinate), min_size=n, max_size=n)), dtype=float)
    choice = draw(st.lists(st.integers(-1, n), min_size=n, max_size=n))
    radii = np.empty(n)
    for i in range(n):
        d = np.unique(np.linalg.norm(pts - pts[i], axis=1))  # sorted distinct distances, d[0] = 0
        c = choice[i]
        if c < 0:
            radii[i] = 0.0
        elif c >= d.shape[0] - 1:
            radii[i] = math.inf
        else:
            gap = d[c + 1] - d[c]
            assume(gap > 1e-9)
            radii[i] = d[c] + 0.5 * gap
    return pts, radii


def _conditioning(pts: np.ndarray, radii: np.ndarray):
    """Per point: the first-order relative sensitivity of h's argument to a coordinate change
    of 1 (``1/sqrt(trace)`` for k = 2, ``sqrt(λmax)/λmin`` for k >= 3; 0 where h = 0 by rule),
    and ``λmax/λmin`` (inf where λmin <= 0; 1 for k < 3)."""
    n = pts.shape[0]
    sensitivity = np.zeros(n)
    cond = np.ones(n)
    for i in range(n):
        nb = pts[np.linalg.norm(pts - pts[i], axis=1) <= radii[i]]
        if nb.shape[0] < 2 or radii[i] <= 0:
            continue
        cov = np.cov(nb[:, 0], nb[:, 1])
        lam_min, lam_max = np.linalg.eigvalsh(cov)
        if nb.shape[0] == 2:
            trace = cov[0, 0] + cov[1, 1]
            sensitivity[i] = 1 / math.sqrt(trace) if trace > 0 else 0.0
        elif lam_min > 0:
            sensitivity[i] = math.sqrt(lam_max) / lam_min
            cond[i] = lam_max / lam_min
        else:
            cond[i] = math.inf
    return sensitivity, cond


def _assert_same_deci(before, after, pts, radii, magnitude):
    np.testing.assert_array_equal(after.neighbours, before.neighbours)
    sensitivity, cond = _conditioning(pts, radii)
    delta = 4 * EPS * magnitude
    for i in range(pts.shape[0]):
        a, b = before.values[i], after.values[i]
        assert math.isfinite(b)
        if cond[i] > COND_LIMIT:
            continue  # collinear to 8 digits: only finiteness is asserted (see module docstring)
        if before.neighbours[i] < 2 or radii[i] <= 0 or sensitivity[i] == 0:
            assert a == b == 0.0
            continue
        rtol = SAFETY * delta * sensitivity[i]
        assert abs(b - a) <= rtol * abs(a), (i, a, b, rtol)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(clouds(), st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)))
def test_translation_leaves_every_deci_unchanged(cloud, shift):
    pts, radii = cloud
    moved = pts + np.asarray(shift)
    before = compute_deci(pts, radii)
    after = compute_deci(moved, radii)
    magnitude = max(float(np.abs(pts).max()), float(np.abs(moved).max()), 1.0)
    _assert_same_deci(before, after, pts, radii, magnitude)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(clouds(), st.floats(-math.pi, math.pi))
def test_rotation_leaves_every_deci_unchanged(cloud, angle):
    pts, radii = cloud
    c, s = math.cos(angle), math.sin(angle)
    turned = pts @ np.array([[c, s], [-s, c]])
    before = compute_deci(pts, radii)
    after = compute_deci(turned, radii)
    magnitude = max(float(np.abs(pts).max()), float(np.abs(turned).max()), 1.0)
    _assert_same_deci(before, after, pts, radii, magnitude)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(
    st.lists(st.integers(-1000, 1000), min_size=3, max_size=20, unique=True),
    st.floats(-math.pi, math.pi),
    st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
)
def test_collinear_clouds_stay_at_zero_after_rotation_and_translation(steps, angle, shift):
    # Points on a line through the origin, then turned and moved: exactly collinear before,
    # collinear up to rounding after. Both must give h = 0 for every point (docs/method.md §1).
    t = np.asarray(steps, dtype=float) / 7.0
    line = np.column_stack((t, 0.5 * t))
    c, s = math.cos(angle), math.sin(angle)
    moved = line @ np.array([[c, s], [-s, c]]) + np.asarray(shift)
    for pts in (line, moved):
        res = compute_deci(pts, math.inf)
        assert res.entropy.tolist() == [0.0] * len(steps)
        assert res.index == 0.0


@settings(max_examples=100, deadline=None, derandomize=True)
@given(clouds(max_n=12), st.integers(0, 2**32 - 1))
def test_point_order_does_not_matter(cloud, seed):
    pts, radii = cloud
    perm = np.random.default_rng(seed).permutation(pts.shape[0])
    before = compute_deci(pts, radii)
    after = compute_deci(pts[perm], radii[perm])
    np.testing.assert_array_equal(after.neighbours, before.neighbours[perm])
    # Same doubles, other summation order: the moments move by a few k·ε (relative), the
    # determinant by that times (1 + cxx cyy / det).
    _, cond = _conditioning(pts, radii)
    for j, i in enumerate(perm):
        k = before.neighbours[i]
        if cond[i] <= COND_LIMIT:
            rtol = SAFETY * k * k * EPS * (1 + cond[i])
            assert abs(after.values[j] - before.values[i]) <= rtol * abs(before.values[i])
        else:
            assert math.isfinite(after.values[j])
