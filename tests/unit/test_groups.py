"""group_by_key against a pure-Python group-by (sorted + itertools.groupby)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ingest.errors import InputError
from ingest.groups import group_by_key


def python_groups(keys: Sequence[object]) -> list[tuple[object, list[int]]]:
    """(key, input rows of the key in input order) per distinct key, in key order."""
    rows = sorted(range(len(keys)), key=lambda i: keys[i])  # list.sort is stable
    return [(k, list(g)) for k, g in itertools.groupby(rows, key=lambda i: keys[i])]


def numpy_groups(keys: Sequence[object]) -> list[tuple[object, list[int]]]:
    arr = np.asarray(keys)
    order, starts, sizes = group_by_key(arr)
    assert order.dtype == starts.dtype == sizes.dtype == np.int64
    assert int(sizes.sum()) == len(keys)
    return [
        (arr[order[s]].item(), order[s : s + z].tolist())
        for s, z in zip(starts.tolist(), sizes.tolist(), strict=True)
    ]


@pytest.mark.parametrize(
    "keys",
    [
        [7, 3, 7, 5, 3],
        [1],
        [4, 4, 4],
        [9, 8, 7, 6],
        [-(2**40), 2**40, 0, -(2**40)],
        [0.5, -1.5, 0.5, 2.25],
        ["solent", "messina", "solent", "box"],
    ],
)
def test_groups_match_python(keys: list[object]) -> None:
    assert numpy_groups(keys) == python_groups(keys)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=-5, max_value=5), max_size=60))
def test_groups_match_python_on_random_int_keys(keys: list[int]) -> None:
    assert numpy_groups(np.array(keys, dtype=np.int64).tolist()) == python_groups(keys)


def test_reduceat_over_groups_sums_each_key() -> None:
    rng = np.random.default_rng(3)
    keys = rng.integers(0, 20, size=500)
    values = rng.random(500)
    order, starts, _ = group_by_key(keys)
    sums = np.add.reduceat(values[order], starts)
    for key, total in zip(np.unique(keys), sums, strict=True):
        assert total == pytest.approx(values[keys == key].sum(), rel=1e-12)


def test_empty_input_gives_no_groups() -> None:
    order, starts, sizes = group_by_key(np.zeros(0, dtype=np.int64))
    assert order.size == starts.size == sizes.size == 0


def test_keys_must_be_one_dimensional() -> None:
    with pytest.raises(InputError, match="1-D"):
        group_by_key(np.zeros((2, 3)))
