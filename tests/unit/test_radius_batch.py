"""The batch radius terms give what radius_terms gives on each snapshot alone, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from ingest.errors import InputError
from ingest.radius import DENSE_MAX, radius_terms, radius_terms_batch


def random_snapshots(seed: int, sizes: list[int]):
    rng = np.random.default_rng(seed)
    keys = np.concatenate([np.full(s, k) for k, s in enumerate(sizes)])
    perm = rng.permutation(keys.size)  # rows of one snapshot not adjacent
    keys = keys[perm]
    n = keys.size
    x = 15.45 + rng.random(n) * 0.35
    y = 37.9 + rng.random(n) * 0.45
    sog = np.where(rng.random(n) < 0.2, np.nan, rng.random(n) * 25)
    t = np.where(rng.random(n) < 0.1, np.nan, rng.choice([2.0, 6.0, 10.0, 30.0, 180.0], n))
    length = np.where(rng.random(n) < 0.2, np.nan, rng.random(n) * 300)
    return keys, x, y, sog, t, length


@pytest.mark.parametrize("seed", [0, 1])
def test_batch_equals_each_snapshot_alone(seed: int) -> None:
    sizes = [1, 2, 3, 5, 8, 9, 17, 30, 30, 31, DENSE_MAX, DENSE_MAX + 1, 200, 2, 1]
    keys, x, y, sog, t, length = random_snapshots(seed, sizes)
    batch = radius_terms_batch(keys, x, y, sog, t, length, coeff=700.0, min_distance_m=2.0)
    for k in np.unique(keys):
        m = keys == k
        one = radius_terms(x[m], y[m], sog[m], t[m], length[m], coeff=700.0, min_distance_m=2.0)
        assert np.array_equal(batch.radius_deg[m], one.radius_deg)
        assert np.array_equal(batch.d_min_deg[m], one.d_min_deg, equal_nan=True)
        assert np.array_equal(batch.c_m[m], one.c_m)
        assert np.all(batch.lambda_max[m] == one.lambda_max)


def test_batch_lambda_against_numpy_eigvalsh() -> None:
    keys, x, y, sog, t, length = random_snapshots(5, [4, 40, 100])
    batch = radius_terms_batch(keys, x, y, sog, t, length)
    for k in np.unique(keys):
        m = keys == k
        expected = np.linalg.eigvalsh(np.cov(np.vstack((x[m], y[m]))))[-1]
        assert batch.lambda_max[m][0] == pytest.approx(expected, rel=1e-10)


def test_duplicate_positions_are_floored_and_single_ship_is_zero() -> None:
    keys = np.array([7, 7, 9])
    got = radius_terms_batch(keys, [15.0, 15.0, 16.0], [38.0, 38.0, 38.0], [10.0, 10.0, 10.0],
                             [10.0, 10.0, 10.0], [100.0, 100.0, 100.0], min_distance_m=1.0)
    floor = 1.0 / 6_371_000.0 * 180.0 / np.pi
    assert got.d_min_deg[:2].tolist() == pytest.approx([floor, floor])
    assert np.isnan(got.d_min_deg[2]) and got.radius_deg[2] == 0.0 and got.lambda_max[2] == 0.0


def test_batch_validates_shapes() -> None:
    with pytest.raises(InputError, match="keys"):
        radius_terms_batch([1, 2], [0.0, 1.0, 2.0], [0, 0, 0], 1.0, 1.0, 1.0)
    with pytest.raises(InputError, match="finite"):
        radius_terms_batch([1, 1], [0.0, np.nan], [0, 0], 1.0, 1.0, 1.0)


def test_empty_batch() -> None:
    got = radius_terms_batch([], [], [], [], [], [])
    assert got.radius_deg.shape == (0,)


def test_row_sums_add_left_to_right_as_a_plain_loop_does() -> None:
    """``lambda_max``'s sums keep one order whatever the stack: each row's sum is what adding its
    values one after the other in Python floats gives (numpy's ``sum`` adds pairwise, and differs)."""
    from ingest.radius import _row_sums

    rng = np.random.default_rng(7)
    a = rng.normal(size=(4, 300)) * 10.0 ** rng.uniform(-9, 9, size=(4, 300))  # magnitudes apart: order shows
    want = []
    for row in a.tolist():
        acc = row[0]
        for v in row[1:]:
            acc += v
        want.append(acc)
    assert _row_sums(a).tolist() == want
    assert _row_sums(a[1:3]).tolist() == want[1:3]  # a row's sum does not depend on the rows stacked with it
    assert np.sum(a, axis=1).tolist() != want  # the check can fail: pairwise sums differ here
