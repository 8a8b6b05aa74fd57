"""The soak's judging functions (tests/load/soak.py) on synthetic series whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.load.soak import median_rise, p99_ratio, rss_slope_pct_per_10min, spread, windows


def test_slope_of_an_exact_line():
    # 400 MiB growing by 2 MiB a minute, sampled every 30 s for 15 minutes
    t = [30.0 * k for k in range(31)]
    y = [400.0 + 2.0 * s / 60 for s in t]
    mean = 400.0 + 2.0 * 7.5  # the line's value at the middle of the span
    assert rss_slope_pct_per_10min(t, y) == pytest.approx(100 * 20.0 / mean, rel=1e-12)  # 20 MiB per 10 minutes


def test_slope_agrees_with_polyfit_on_noise_and_ignores_the_time_origin():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(1000.0, 2800.0, 60))
    y = 300.0 + rng.normal(0.0, 5.0, 60) + 0.001 * (t - 1000.0)
    b = np.polyfit(t, y, 1)[0]
    want = 100 * b * 600 / y.mean()
    assert rss_slope_pct_per_10min(t, y) == pytest.approx(want, rel=1e-9)
    assert rss_slope_pct_per_10min(t - 1000.0, y) == pytest.approx(want, rel=1e-9)


def test_slope_of_flat_or_too_short_series():
    assert rss_slope_pct_per_10min([0, 30, 60, 90], [5, 5, 5, 5]) == 0.0
    assert math.isnan(rss_slope_pct_per_10min([0.0], [1.0]))
    assert math.isnan(rss_slope_pct_per_10min([5.0, 5.0], [1.0, 2.0]))


def test_spread():
    assert spread([109, 110, 108, 111]) == 3
    assert spread([]) == 0.0


def test_median_rise():
    assert median_rise([30, 32, 37, 28, 33], [29, 45, 31, 28, 36]) == -1  # one sample at the pool's bound
    assert median_rise([30, 32, 31], [36, 38, 37]) == 6                   # a lasting rise
    assert median_rise([40, 44], [12, 30]) == -21                         # the pool shrank
    assert median_rise([], [5]) == 0.0


def test_p99_ratio():
    first = list(range(101))             # 0..100: the 99th percentile is 99 (index 99 of 101, no interpolation)
    last = [2 * v for v in first]        # every latency doubled
    assert p99_ratio(first, last) == pytest.approx(2.0)
    assert p99_ratio(first, first[::-1]) == pytest.approx(1.0)  # order does not matter
    assert math.isnan(p99_ratio([], last))
    assert p99_ratio([0.0, 0.0], [1.0]) == math.inf


def test_windows_of_a_long_and_a_short_run():
    assert windows((0.0, 1800.0)) == ((60.0, 360.0), (1500.0, 1800.0))  # 60 s warm-up, 5-minute windows
    assert windows((100.0, 340.0)) == ((124.0, 184.0), (280.0, 340.0))  # 4 minutes: 24 s and a quarter
