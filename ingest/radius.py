"""The search radius of each ship in one snapshot (docs/method.md §4, thesis Eq. 25-26).

.. math::

    c_{m,i} = \\text{coeff} \\sqrt{\\frac{v_i \\, t_i \\, L_i}{d_{\\min,i}}}, \\qquad
    r_i = c_{m,i} \\sqrt{\\lambda_{\\max}}

with the speed ``v`` in degrees per second, the report interval ``t`` in
seconds, the length ``L`` in degrees, the distance to the nearest other ship
``d_min`` in degrees (floored at ``deg(min_distance_m)``), and ``lambda_max``
the largest eigenvalue of the sample covariance (divisor ``n - 1``) of all
``n`` positions of the snapshot. Everything is in degrees, so ``r`` is too.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from ingest import defaults
from ingest.errors import InputError
from ingest.groups import group_by_key
from ingest.units import EARTH_RADIUS_M, knots_to_degrees_per_s, metres_to_degrees

FloatArray = npt.NDArray[np.float64]


class RadiusTerms(NamedTuple):
    """The parts of Eq. 25-26 for one snapshot, all ``(n,)`` except ``lambda_max``."""

    radius_deg: FloatArray
    """Search radius ``r_i`` in degrees (0 for stationary or unknown ships)."""
    d_min_deg: FloatArray
    """Distance to the nearest other ship, floored, in degrees (NaN when ``n < 2``)."""
    c_m: FloatArray
    """The factor ``c_m,i`` (0 where the radius is 0)."""
    lambda_max: float
    """Largest eigenvalue of the positions' sample covariance, in degrees squared."""


def _column(name: str, value: npt.ArrayLike, n: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(
            f"{name} must have shape ({n},) like x_deg, got {arr.shape}",
            details={"parameter": name},
        )
    return arr


def _check_ships(
    x_deg: npt.ArrayLike,
    y_deg: npt.ArrayLike,
    sog_knots: npt.ArrayLike,
    interval_s: npt.ArrayLike,
    length_m: npt.ArrayLike,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The five per-ship columns as float arrays of one length, positions finite."""
    x = np.asarray(x_deg, dtype=np.float64)
    if x.ndim != 1:
        raise InputError(f"x_deg must be 1-D, got shape {x.shape}", details={"parameter": "x_deg"})
    n = x.shape[0]
    y = _column("y_deg", y_deg, n)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise InputError(
            "x_deg and y_deg must be finite: drop or repair ships without a position first",
            details={"parameter": "x_deg/y_deg"},
        )
    return x, y, _column("sog_knots", sog_knots, n), _column("interval_s", interval_s, n), \
        _column("length_m", length_m, n)


DENSE_MAX: int = 64
"""Snapshots up to this many ships get ``d_min`` from dense pairwise distances; larger ones from a k-d tree."""

BLOCK_ELEMENTS: int = 1 << 20
"""Pair elements per stacked dense block (bounds the memory of the batch form)."""


def _row_sums(a: FloatArray) -> FloatArray:
    """Sums of the rows of a ``(B, n)`` array, added left to right.

    A fixed summation order, independent of ``B``, so one snapshot alone and
    the same snapshot in a stack give bit-identical sums. ``np.add.accumulate``
    adds in that order by definition (``r[j] = r[j - 1] + a[j]``, no pairwise
    summation), so the last column of its result is the left-to-right sum:
    one pass in C (a Python loop over the columns cost 25x more for one
    300-ship snapshot).
    """
    sums: FloatArray = np.add.accumulate(a, axis=1)[:, -1].copy()
    return sums


def _largest_eigenvalue_stacked(x: FloatArray, y: FloatArray) -> FloatArray:
    """:func:`largest_eigenvalue` of each row of ``(B, n)`` arrays, ``n >= 2``."""
    n = int(x.shape[1])
    dx = x - (_row_sums(x) / n)[:, None]
    dy = y - (_row_sums(y) / n)[:, None]
    sxx = _row_sums(dx * dx) / (n - 1)
    syy = _row_sums(dy * dy) / (n - 1)
    sxy = _row_sums(dx * dy) / (n - 1)
    half_trace = 0.5 * (sxx + syy)
    return half_trace + np.hypot(0.5 * (sxx - syy), sxy)


def _nearest_stacked(x: FloatArray, y: FloatArray) -> FloatArray:
    """Nearest-other distances for each row of ``(B, n)`` arrays, ``2 <= n <= DENSE_MAX``."""
    n = x.shape[1]
    d2: FloatArray = (x[:, :, None] - x[:, None, :]) ** 2 + (y[:, :, None] - y[:, None, :]) ** 2
    diag = np.arange(n)
    d2[:, diag, diag] = np.inf
    nearest: FloatArray = np.sqrt(d2.min(axis=2))
    return nearest


def _nearest_tree(x: FloatArray, y: FloatArray) -> FloatArray:
    xy = np.column_stack((x, y))
    dist, _ = cKDTree(xy).query(xy, k=2)
    return np.asarray(dist[:, 1], dtype=np.float64)


def largest_eigenvalue(x: FloatArray, y: FloatArray) -> float:
    """Largest eigenvalue of the 2x2 sample covariance (divisor ``n - 1``) of ``(x, y)``.

    Computed on centred coordinates in closed form. Returns 0.0 for ``n < 2``.

    Examples
    --------
    >>> largest_eigenvalue(np.array([0.0, 2.0]), np.array([0.0, 0.0]))
    2.0
    """
    n = x.shape[0]
    if n < 2:
        return 0.0
    x2 = np.asarray(x, dtype=np.float64)[None, :]
    y2 = np.asarray(y, dtype=np.float64)[None, :]
    return float(_largest_eigenvalue_stacked(x2, y2)[0])


def nearest_other_distance(x: FloatArray, y: FloatArray) -> FloatArray:
    """Distance from each point to the nearest *other* point (NaN when ``n < 2``)."""
    n = x.shape[0]
    if n < 2:
        return np.full(n, np.nan)
    if n <= DENSE_MAX:
        stacked = _nearest_stacked(np.asarray(x, dtype=np.float64)[None, :], np.asarray(y, dtype=np.float64)[None, :])
        nearest: FloatArray = stacked[0]
        return nearest
    return _nearest_tree(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))


def _check_params(coeff: float, min_distance_m: float) -> None:
    if not np.isfinite(coeff) or coeff < 0:
        raise InputError(f"coeff must be a finite number >= 0, got {coeff}", details={"parameter": "coeff"})
    if not np.isfinite(min_distance_m) or min_distance_m <= 0:
        raise InputError(
            f"min_distance_m must be a finite number > 0, got {min_distance_m}",
            details={"parameter": "min_distance_m"},
        )


def _c_m(
    sog: FloatArray, t: FloatArray, length: FloatArray, d_min: FloatArray, coeff: float, earth_radius_m: float
) -> FloatArray:
    """``c_m`` of Eq. 26, 0 where speed, interval or length is unknown or not positive."""
    speed_deg_s = knots_to_degrees_per_s(sog, earth_radius_m=earth_radius_m)
    length_deg = metres_to_degrees(length, earth_radius_m=earth_radius_m)
    known = (
        np.isfinite(speed_deg_s) & (speed_deg_s > 0)
        & np.isfinite(t) & (t > 0)
        & np.isfinite(length_deg) & (length_deg > 0)
        & np.isfinite(d_min)
    )
    c_m = np.zeros(sog.shape[0])
    c_m[known] = coeff * np.sqrt(speed_deg_s[known] * t[known] * length_deg[known] / d_min[known])
    return c_m


def radius_terms(
    x_deg: npt.ArrayLike,
    y_deg: npt.ArrayLike,
    sog_knots: npt.ArrayLike,
    interval_s: npt.ArrayLike,
    length_m: npt.ArrayLike,
    *,
    coeff: float = defaults.COEFF,
    min_distance_m: float = defaults.MIN_DISTANCE_M,
    earth_radius_m: float = EARTH_RADIUS_M,
) -> RadiusTerms:
    """Compute ``r_i`` with its intermediate terms; see :func:`search_radii`."""
    x, y, sog, t, length = _check_ships(x_deg, y_deg, sog_knots, interval_s, length_m)
    n = x.shape[0]
    _check_params(coeff, min_distance_m)

    zeros = np.zeros(n)
    if n < 2:
        return RadiusTerms(zeros, np.full(n, np.nan), zeros.copy(), 0.0)

    lam = largest_eigenvalue(x, y)
    d_min = np.maximum(
        nearest_other_distance(x, y), metres_to_degrees(min_distance_m, earth_radius_m=earth_radius_m)
    )
    # Unknown (NaN), zero or negative speed, interval or length: the ship gets r = 0.
    c_m = _c_m(sog, t, length, d_min, coeff, earth_radius_m)
    radius = c_m * np.sqrt(lam)
    return RadiusTerms(radius, d_min, c_m, lam)


def search_radii(
    x_deg: npt.ArrayLike,
    y_deg: npt.ArrayLike,
    sog_knots: npt.ArrayLike,
    interval_s: npt.ArrayLike,
    length_m: npt.ArrayLike,
    *,
    coeff: float = defaults.COEFF,
    min_distance_m: float = defaults.MIN_DISTANCE_M,
) -> FloatArray:
    """Search radius of every ship of one snapshot, in degrees (Eq. 25-26).

    Parameters
    ----------
    x_deg, y_deg : array_like, shape (n,)
        Positions in degrees (``lon``, ``lat`` in ``degrees`` mode; projected
        metres expressed in degrees in ``local`` mode). Must be finite.
    sog_knots : array_like, shape (n,)
        Speed over ground in knots; NaN means unknown.
    interval_s : array_like, shape (n,)
        Mean report interval in seconds (docs/method.md §5); NaN means unknown.
    length_m : array_like, shape (n,)
        Ship length (AIS ``to_bow + to_stern``) in metres; NaN or 0 means unknown.
    coeff : float, optional
        The heuristic factor of Eq. 26, default :data:`ingest.defaults.COEFF` (1000).
    min_distance_m : float, optional
        Floor of ``d_min`` in metres, default :data:`ingest.defaults.MIN_DISTANCE_M`
        (1), so two ships reported at one spot do not give an infinite radius.

    Returns
    -------
    ndarray, shape (n,)
        ``r_i`` in degrees. ``0`` where speed, interval or length is zero or
        unknown, and for every ship when ``n < 2``.

    Examples
    --------
    Two ships 0.01 degrees apart, one moving at 10 kn, 185 m long, reporting every 10 s:

    >>> r = search_radii([15.6, 15.61], [38.0, 38.0], [10.0, 0.0], [10.0, 10.0], [185.0, 50.0])
    >>> float(r[1])
    0.0
    >>> bool(r[0] > 0)
    True
    """
    return radius_terms(
        x_deg, y_deg, sog_knots, interval_s, length_m, coeff=coeff, min_distance_m=min_distance_m
    ).radius_deg


class BatchRadiusTerms(NamedTuple):
    """:class:`RadiusTerms` of many snapshots at once, every field ``(N,)`` in input row order."""

    radius_deg: FloatArray
    d_min_deg: FloatArray
    c_m: FloatArray
    lambda_max: FloatArray
    """The row's snapshot ``lambda_max`` (0 for a snapshot of one ship)."""


def radius_terms_batch(
    keys: npt.ArrayLike,
    x_deg: npt.ArrayLike,
    y_deg: npt.ArrayLike,
    sog_knots: npt.ArrayLike,
    interval_s: npt.ArrayLike,
    length_m: npt.ArrayLike,
    *,
    coeff: float = defaults.COEFF,
    min_distance_m: float = defaults.MIN_DISTANCE_M,
    earth_radius_m: float = EARTH_RADIUS_M,
) -> BatchRadiusTerms:
    """:func:`radius_terms` of many snapshots in one call.

    Parameters
    ----------
    keys : array_like, shape (N,)
        Snapshot id of each row (any sortable values; rows of one snapshot
        need not be adjacent). Within a snapshot the rows keep their input
        order, which fixes the order of the sums.
    x_deg, y_deg, sog_knots, interval_s, length_m : array_like, shape (N,)
        As for :func:`search_radii`.
    coeff, min_distance_m, earth_radius_m : float, optional
        As for :func:`radius_terms`.

    Returns
    -------
    BatchRadiusTerms
        Per row. Bit-identical to :func:`radius_terms` called on each
        snapshot's rows in the same order: both run the same kernels
        (fixed-order row sums for ``lambda_max``; dense pairwise distances
        up to ``DENSE_MAX`` ships, a k-d tree above).

    Notes
    -----
    Snapshots are grouped by size; each size is one stacked ``(B, n)``
    computation (dense ``(B, n, n)`` blocks of at most ``BLOCK_ELEMENTS``
    for ``d_min``), so the Python loop runs over distinct sizes, never over
    snapshots, except for the k-d tree of snapshots above ``DENSE_MAX``.
    """
    x, y, sog, t, length = _check_ships(x_deg, y_deg, sog_knots, interval_s, length_m)
    n = x.shape[0]
    k = np.asarray(keys)
    if k.shape != (n,):
        raise InputError(f"keys must have shape ({n},) like x_deg, got {k.shape}", details={"parameter": "keys"})
    _check_params(coeff, min_distance_m)

    lam = np.zeros(n)
    d_raw = np.full(n, np.nan)
    if n:
        order, starts, sizes = group_by_key(k)
        xs, ys = x[order], y[order]
        for size in np.unique(sizes):
            if size < 2:
                continue
            g = starts[sizes == size]
            rows = g[:, None] + np.arange(size)[None, :]  # (B, size) positions in sorted order
            gx, gy = xs[rows], ys[rows]
            lam[order[rows]] = _largest_eigenvalue_stacked(gx, gy)[:, None]
            if size <= DENSE_MAX:
                step = max(1, BLOCK_ELEMENTS // (size * size))
                for b0 in range(0, rows.shape[0], step):
                    blk = slice(b0, b0 + step)
                    d_raw[order[rows[blk]]] = _nearest_stacked(gx[blk], gy[blk])
            else:
                for r_idx in rows:
                    d_raw[order[r_idx]] = _nearest_tree(xs[r_idx], ys[r_idx])
    d_min = np.maximum(d_raw, metres_to_degrees(min_distance_m, earth_radius_m=earth_radius_m))
    c_m = _c_m(sog, t, length, d_min, coeff, earth_radius_m)
    radius = c_m * np.sqrt(lam)
    return BatchRadiusTerms(radius, d_min, c_m, lam)
