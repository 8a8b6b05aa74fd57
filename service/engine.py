"""The DECI engine: differential entropy of each point's neighbourhood (docs/method.md §1-2).

For a 2-D point cloud where point ``i`` has its own search radius ``r_i``:

* ``N_i = {j : ||p_j - p_i|| <= r_i}`` (inclusive, ``i`` included), ``k_i = |N_i|``;
* ``Σ_i`` is the sample covariance (divisor ``k - 1``) of ``N_i``;
* with ``C = (2 π e)^2``: ``h_i = 0`` if ``r_i <= 0`` or ``k_i = 1``;
  ``h_i = ½ log1p(C (Σxx + Σyy)^2)`` if ``k_i = 2`` (Eq. 22);
  ``h_i = ½ log1p(C max(det Σ_i, 0))`` if ``k_i >= 3`` (Eq. 23);
* ``deci_i = 1 / h_i`` if ``h_i > 0`` else ``0``; ``DECI = mean(deci)`` over all points;
* ``n = 0`` has no index: :attr:`DeciResult.index` is ``None``.

Optional position noise (docs/method.md §11, not the thesis's): with
``position_noise = σ`` (in the coordinates' unit) and ``s = σ²``, every
neighbourhood's covariance becomes ``Σ_i + s I`` before the trace or the
determinant is taken, i.e. ``(Σxx + Σyy + 2 s)²`` for ``k_i = 2`` and
``det Σ_i + s (Σxx + Σyy) + s²`` for ``k_i >= 3``; ``k_i = 1`` and
``r_i <= 0`` still give ``h_i = 0``. ``σ = 0`` (the default) is the thesis's
index, the same bits as without the keyword.

Entropies are in nats (natural logarithm). The log-scale index is
``ln_deci = ln(DECI)`` when ``DECI > 0``, else ``0`` (thesis footnote 9).

Numerics
--------
Every neighbourhood's moments are summed over the offsets ``u_j = p_j - p_i``
from the point itself, never over raw coordinates: for degree-valued
positions near 38° the subtraction of two nearby coordinates is exact
(Sterbenz), and the covariance is formed from numbers of the size of the
neighbourhood, so ships a few metres apart keep all their digits. This is as
good as centring on the neighbourhood mean ``m``: the centred scatter is
``S = Σ u u^T - k m m^T``, and because ``p_i`` itself belongs to ``N_i``
(``u_i = 0`` contributes ``m m^T`` to ``S``), ``k m_x² <= k S_xx``, so the
subtraction loses at most ``log10(k + 1)`` digits, against the 10+ digits
that raw sums of squares of coordinates near 38 lose. A determinant that is not
larger than its own rounding-error bound is taken as 0 (collinear, ``h = 0``):
see :func:`_resolved_det`. ``log1p`` keeps the tiny ``C det Σ`` (1e-10 to
1e-18 in degree units) that ``log(1 + x)`` would round to zero.

The noisy determinant is never formed as ``(Σxx + s)(Σyy + s) - Σxy²``,
whose subtraction would cancel for a near-collinear neighbourhood exactly as
the plain one does. It is ``det Σ + s (tr Σ + s)`` from the same moments,
with ``det Σ`` the resolved determinant above: every term is non-negative
(``Σxx, Σyy >= 0`` because ``p_i`` is in its own neighbourhood), so the sum
has the relative error of a few roundings, and replacing an unresolvable
``det Σ`` by 0 changes it by at most that determinant's own error bound.

Whole-snapshot neighbourhoods (the compiled kernel below) are summed over
offsets ``u_j = p_j - c`` from the snapshot's mean ``c`` (its coordinates
summed in order and divided by ``n``), once per snapshot, instead of from each
``p_i``. The formulas of :func:`entropy_from_moments` hold for any centre (the
covariance does not depend on it), and this one is better than ``p_i``: ``c``
lies inside the bounding box, so for degree-valued positions ``x_j - c`` is
still exact (Sterbenz: ``c / 2 <= x_j <= 2 c``), and ``Σ u_j`` is a rounding
residue, so ``S = Σ u u^T - k m m^T`` loses nothing to the subtraction. The
error bound of :func:`_resolved_det` is stated for the offsets actually summed
and holds for this centre too: a collinear snapshot (three ships on a meridian,
two at one spot and a third) still gets ``h = 0``. Every ship whose
neighbourhood is the snapshot then gets the same bits, where per-ship offsets
gave values a few units in the last place apart; against them the compiled
kernel differs by at most ~1e-13 relative on the benchmark's minutes (the
benchmark prints the largest difference).

Layout of the computation
-------------------------
Two kernels compute the neighbourhoods' moments; ``engine.kernel`` (or the
``kernel`` keyword) chooses, and :func:`compute_deci` and
:func:`compute_deci_batch` run the same one on each snapshot, so the batch
form gives bit-identical results for either.

* ``numpy``, the reference: small snapshots (the thesis's 20-40 ships a
  minute) are stacked by size into ``(B, n, n)`` blocks and processed with
  blocked dense arithmetic: pairwise offsets, one mask, five masked sums,
  finished block by block. Large snapshots are processed row block by row
  block; when their radii are small against the cloud, candidate pairs come
  from :class:`scipy.spatial.cKDTree` instead.
* ``numba`` (:mod:`service.engine_numba`, used when numba is installed and
  ``auto`` is asked for): one compiled pass per snapshot, a row at a time in
  registers, with ``h`` and ``deci`` formed by the same operations as
  :func:`entropy_from_moments` (the same moments give the same bits where numpy's
  ``log`` and ``exp`` are the C library's, and within 2 ulp on a CPU with AVX-512,
  where numpy takes its own vectorised ones). Work the
  method does not need is skipped: a row with ``r = 0`` only counts its
  neighbours (``h = 0``), and a row whose radius reaches the farthest corner of
  the snapshot's bounding box takes the whole-snapshot moments above. That
  test is exact, not a tolerance: the kernel tests membership as
  ``fl(fl(dx²) + fl(dy²)) <= fl(r²)``, rounding is monotone, and the corner's
  rounded offsets bound every ship's, so a row that passes it has every ship in
  its neighbourhood under the test as written (``<=``: a ship exactly at the
  radius is in). Only the remaining rows sum pairs, with the mask applied as a
  factor 0 or 1 as the numpy kernels apply it. Large snapshots with small radii
  still take their pairs from the KD-tree. Against the numpy kernel: the same
  ``k`` for every row, the values equal to rounding (the sums run in another
  order), about 5x faster on a simulated year of minutes
  (``python -m tests.benchmarks engine``).

With numba missing, ``auto`` falls back to ``numpy``; asking for ``numba``
then is a :class:`~ingest.errors.ConfigError` that says how to install it.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from types import ModuleType
from typing import NoReturn

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from ingest.errors import ConfigError, InputError
from ingest.groups import group_by_key

_compiled: ModuleType | None
try:  # the compiled kernel is optional: without numba the numpy kernels do all the work
    from service import engine_numba as _compiled
except Exception as exc:  # noqa: BLE001 - not installed, or unusable here (no cache folder, ...): numpy then
    _compiled = None
    _COMPILED_MISSING = f"{type(exc).__name__}: {exc}"
else:
    _COMPILED_MISSING = ""

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
Moments = tuple[IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
"""Per-point ``k, sx, sy, sxx, syy, sxy`` of the neighbourhoods (see :func:`entropy_from_moments`)."""

ENTROPY_CONSTANT: float = (2.0 * math.pi * math.e) ** 2
"""``C = (2 π e)^2``, the 2-D normal-entropy constant of Eq. 17."""

SMALL_SNAPSHOT_MAX: int = 256
"""Snapshots up to this size go through the stacked ``(B, n, n)`` kernel."""

BLOCK_ELEMENTS: int = 1 << 18
"""Pair elements per dense block: small enough to stay in cache."""

KERNELS: tuple[str, ...] = ("auto", "numba", "numpy")
"""Accepted kernel names: ``numba`` (compiled), ``numpy`` (the reference), ``auto`` (numba when installed)."""

KERNEL_ENV: str = "DECI_ENGINE__KERNEL"
"""Environment variable giving the process's kernel at import (the ``engine.kernel`` setting's override)."""


def _resolve_kernel(name: str) -> str:
    """``numba`` or ``numpy`` for an accepted kernel name; a clear error otherwise."""
    if name not in KERNELS:
        raise ConfigError(f"engine kernel must be one of {', '.join(KERNELS)}; got {name!r}")
    if name == "auto":
        return "numpy" if _compiled is None else "numba"
    if name == "numba" and _compiled is None:
        raise ConfigError(
            f"engine kernel 'numba' was asked for but numba cannot be imported ({_COMPILED_MISSING}); "
            "install it (pip install numba) or use kernel 'numpy' or 'auto'"
        )
    return name


_default_kernel: str = _resolve_kernel(os.environ.get(KERNEL_ENV, "auto") or "auto")


def use_kernel(name: str) -> str:
    """Set the process's default kernel (``engine.kernel``); returns the one now in use.

    Parameters
    ----------
    name : {"auto", "numba", "numpy"}
        ``auto`` takes the compiled kernel when numba is installed, else numpy.

    Raises
    ------
    ConfigError
        For an unknown name, or ``numba`` when numba cannot be imported.
    """
    global _default_kernel
    _default_kernel = _resolve_kernel(name)
    return _default_kernel


def kernel_in_use() -> str:
    """The process's default kernel: ``numba`` or ``numpy``."""
    return _default_kernel


def available_kernels() -> tuple[str, ...]:
    """The kernels this installation can run: ``numpy`` always, ``numba`` when it imports."""
    return ("numpy",) if _compiled is None else ("numpy", "numba")


def _kernel_for(name: str | None) -> str:
    return _default_kernel if name is None else _resolve_kernel(name)


@dataclass(frozen=True)
class DeciResult:
    """DECI of one point cloud.

    Attributes
    ----------
    index : float or None
        The cloud's DECI (mean of ``values``); ``None`` for an empty cloud,
        which has no index.
    values : ndarray, shape (n,)
        Per-point ``deci_i = 1 / h_i`` (0 where ``h_i = 0``).
    entropy : ndarray, shape (n,)
        Per-point differential entropy ``h_i`` in nats.
    neighbours : ndarray of int64, shape (n,)
        Per-point neighbourhood size ``k_i`` (the point itself included).
    """

    index: float | None
    values: FloatArray
    entropy: FloatArray
    neighbours: IntArray

    @property
    def n(self) -> int:
        """Number of points."""
        return int(self.values.shape[0])

    @property
    def ln_index(self) -> float | None:
        """``ln(DECI)`` if ``DECI > 0``, ``0`` if ``DECI == 0``, ``None`` for an empty cloud."""
        return None if self.index is None else ln_deci(self.index)


@dataclass(frozen=True)
class BatchResult:
    """DECI of many snapshots computed in one call.

    Attributes
    ----------
    keys : ndarray, shape (m,)
        The distinct snapshot keys, sorted.
    index : ndarray, shape (m,)
        DECI of each snapshot, aligned with ``keys``.
    n : ndarray of int64, shape (m,)
        Number of points of each snapshot.
    values, entropy, neighbours : ndarray, shape (N,)
        Per-point ``deci``, ``h`` and ``k``, in the order of the input rows.
    """

    keys: np.ndarray
    index: FloatArray
    n: IntArray
    values: FloatArray
    entropy: FloatArray
    neighbours: IntArray

    @property
    def ln_index(self) -> FloatArray:
        """``ln(DECI)`` per snapshot, 0 where DECI is 0."""
        return ln_deci_array(self.index)


def ln_deci(index: float) -> float:
    """Log-scale DECI: ``ln(index)`` if ``index > 0`` else ``0`` (thesis footnote 9).

    Examples
    --------
    >>> ln_deci(0.0)
    0.0
    >>> round(ln_deci(math.e ** 3), 12)
    3.0
    """
    return math.log(index) if index > 0 else 0.0


def ln_deci_array(index: npt.ArrayLike) -> FloatArray:
    """Vectorised :func:`ln_deci`."""
    arr = np.asarray(index, dtype=np.float64)
    out = np.zeros_like(arr)
    positive = arr > 0
    np.log(arr, out=out, where=positive)
    return out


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
        ``dx·dy`` where ``(dx, dy) = p_j - c``, from a centre ``c`` near the
        neighbourhood: the point itself ``p_i``, or the snapshot's mean when
        the neighbourhood is the whole snapshot (module docstring).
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
    h = np.zeros(k.shape, dtype=np.float64)
    # Each input is gathered once, by index: a boolean mask per use cost more than the formula.
    live = np.flatnonzero((k >= 2) & (radius > 0))
    if live.shape[0] == 0:
        return h
    kk = k.take(live)
    kl = kk.astype(np.float64)
    sx_l, sy_l, sxx_l, syy_l = sx.take(live), sy.take(live), sxx.take(live), syy.take(live)
    mx = sx_l / kl
    my = sy_l / kl
    cxx = (sxx_l - sx_l * mx) / (kl - 1.0)
    cyy = (syy_l - sy_l * my) / (kl - 1.0)
    cxy = (sxy.take(live) - sx_l * my) / (kl - 1.0)
    two = kk == 2
    trace = cxx + cyy
    det = _resolved_det(kl, sxx_l, syy_l, cxx, cyy, cxy)
    if noise_var is not None:
        s = noise_var.take(live)
        if np.any(s > 0):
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


def _moments_large(x: FloatArray, y: FloatArray, r: FloatArray, kernel: str = "numpy") -> Moments:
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
        if pairs_tree is not None:
            res = _moments_sparse(x, y, r, rows, pairs_tree)
        elif kernel == "numba":
            res = _moments_compiled(x, y, r, r2, np.zeros(1, dtype=np.int64), np.array([n], dtype=np.int64), rows)
        else:
            res = _moments_rows(x, y, r2, rows)
        k[rows] = res[0]
        for s, v in zip(sums, res[1:], strict=True):
            s[rows] = v
    return k, sums[0], sums[1], sums[2], sums[3], sums[4]


def _moments_compiled(
    x: FloatArray, y: FloatArray, r: FloatArray, r2: FloatArray, starts: IntArray, sizes: IntArray,
    rows: IntArray | None = None,
) -> Moments:
    """Moments from the compiled kernel (:mod:`service.engine_numba`), of ``rows`` (default: all)."""
    assert _compiled is not None
    x, y, r = _plain(x), _plain(y), _plain(r)
    total = x.shape[0]
    if rows is None:
        wanted = np.ones(total, dtype=bool)
    else:
        wanted = np.zeros(total, dtype=bool)
        wanted[rows] = True
    k = np.zeros(total, dtype=np.int64)
    sx, sy, sxx, syy, sxy = (np.zeros(total) for _ in range(5))
    _compiled.dense_moments(x, y, r, r2, starts, sizes, wanted, k, sx, sy, sxx, syy, sxy)
    if rows is None:
        return k, sx, sy, sxx, syy, sxy
    return k[rows], sx[rows], sy[rows], sxx[rows], syy[rows], sxy[rows]


def _plain(a: FloatArray) -> FloatArray:
    """``a`` as a C-contiguous, writable float64 array (one compiled signature for every caller)."""
    if a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")


def warm_up() -> str:
    """Compile the default kernel now (or load it from numba's cache), not at the first snapshot.

    A long-running process (the live worker) calls it before its first minute closes, so
    that minute's latency does not include the compilation. Returns the kernel in use.
    """
    compute_deci_batch(np.array([0, 0, 0, 1], dtype=np.int64), np.array([0.0, 1.0, 0.0, 5.0]),
                       np.array([0.0, 0.0, 1.0, 5.0]), np.array([2.0, 0.0, np.inf, 1.0]))
    compute_deci_batch(np.array([1, 0], dtype=np.int64), np.array([0.0, 1.0]), np.array([0.0, 0.0]),
                       np.array([2.0, 2.0]), position_noise=1e-5)
    return _default_kernel


def _sorted_results(
    xs: FloatArray, ys: FloatArray, rs: FloatArray, ss: FloatArray | None, starts: IntArray, sizes: IntArray,
    kernel: str,
) -> tuple[IntArray, FloatArray, FloatArray]:
    """``k``, ``h`` and ``deci`` of every row of snapshots stored one after the other.

    ``xs, ys, rs`` (and the noise variances ``ss``, or ``None``) hold the rows
    sorted by snapshot, snapshot ``s`` being rows ``starts[s]`` to
    ``starts[s] + sizes[s]``. :func:`compute_deci` (one snapshot) and
    :func:`compute_deci_batch` (many) both come through here, so each snapshot
    meets the same arithmetic either way.
    """
    total = xs.shape[0]
    k_out = np.zeros(total, dtype=np.int64)
    h_out = np.zeros(total)
    v_out = np.zeros(total)
    if kernel != "numba":
        _numpy_results(xs, ys, rs, ss, starts, sizes, k_out, h_out, v_out)
        return k_out, h_out, v_out
    assert _compiled is not None
    small = sizes <= SMALL_SNAPSHOT_MAX
    if np.any(small):
        # One call for every small snapshot; the rows of the large ones are skipped.
        noise = np.zeros(total) if ss is None else _plain(ss)
        _compiled.dense_deci(_plain(xs), _plain(ys), _plain(rs), rs * rs, noise, starts, sizes,
                             np.repeat(small, sizes), k_out, h_out, v_out)
    for start, size in zip(starts[~small].tolist(), sizes[~small].tolist(), strict=True):
        sl = slice(start, start + size)
        moments = _moments_large(xs[sl], ys[sl], rs[sl], kernel)
        h_out[sl], v_out[sl] = _finish(*moments, rs[sl], None if ss is None else ss[sl])
        k_out[sl] = moments[0]
    return k_out, h_out, v_out


def _numpy_results(
    xs: FloatArray, ys: FloatArray, rs: FloatArray, ss: FloatArray | None, starts: IntArray, sizes: IntArray,
    k_out: IntArray, h_out: FloatArray, v_out: FloatArray,
) -> None:
    """:func:`_sorted_results` from the numpy kernels, finished block by block (while in cache)."""
    r2s = rs * rs
    for size in np.unique(sizes):
        size = int(size)
        group_starts = starts[sizes == size]
        if size <= SMALL_SNAPSHOT_MAX:
            per_block = max(1, BLOCK_ELEMENTS // (size * size))
            for b in range(0, group_starts.shape[0], per_block):
                idx = group_starts[b : b + per_block, None] + np.arange(size)
                k, sx, sy, sxx, syy, sxy = _moments_stacked(xs[idx], ys[idx], r2s[idx])
                flat = idx.reshape(-1)
                h, v = _finish(k.reshape(-1), sx.reshape(-1), sy.reshape(-1), sxx.reshape(-1), syy.reshape(-1),
                               sxy.reshape(-1), rs[flat], None if ss is None else ss[flat])
                k_out[flat] = k.reshape(-1)
                h_out[flat] = h
                v_out[flat] = v
        else:
            for s in group_starts:
                sl = slice(int(s), int(s) + size)
                moments = _moments_large(xs[sl], ys[sl], rs[sl])
                h_out[sl], v_out[sl] = _finish(*moments, rs[sl], None if ss is None else ss[sl])
                k_out[sl] = moments[0]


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


def compute_deci(
    points: npt.ArrayLike, radii: npt.ArrayLike, *, position_noise: npt.ArrayLike = 0.0, kernel: str | None = None,
) -> DeciResult:
    """DECI of one 2-D point cloud with per-point search radii.

    Parameters
    ----------
    points : array_like, shape (n, 2)
        Finite x, y coordinates (degrees for AIS snapshots; any length unit
        otherwise, the radii in the same unit).
    radii : float or array_like, shape (n,)
        Search radius of each point (a scalar applies to all). ``inf`` means
        every point; ``0`` gives ``h = 0``. Must not be NaN or negative.
    position_noise : float or array_like, shape (n,), optional
        Position uncertainty ``σ`` (a standard deviation, in the unit of
        ``points``) of each point's neighbourhood: ``σ² I`` is added to its
        covariance before the trace (``k = 2``) or the determinant
        (``k >= 3``) is taken (docs/method.md §11). Default 0, the thesis's
        index (bit for bit the result without the keyword). Finite, ``>= 0``.
    kernel : {"auto", "numba", "numpy"}, optional
        Which moments kernel to run (module docstring, "Kernels"); default the
        process's, :func:`kernel_in_use` (``engine.kernel``, or the
        ``DECI_ENGINE__KERNEL`` environment variable at import).

    Returns
    -------
    DeciResult
        ``index`` (DECI, ``None`` when ``n = 0``), and per point ``values``
        (deci), ``entropy`` (h, nats) and ``neighbours`` (k).

    Raises
    ------
    InputError
        (a ``ValueError``) for a non-``(n, 2)`` or non-finite ``points``,
        NaN, negative or mis-shaped ``radii``, or a negative, non-finite or
        mis-shaped ``position_noise``.
    ConfigError
        For an unknown ``kernel``, or ``numba`` when numba is not installed.

    Examples
    --------
    Three points, two of them within reach of each other:

    >>> res = compute_deci([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]], 2.0)
    >>> res.neighbours.tolist()
    [2, 2, 1]
    >>> h = 0.5 * math.log1p(ENTROPY_CONSTANT * 0.5 ** 2)   # trace of Σ is 0.5
    >>> bool(np.isclose(res.entropy[0], h)), res.values[2]
    (True, np.float64(0.0))
    >>> bool(np.isclose(res.index, 2 / h / 3))
    True

    Three collinear points have ``h = 0``; a position noise ``σ`` gives them
    ``det(Σ + σ² I) = σ² tr Σ + σ⁴``:

    >>> line = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    >>> compute_deci(line, 5.0).entropy.tolist()
    [0.0, 0.0, 0.0]
    >>> h = 0.5 * math.log1p(ENTROPY_CONSTANT * (0.1 ** 2 * 1.0 + 0.1 ** 4))   # tr Σ = var x = 1
    >>> bool(np.allclose(compute_deci(line, 5.0, position_noise=0.1).entropy, h))
    True

    An empty cloud has no index:

    >>> compute_deci(np.empty((0, 2)), 1.0).index is None
    True
    """
    pts = _check_points(points)
    n = pts.shape[0]
    r = _check_radii(radii, n)
    noise_var = _check_noise(position_noise, n)
    chosen = _kernel_for(kernel)
    if n == 0:
        empty = np.zeros(0)
        return DeciResult(None, empty, empty.copy(), np.zeros(0, dtype=np.int64))
    x = pts[:, 0].copy()
    y = pts[:, 1].copy()
    k, h, values = _sorted_results(x, y, r, noise_var, np.zeros(1, dtype=np.int64), np.array([n], dtype=np.int64),
                                   chosen)
    return DeciResult(_mean(values), values, h, k)


def compute_deci_batch(
    keys: npt.ArrayLike, x: npt.ArrayLike, y: npt.ArrayLike, radius: npt.ArrayLike,
    *, position_noise: npt.ArrayLike = 0.0, kernel: str | None = None,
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
    kernel : {"auto", "numba", "numpy"}, optional
        As in :func:`compute_deci`.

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
    x_all = np.asarray(x, dtype=np.float64)
    y_all = np.asarray(y, dtype=np.float64)
    if x_all.shape != (total,) or y_all.shape != (total,):
        _shape_error(total, x, y)
    finite = np.isfinite(x_all) & np.isfinite(y_all)
    if not np.all(finite):
        bad = int(np.count_nonzero(~finite))
        raise InputError(f"x/y must be finite; {bad} row(s) hold NaN or infinity",
                         details={"parameter": "x/y", "bad_rows": bad})
    r_all = _check_radii(radius, total, name="radius")
    s_all = _check_noise(position_noise, total)
    chosen = _kernel_for(kernel)

    if total == 0:
        return BatchResult(keys_arr[:0], np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0),
                           np.zeros(0, dtype=np.int64))

    if keys_arr.dtype.kind in "biuf" and bool(np.all(keys_arr[1:] >= keys_arr[:-1])):
        # Rows already sorted by key (a backfill's months are): the same snapshots in the same
        # row order as after the stable sort, without the gathers and scatters.
        starts = np.flatnonzero(np.r_[True, keys_arr[1:] != keys_arr[:-1]]).astype(np.int64, copy=False)
        sizes = np.diff(np.r_[starts, total]).astype(np.int64, copy=False)
        k_sorted, h_sorted, v_sorted = _sorted_results(
            np.ascontiguousarray(x_all), np.ascontiguousarray(y_all), np.ascontiguousarray(r_all), s_all,
            starts, sizes, chosen)
        index = np.add.reduceat(v_sorted, starts) / sizes
        return BatchResult(keys_arr[starts], index, sizes, v_sorted, h_sorted, k_sorted)

    order, starts, sizes = group_by_key(keys_arr)
    xs = x_all[order]
    ys = y_all[order]
    rs = r_all[order]
    ss = None if s_all is None else s_all[order]
    k_sorted, h_sorted, v_sorted = _sorted_results(xs, ys, rs, ss, starts, sizes, chosen)

    index = np.add.reduceat(v_sorted, starts) / sizes
    values = np.zeros(total)
    entropy = np.zeros(total)
    neighbours = np.zeros(total, dtype=np.int64)
    values[order] = v_sorted
    entropy[order] = h_sorted
    neighbours[order] = k_sorted
    return BatchResult(keys_arr[order[starts]], index, sizes, values, entropy, neighbours)


def _shape_error(total: int, x: npt.ArrayLike, y: npt.ArrayLike) -> NoReturn:
    raise InputError(
        f"x and y must have shape ({total},) like keys, got {np.asarray(x).shape} and {np.asarray(y).shape}",
        details={"parameter": "x/y"},
    )
