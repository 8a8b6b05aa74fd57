"""The engine's batch kernel as it was before the compiled kernel: the benchmark's baseline.

A frozen copy of ``compute_deci_batch`` and the numpy kernels it ran (stacked
``(B, n, n)`` blocks for small snapshots, row blocks or KD-tree pairs for large
ones), so that :mod:`tests.benchmarks.bench_engine` measures the old and the new
engine in one run whatever later changes :mod:`service.engine` sees. Not used
by the service; only the benchmark and its equality check import it.
"""

from __future__ import annotations

from typing import NoReturn

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from ingest.errors import InputError
from ingest.groups import group_by_key
from service.engine import ENTROPY_CONSTANT, BatchResult

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
Moments = tuple[IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]

SMALL_SNAPSHOT_MAX: int = 256
BLOCK_ELEMENTS: int = 1 << 18


# --------------------------------------------------------------------------- validation


def _check_points(points: npt.ArrayLike, name: str = "points") -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(
            f"{name} must be an (n, 2) array of x, y; got shape {arr.shape}"
            + (" (3-D points are not supported: pass x and y only)" if arr.ndim == 2 and arr.shape[1] == 3 else ""),
            details={"parameter": name, "shape": list(arr.shape)},
        )
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr).all(axis=1)))
        raise InputError(
            f"{name} must be finite; {bad} row(s) hold NaN or infinity",
            details={"parameter": name, "bad_rows": bad},
        )
    return np.ascontiguousarray(arr)


def _check_radii(radii: npt.ArrayLike, n: int, name: str = "radii") -> FloatArray:
    arr = np.asarray(radii, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(
            f"{name} must be a scalar or have shape ({n},), got {arr.shape}",
            details={"parameter": name, "shape": list(arr.shape)},
        )
    if np.any(np.isnan(arr)):
        raise InputError(
            f"{name} must not be NaN (use 0 for 'no neighbourhood', inf for 'all points')",
            details={"parameter": name},
        )
    if np.any(arr < 0):
        raise InputError(f"{name} must be >= 0", details={"parameter": name})
    return arr


def _check_noise(position_noise: npt.ArrayLike, n: int, name: str = "position_noise") -> FloatArray | None:
    """Per-point ``s = σ²`` of a scalar or ``(n,)`` σ; ``None`` when every σ is 0 (nothing to add)."""
    arr = np.asarray(position_noise, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(
            f"{name} must be a scalar or have shape ({n},), got {arr.shape}",
            details={"parameter": name, "shape": list(arr.shape)},
        )
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise InputError(
            f"{name} must be finite and >= 0 (a standard deviation in the coordinates' unit; 0 = off)",
            details={"parameter": name},
        )
    if not np.any(arr > 0):
        return None
    with np.errstate(over="ignore"):
        variance = arr * arr
    if not np.all(np.isfinite(variance)):
        raise InputError(f"{name} is too large: its square overflows", details={"parameter": name})
    return variance


# --------------------------------------------------------------------------- the formula


def entropy_from_moments(
    k: IntArray,
    sx: FloatArray,
    sy: FloatArray,
    sxx: FloatArray,
    syy: FloatArray,
    sxy: FloatArray,
    radius: FloatArray,
    noise_var: FloatArray | None = None,
) -> FloatArray:
    """Per-point ``h`` (nats) from neighbourhood moments of offsets ``p_j - p_i``.

    Parameters
    ----------
    k : ndarray of int
        Neighbourhood sizes.
    sx, sy, sxx, syy, sxy : ndarray
        Sums over the neighbourhood of ``dx``, ``dy``, ``dx²``, ``dy²`` and
        ``dx·dy`` where ``(dx, dy) = p_j - p_i``.
    radius : ndarray
        Search radii; ``h = 0`` where ``radius <= 0``.
    noise_var : ndarray, optional
        Per-point position variance ``s = σ²`` added to the neighbourhood's
        covariance as ``s I`` (docs/method.md §11); ``None`` or 0 adds nothing.

    Returns
    -------
    ndarray
        ``h`` per Eq. 21-23 with the sample covariance (divisor ``k - 1``).
    """
    kf = k.astype(np.float64)
    h = np.zeros(k.shape, dtype=np.float64)
    live = (k >= 2) & (radius > 0)
    if not np.any(live):
        return h
    kl = kf[live]
    mx = sx[live] / kl
    my = sy[live] / kl
    cxx = (sxx[live] - sx[live] * mx) / (kl - 1.0)
    cyy = (syy[live] - sy[live] * my) / (kl - 1.0)
    cxy = (sxy[live] - sx[live] * my) / (kl - 1.0)
    two = k[live] == 2
    trace = cxx + cyy
    det = _resolved_det(kl, sxx[live], syy[live], cxx, cyy, cxy)
    if noise_var is not None and np.any(noise_var[live] > 0):
        s = noise_var[live]
        # tr(Σ + sI) and det(Σ + sI) = det Σ + s tr Σ + s², all terms >= 0 (module docstring).
        det = det + s * (trace + s)
        trace = trace + 2.0 * s
    arg = np.where(two, trace * trace, det)
    h[live] = 0.5 * np.log1p(ENTROPY_CONSTANT * arg)
    return h


def _resolved_det(
    kl: FloatArray, sxx: FloatArray, syy: FloatArray, cxx: FloatArray, cyy: FloatArray, cxy: FloatArray
) -> FloatArray:
    """``det Σ``, or 0 where it is not larger than its own rounding-error bound.

    The moments are sums of ``k`` rounded products, so ``cxx``, ``cyy`` and
    ``cxy`` each carry an absolute error of at most about ``γ sxx / (k - 1)``,
    ``γ syy / (k - 1)`` and ``γ sqrt(sxx syy) / (k - 1)`` with
    ``γ = 2 (k + 4) ε`` (``ε`` the double-precision unit roundoff, with a
    factor 2 to spare). The error of ``cxx cyy - cxy²`` is then at most
    ``cyy Exx + cxx Eyy + 2 |cxy| Exy``. A determinant below that bound cannot
    be told from zero at double precision: such a neighbourhood is collinear
    as far as the data can say (two ships at one spot plus a third, for
    example, whose exact determinant is 0 but whose rounded one is ±1e-35),
    and docs/method.md §1 gives collinear neighbourhoods ``h = 0``. Without this,
    rounding noise of 1e-19 would become a deci of 1e18.
    """
    gamma = 2.0 * (kl + 4.0) * np.finfo(np.float64).eps / (kl - 1.0)
    exx = gamma * sxx
    eyy = gamma * syy
    exy = gamma * np.sqrt(sxx * syy)
    det = cxx * cyy - cxy * cxy
    bound = np.abs(cyy) * exx + np.abs(cxx) * eyy + 2.0 * np.abs(cxy) * exy
    return np.where(det > bound, det, 0.0)


def deci_from_entropy(h: FloatArray) -> FloatArray:
    """``deci = 1 / h`` where ``h > 0``, else ``0`` (Eq. 20)."""
    out = np.zeros_like(h)
    np.divide(1.0, h, out=out, where=h > 0)
    return out


# --------------------------------------------------------------------------- kernels


def _moments_stacked(x: FloatArray, y: FloatArray, r2: FloatArray) -> Moments:
    """Moments for a stack of equal-size snapshots ``x, y, r2`` of shape ``(B, n)``.

    Returns six ``(B, n)`` arrays ``k, sx, sy, sxx, syy, sxy``; row ``i`` of
    snapshot ``b`` sums over ``j`` with ``|p_j - p_i|² <= r2_i``.
    """
    dx = x[:, None, :] - x[:, :, None]
    dy = y[:, None, :] - y[:, :, None]
    d2 = dx * dx
    d2 += dy * dy
    mask = d2 <= r2[:, :, None]
    k = np.count_nonzero(mask, axis=2).astype(np.int64)
    m = mask.astype(np.float64)
    dxm = dx * m
    dym = dy * m
    sx = dxm.sum(axis=2)
    sy = dym.sum(axis=2)
    sxx = np.einsum("bij,bij->bi", dxm, dx)
    syy = np.einsum("bij,bij->bi", dym, dy)
    sxy = np.einsum("bij,bij->bi", dxm, dy)
    return k, sx, sy, sxx, syy, sxy


def _moments_rows(x: FloatArray, y: FloatArray, r2: FloatArray, rows: IntArray) -> Moments:
    """Dense moments of the given rows of one large snapshot, block by block."""
    n = x.shape[0]
    k = np.zeros(rows.shape[0], dtype=np.int64)
    sx, sy, sxx, syy, sxy = (np.zeros(rows.shape[0]) for _ in range(5))
    step = max(1, BLOCK_ELEMENTS // max(n, 1))
    for start in range(0, rows.shape[0], step):
        sel = rows[start : start + step]
        dx = x[None, :] - x[sel, None]
        dy = y[None, :] - y[sel, None]
        d2 = dx * dx
        d2 += dy * dy
        mask = d2 <= r2[sel, None]
        m = mask.astype(np.float64)
        dxm = dx * m
        dym = dy * m
        block = slice(start, start + sel.shape[0])
        k[block] = np.count_nonzero(mask, axis=1)
        sx[block] = dxm.sum(axis=1)
        sy[block] = dym.sum(axis=1)
        sxx[block] = np.einsum("ij,ij->i", dxm, dx)
        syy[block] = np.einsum("ij,ij->i", dym, dy)
        sxy[block] = np.einsum("ij,ij->i", dxm, dy)
    return k, sx, sy, sxx, syy, sxy


def _moments_sparse(x: FloatArray, y: FloatArray, r: FloatArray, rows: IntArray, tree: cKDTree) -> Moments:
    """Moments of the given rows from cKDTree candidate pairs (finite radii only)."""
    r_max = float(r[rows].max()) * (1.0 + 1e-9)
    pairs = tree.sparse_distance_matrix(tree, r_max, output_type="ndarray")
    i = pairs["i"].astype(np.int64)
    j = pairs["j"].astype(np.int64)
    wanted = np.zeros(x.shape[0], dtype=bool)
    wanted[rows] = True
    dx = x[j] - x[i]
    dy = y[j] - y[i]
    keep = wanted[i] & (dx * dx + dy * dy <= r[i] * r[i])
    i, dx, dy = i[keep], dx[keep], dy[keep]
    n = x.shape[0]
    k = np.bincount(i, minlength=n).astype(np.int64)

    def row_sums(weights: FloatArray) -> FloatArray:
        # bincount with weights sums in float64 (the stubs say int)
        return np.bincount(i, weights=weights, minlength=n).astype(np.float64, copy=False)[rows]

    return k[rows], row_sums(dx), row_sums(dy), row_sums(dx * dx), row_sums(dy * dy), row_sums(dx * dy)


def _moments_large(x: FloatArray, y: FloatArray, r: FloatArray) -> Moments:
    """Moments of one large snapshot: dense blocks, or KD-tree pairs when radii are small."""
    n = x.shape[0]
    r2 = r * r
    finite = np.flatnonzero(np.isfinite(r))
    infinite = np.flatnonzero(~np.isfinite(r))
    k = np.zeros(n, dtype=np.int64)
    sums = [np.zeros(n) for _ in range(5)]

    # (rows, tree): the rows' moments come from the tree's pairs, or dense blocks without one
    groups: list[tuple[IntArray, cKDTree | None]] = []
    if finite.size:
        tree = cKDTree(np.column_stack((x, y)))
        r_max = float(r[finite].max())
        # Pairs within the largest finite radius, counted in C: the KD path pays
        # off when they are a small part of the n² the dense path touches.
        use_sparse = tree.count_neighbors(tree, r_max) < 0.1 * n * n
        groups.append((finite, tree if use_sparse else None))
    if infinite.size:
        groups.append((infinite, None))
    for rows, pairs_tree in groups:
        res = _moments_rows(x, y, r2, rows) if pairs_tree is None else _moments_sparse(x, y, r, rows, pairs_tree)
        k[rows] = res[0]
        for s, v in zip(sums, res[1:], strict=True):
            s[rows] = v
    return k, sums[0], sums[1], sums[2], sums[3], sums[4]


def _finish(
    k: IntArray, sx: FloatArray, sy: FloatArray, sxx: FloatArray, syy: FloatArray, sxy: FloatArray, r: FloatArray,
    noise_var: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Entropy and deci from the six moments ``k, sx, sy, sxx, syy, sxy``, the radii ``r`` and ``s = σ²``."""
    h = entropy_from_moments(k, sx, sy, sxx, syy, sxy, r, noise_var)
    return h, deci_from_entropy(h)


def _mean(values: FloatArray) -> float:
    # The same summation as the batch form (np.add.reduceat), so both agree bit for bit.
    return float(np.add.reduceat(values, [0])[0]) / int(values.shape[0])


# --------------------------------------------------------------------------- public API


def compute_deci_batch(
    keys: npt.ArrayLike, x: npt.ArrayLike, y: npt.ArrayLike, radius: npt.ArrayLike,
    *, position_noise: npt.ArrayLike = 0.0,
) -> BatchResult:
    """DECI of many snapshots at once from columnar input.

    Rows sharing a key form one snapshot (one area and minute). Each snapshot
    gets exactly (bit for bit) what :func:`compute_deci` gives for it.

    Parameters
    ----------
    keys : array_like, shape (N,)
        Snapshot key of each row (for example int64 minute numbers, or a
        combined area/minute code). Any sortable dtype.
    x, y : array_like, shape (N,)
        Finite coordinates.
    radius : array_like, shape (N,)
        Per-row search radius (``inf`` allowed; not NaN, not negative).
    position_noise : float or array_like, shape (N,), optional
        Position uncertainty ``σ`` per row (a scalar applies to all), as in
        :func:`compute_deci`; rows of one snapshot usually share one value
        (their area's). Default 0: the thesis's index.

    Returns
    -------
    BatchResult
        Sorted distinct ``keys`` with their ``index`` (DECI) and ``n``, and
        per-row ``values``, ``entropy`` and ``neighbours`` in input order.

    Examples
    --------
    >>> res = compute_deci_batch([7, 7, 3], [0.0, 1.0, 5.0], [0.0, 0.0, 5.0], [2.0, 2.0, 2.0])
    >>> res.keys.tolist(), res.n.tolist(), res.index[0]
    ([3, 7], [1, 2], np.float64(0.0))
    """
    keys_arr = np.asarray(keys)
    if keys_arr.ndim != 1:
        raise InputError(f"keys must be 1-D, got shape {keys_arr.shape}", details={"parameter": "keys"})
    if keys_arr.dtype.kind in "fc" and np.isnan(keys_arr).any():
        raise InputError(
            "keys must not be NaN: give every row the key of its snapshot", details={"parameter": "keys"}
        )
    total = keys_arr.shape[0]
    pts = _check_points(
        np.column_stack((np.asarray(x, dtype=np.float64).reshape(-1), np.asarray(y, dtype=np.float64).reshape(-1)))
        if np.asarray(x).shape == (total,) and np.asarray(y).shape == (total,)
        else _shape_error(total, x, y),
        name="x/y",
    )
    r_all = _check_radii(radius, total, name="radius")
    s_all = _check_noise(position_noise, total)

    values = np.zeros(total)
    entropy = np.zeros(total)
    neighbours = np.zeros(total, dtype=np.int64)
    if total == 0:
        return BatchResult(keys_arr[:0], np.zeros(0), np.zeros(0, dtype=np.int64), values, entropy, neighbours)

    order, starts, sizes = group_by_key(keys_arr)
    xs = pts[order, 0]
    ys = pts[order, 1]
    rs = r_all[order]
    r2s = rs * rs
    ss = None if s_all is None else s_all[order]
    v_sorted = np.zeros(total)
    h_sorted = np.zeros(total)
    k_sorted = np.zeros(total, dtype=np.int64)

    for size in np.unique(sizes):
        size = int(size)
        group_starts = starts[sizes == size]
        if size <= SMALL_SNAPSHOT_MAX:
            per_block = max(1, BLOCK_ELEMENTS // (size * size))
            for b in range(0, group_starts.shape[0], per_block):
                idx = group_starts[b : b + per_block, None] + np.arange(size)
                k, sx, sy, sxx, syy, sxy = _moments_stacked(xs[idx], ys[idx], r2s[idx])
                flat = idx.reshape(-1)
                rr = rs[flat]
                h, v = _finish(k.reshape(-1), sx.reshape(-1), sy.reshape(-1), sxx.reshape(-1),
                               syy.reshape(-1), sxy.reshape(-1), rr, None if ss is None else ss[flat])
                h_sorted[flat] = h
                v_sorted[flat] = v
                k_sorted[flat] = k.reshape(-1)
        else:
            for s in group_starts:
                sl = slice(int(s), int(s) + size)
                moments = _moments_large(xs[sl], ys[sl], rs[sl])
                h, v = _finish(*moments, rs[sl], None if ss is None else ss[sl])
                h_sorted[sl] = h
                v_sorted[sl] = v
                k_sorted[sl] = moments[0]

    index = np.add.reduceat(v_sorted, starts) / sizes
    values[order] = v_sorted
    entropy[order] = h_sorted
    neighbours[order] = k_sorted
    return BatchResult(keys_arr[order[starts]], index, sizes, values, entropy, neighbours)


def _shape_error(total: int, x: npt.ArrayLike, y: npt.ArrayLike) -> NoReturn:
    raise InputError(
        f"x and y must have shape ({total},) like keys, got {np.asarray(x).shape} and {np.asarray(y).shape}",
        details={"parameter": "x/y"},
    )
