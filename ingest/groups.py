"""Rows grouped by key: the one sort-then-split step behind every batch computation.

The batch radius (:func:`ingest.radius.radius_terms_batch`), the batch engine
(:func:`service.engine.compute_deci_batch`) and the per-minute results
(:func:`service.compute.compute_minutes`) all take columnar rows with a
snapshot key and need the rows of each snapshot side by side. They all get
them from :func:`group_by_key`.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ingest.errors import InputError

IntArray = npt.NDArray[np.int64]


def group_by_key(keys: npt.ArrayLike) -> tuple[IntArray, IntArray, IntArray]:
    """Sort rows by key and find where each key's run of rows starts.

    Parameters
    ----------
    keys : array_like, shape (n,)
        Key of each row, any sortable dtype (not NaN: NaN never equals
        itself, so every NaN row would be a group of its own). Rows of one
        key need not be adjacent.

    Returns
    -------
    order : ndarray of int64, shape (n,)
        Stable sort of the rows by key: ``keys[order]`` is sorted and rows
        of one key keep their input order.
    starts : ndarray of int64, shape (m,)
        Position in ``order`` of the first row of each of the ``m`` distinct
        keys, in key order.
    sizes : ndarray of int64, shape (m,)
        Number of rows of each key; ``sizes.sum() == n``.

    Notes
    -----
    Group ``g`` is ``order[starts[g] : starts[g] + sizes[g]]`` and its key is
    ``keys[order[starts[g]]]``. ``np.add.reduceat(v[order], starts)`` sums a
    column per group. An empty input gives three empty arrays.

    Examples
    --------
    >>> order, starts, sizes = group_by_key([7, 3, 7, 5, 3])
    >>> order.tolist(), starts.tolist(), sizes.tolist()
    ([1, 4, 3, 0, 2], [0, 2, 3], [2, 1, 2])
    >>> group_by_key([])[1].tolist()
    []
    """
    k = np.asarray(keys)
    if k.ndim != 1:
        raise InputError(f"keys must be 1-D, got shape {k.shape}", details={"parameter": "keys"})
    n = k.shape[0]
    order = np.argsort(k, kind="stable").astype(np.int64, copy=False)
    if n == 0:
        return order, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ks = k[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]]).astype(np.int64, copy=False)
    sizes = np.diff(np.r_[starts, n]).astype(np.int64, copy=False)
    return order, starts, sizes
