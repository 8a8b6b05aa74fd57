"""ingest.units: metres and knots to degrees on a sphere of radius 6 371 000 m (docs/method.md §3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ingest import units


def test_earth_radius_is_the_method_default():
    assert units.EARTH_RADIUS_M == 6_371_000.0


def test_one_degree_of_arc_in_metres():
    # 2 π R / 360 = 111 194.9266... m per degree on the 6 371 km sphere.
    metres_per_degree = 2 * math.pi * 6_371_000 / 360
    assert metres_per_degree == pytest.approx(111_194.9266, abs=1e-4)
    assert units.metres_to_degrees(metres_per_degree) == pytest.approx(1.0, rel=1e-15)
    assert units.degrees_to_metres(1.0) == pytest.approx(metres_per_degree, rel=1e-15)


def test_metres_to_degrees_examples():
    # 1 m = 180 / (π · 6 371 000) = 8.99321606e-6 degrees.
    assert units.metres_to_degrees(1.0) == pytest.approx(8.99321606e-6, rel=1e-8)
    assert units.metres_to_degrees(0.0) == 0.0
    out = units.metres_to_degrees(np.array([0.0, 1852.0, np.nan]))
    assert isinstance(out, np.ndarray)
    arc_minute_m = 2 * math.pi * 6_371_000 / 21_600  # 1853.2488 m: one nautical mile is nearly one
    assert arc_minute_m == pytest.approx(1853.2488, abs=1e-4)
    assert out[1] == pytest.approx(1852 / arc_minute_m / 60, rel=1e-14)
    assert math.isnan(out[2])  # unknown stays unknown


def test_knots():
    assert units.knots_to_metres_per_s(1.0) == pytest.approx(0.514444, rel=1e-6)
    # 10 kn = 5.14444 m/s = 4.62651e-5 deg/s
    assert units.knots_to_degrees_per_s(10.0) == pytest.approx(4.62651e-5, rel=1e-6)
    speeds = units.knots_to_degrees_per_s([0.0, 10.0, 20.0])
    np.testing.assert_allclose(speeds, [0.0, 4.62651004e-5, 9.25302008e-5], rtol=1e-8)
    # An hour at 60 kn is 60 nautical miles.
    assert units.knots_to_degrees_per_s(60.0) * 3600 == pytest.approx(units.metres_to_degrees(60 * 1852.0))


def test_other_sphere_and_round_trip():
    assert units.metres_to_degrees(1000.0, earth_radius_m=1000.0) == pytest.approx(180 / math.pi, rel=1e-15)
    x = np.array([0.0, 1.0, 12345.678])
    np.testing.assert_allclose(units.degrees_to_metres(units.metres_to_degrees(x)), x, rtol=1e-15)


def test_scalars_stay_python_floats():
    assert type(units.metres_to_degrees(5)) is float
    assert type(units.knots_to_degrees_per_s(np.float64(3.0))) is float
