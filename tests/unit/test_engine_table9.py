"""The thesis's Table 9: DECI of 100 uniform points in a 500 x 500 box over radii 10...70 and inf.

The thesis reports one random cloud, so only the statistics can be matched
(docs/method.md §2). 1000 clouds are drawn with a seeded generator and computed in
one :func:`compute_deci_batch` call (one snapshot per cloud and radius).

Plausibility test for the thesis's single-cloud values: for each radius, the
thesis's value must lie inside the central 99.5 % interval (empirical 0.25 %
and 99.75 % quantiles) of the 1000 simulated per-cloud DECIs at that radius.
If the thesis's cloud is a draw from the same distribution, each of the eight
checks fails with probability 0.5 %, so all eight pass with probability at
least 96 % (Bonferroni); with the fixed seed the outcome is deterministic.

The per-cloud DECI has a heavy right tail at finite radii (a nearly collinear
neighbourhood of three points has a tiny ``h`` and a huge ``1/h``), so the
mean over clouds is noisy; the median curve is checked alongside as the
robust summary of the same shape.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.engine import compute_deci_batch

RADII = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, math.inf]
THESIS = [0.039662, 0.096113, 0.113980, 0.116180, 0.113870, 0.108570, 0.108730, 0.078814]
N_CLOUDS = 1000
N_POINTS = 100
BOX = 500.0
C = (2 * math.pi * math.e) ** 2


@pytest.fixture(scope="module")
def simulated():
    """(clouds, per-cloud DECI of shape (len(RADII), N_CLOUDS))."""
    rng = np.random.default_rng(20240509)
    clouds = rng.uniform(0.0, BOX, size=(N_CLOUDS, N_POINTS, 2))
    n_r = len(RADII)
    keys = np.repeat(np.arange(n_r * N_CLOUDS), N_POINTS)  # key = radius_index * N_CLOUDS + cloud
    x = np.tile(clouds[:, :, 0].reshape(-1), n_r)
    y = np.tile(clouds[:, :, 1].reshape(-1), n_r)
    r = np.repeat(RADII, N_CLOUDS * N_POINTS)
    res = compute_deci_batch(keys, x, y, r)
    assert res.keys.tolist() == list(range(n_r * N_CLOUDS))
    assert (res.n == N_POINTS).all()
    return clouds, res.index.reshape(n_r, N_CLOUDS)


def test_mean_curve_rises_to_a_peak_between_40_and_60_then_falls_to_inf(simulated):
    _, deci = simulated
    finite = deci[:7]
    for curve in (finite.mean(axis=1), np.median(finite, axis=1)):
        peak = int(np.argmax(curve))
        assert RADII[peak] in (40.0, 50.0, 60.0), curve
        assert np.all(np.diff(curve[: peak + 1]) > 0), curve  # rises up to the peak
        assert np.all(np.diff(curve[peak:]) < 0), curve  # falls after it ...
    assert deci[:7].mean(axis=1)[-1] > deci[7].mean()  # ... towards the inf value


def test_inf_value_is_one_over_h_of_each_whole_cloud(simulated):
    clouds, deci = simulated
    for cloud, got in zip(clouds, deci[7], strict=True):
        cov = np.cov(cloud[:, 0], cloud[:, 1])  # sample covariance, divisor n - 1
        h = 0.5 * math.log1p(C * (cov[0, 0] * cov[1, 1] - cov[0, 1] ** 2))
        assert got == pytest.approx(1.0 / h, rel=1e-12)


def test_thesis_single_cloud_values_are_plausible(simulated):
    _, deci = simulated
    for radius, thesis, values in zip(RADII, THESIS, deci, strict=True):
        lo, hi = np.quantile(values, [0.0025, 0.9975])
        assert lo <= thesis <= hi, f"r={radius}: thesis {thesis} outside [{lo:.6f}, {hi:.6f}]"
    # And the inf value in particular sits in the bulk, not merely inside a tail.
    rank = float(np.mean(deci[7] < THESIS[7]))
    assert 0.01 < rank < 0.99
