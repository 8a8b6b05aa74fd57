"""ingest.radius.search_radii: Eq. 25-26 with the floors and unknowns of docs/method.md §4."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ingest.errors import InputError
from ingest.radius import largest_eigenvalue, radius_terms, search_radii

R_EARTH = 6_371_000.0


def deg(metres: float) -> float:
    """docs/method.md §3, written out here independently of ingest.units."""
    return metres / R_EARTH * 180.0 / math.pi


KN_DEG_S = deg(1852.0 / 3600.0)  # one knot in degrees per second

# The worked example: three ships at (15.60, 38.00), (15.61, 38.00), (15.60, 38.02),
# all at 10 kn, reporting every 10 s, 100 m long.
X = [15.60, 15.61, 15.60]
Y = [38.00, 38.00, 38.02]


def test_worked_example_checked_by_hand():
    # Offsets from ship 0: (0, 0), (0.01, 0), (0, 0.02); mean (1/300, 1/150).
    # Sample covariance (divisor 2): cxx = 1/30000, cyy = 1/7500, cxy = -1/30000.
    # λmax = half trace + sqrt(half difference² + cxy²)
    #      = 1/12000 + sqrt((1/20000)² + (1/30000)²) = (5 + sqrt(13)) / 60000 = 1.434259e-4 deg²,
    # sqrt(λmax) = 0.0119761 deg.
    lam = (5 + math.sqrt(13)) / 60000
    assert lam == pytest.approx(1.434259e-4, rel=1e-6)
    assert largest_eigenvalue(np.array(X), np.array(Y)) == pytest.approx(lam, rel=1e-9)
    # d_min: ships 0 and 1 are 0.01 apart, ship 2 is 0.02 from ship 0.
    # v = 10 kn = 5.14444 m/s = 4.62651e-5 deg/s; L = 100 m = 8.99322e-4 deg; t = 10 s.
    # Ships 0, 1: c_m = 1000 sqrt(4.62651e-5 * 10 * 8.99322e-4 / 0.01) = 1000 sqrt(4.16072e-5) = 6.45036
    #             r = 6.45036 * 0.0119761 = 0.0772499 deg
    # Ship 2:     c_m = 1000 sqrt(4.16072e-5 / 2) = 4.56110, r = 0.0546239 deg
    terms = radius_terms(X, Y, [10.0] * 3, [10.0] * 3, [100.0] * 3)
    np.testing.assert_allclose(terms.d_min_deg, [0.01, 0.01, 0.02], rtol=1e-9)
    np.testing.assert_allclose(terms.c_m, [6.45036, 6.45036, 4.56110], rtol=2e-6)
    r = search_radii(X, Y, [10.0] * 3, [10.0] * 3, [100.0] * 3)
    np.testing.assert_allclose(r, [0.0772499, 0.0772499, 0.0546239], rtol=2e-6)
    # The same from the formula in full double precision.
    v, length = 10 * KN_DEG_S, deg(100.0)
    want = [1000 * math.sqrt(v * 10 * length / d) * math.sqrt(lam) for d in (0.01, 0.01, 0.02)]
    np.testing.assert_allclose(r, want, rtol=1e-9)


def test_coefficient_scales_the_radius_linearly():
    base = search_radii(X, Y, [10.0] * 3, [10.0] * 3, [100.0] * 3)
    np.testing.assert_allclose(search_radii(X, Y, [10.0] * 3, [10.0] * 3, [100.0] * 3, coeff=250.0),
                               base / 4, rtol=1e-14)


def test_zero_speed_gives_zero_radius_but_the_ship_still_counts():
    r = search_radii(X, Y, [0.0, 10.0, 10.0], [10.0] * 3, [100.0] * 3)
    assert r[0] == 0.0
    # Ship 1's nearest other ship is still ship 0 (0.01 away), and λmax still has all three.
    lam = (5 + math.sqrt(13)) / 60000
    want = 1000 * math.sqrt(10 * KN_DEG_S * 10 * deg(100.0) / 0.01) * math.sqrt(lam)
    assert r[1] == pytest.approx(want, rel=1e-9)


@pytest.mark.parametrize("unknown", [math.nan, 0.0])
def test_unknown_length_gives_zero_radius(unknown):
    r = search_radii(X, Y, [10.0] * 3, [10.0] * 3, [100.0, unknown, 100.0])
    assert r[1] == 0.0
    assert r[0] > 0 and r[2] > 0


@pytest.mark.parametrize("unknown", [math.nan, 0.0])
def test_unknown_interval_gives_zero_radius(unknown):
    r = search_radii(X, Y, [10.0] * 3, [10.0, 10.0, unknown], [100.0] * 3)
    assert r[2] == 0.0
    assert r[0] > 0 and r[1] > 0


def test_unknown_speed_gives_zero_radius():
    r = search_radii(X, Y, [math.nan, 10.0, 10.0], [10.0] * 3, [100.0] * 3)
    assert r[0] == 0.0 and r[1] > 0


def test_one_ship_and_no_ship():
    assert search_radii([15.6], [38.0], [12.0], [10.0], [200.0]).tolist() == [0.0]
    terms = radius_terms([15.6], [38.0], [12.0], [10.0], [200.0])
    assert terms.lambda_max == 0.0
    assert search_radii([], [], [], [], []).shape == (0,)


def test_two_ships_at_one_spot_use_the_floor():
    # Ships 0 and 1 share a position: d_min = 0 is floored at deg(1 m), so r is finite.
    x = [15.60, 15.60, 15.61]
    y = [38.00, 38.00, 38.00]
    terms = radius_terms(x, y, [10.0] * 3, [10.0] * 3, [100.0] * 3)
    np.testing.assert_allclose(terms.d_min_deg, [deg(1.0), deg(1.0), 0.01], rtol=1e-9)
    assert np.all(np.isfinite(terms.radius_deg))
    # λmax of (0,0), (0,0), (0.01,0): var x = (2 (0.01/3)² + (0.02/3)²) / 2 = 1/30000, var y = 0.
    lam = 1 / 30000
    assert terms.lambda_max == pytest.approx(lam, rel=1e-9)
    want0 = 1000 * math.sqrt(10 * KN_DEG_S * 10 * deg(100.0) / deg(1.0)) * math.sqrt(lam)
    assert terms.radius_deg[0] == pytest.approx(want0, rel=1e-9)
    # A larger floor gives a smaller radius: r scales as 1/sqrt(d_min).
    wider = radius_terms(x, y, [10.0] * 3, [10.0] * 3, [100.0] * 3, min_distance_m=4.0)
    assert wider.radius_deg[0] == pytest.approx(terms.radius_deg[0] / 2, rel=1e-9)


def test_large_snapshot_uses_the_same_formula():
    rng = np.random.default_rng(3)
    n = 300  # above the dense d_min limit: nearest neighbours from a k-d tree
    x = rng.uniform(15.45, 15.80, n)
    y = rng.uniform(37.90, 38.35, n)
    sog = rng.uniform(0, 20, n)
    t = rng.choice([2.0, 6.0, 10.0, 180.0], n)
    length = rng.uniform(10, 300, n)
    r = search_radii(x, y, sog, t, length)
    cov = np.cov(x, y)
    lam = float(np.linalg.eigvalsh(cov)[-1])
    d2 = (x[:, None] - x[None, :]) ** 2 + (y[:, None] - y[None, :]) ** 2
    np.fill_diagonal(d2, np.inf)
    d_min = np.maximum(np.sqrt(d2.min(axis=1)), deg(1.0))
    want = 1000 * np.sqrt(sog * KN_DEG_S * t * (length / R_EARTH * 180 / math.pi) / d_min) * math.sqrt(lam)
    np.testing.assert_allclose(r, want, rtol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "parameter"),
    [
        ({"x_deg": [15.6, math.nan]}, "x_deg"),
        ({"y_deg": [38.0, math.inf]}, "y_deg"),
        ({"y_deg": [38.0]}, "y_deg"),
        ({"sog_knots": [1.0, 2.0, 3.0]}, "sog_knots"),
        ({"interval_s": [[10.0, 10.0]]}, "interval_s"),
        ({"length_m": [1.0]}, "length_m"),
        ({"x_deg": [[15.6, 38.0], [15.7, 38.1]]}, "x_deg"),
        ({"coeff": -1.0}, "coeff"),
        ({"min_distance_m": 0.0}, "min_distance_m"),
    ],
)
def test_bad_input_names_the_parameter(kwargs, parameter):
    args = {"x_deg": [15.6, 15.7], "y_deg": [38.0, 38.1], "sog_knots": [10.0, 10.0],
            "interval_s": [10.0, 10.0], "length_m": [100.0, 100.0]}
    args.update(kwargs)
    with pytest.raises(ValueError, match=parameter) as info:
        search_radii(**args)
    assert isinstance(info.value, InputError)
