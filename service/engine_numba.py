"""The compiled neighbourhood-moments kernel of :mod:`service.engine` (numba, optional).

One pass over each snapshot, one row at a time, in registers: the same
neighbourhoods and the same six moments as the numpy kernels of
:mod:`service.engine` (the reference), with two shortcuts that change no
neighbourhood:

* a row whose radius is 0 only needs ``k`` (``h = 0`` by the method), so it
  counts its neighbours and sums nothing;
* a row whose radius reaches the farthest corner of the snapshot's bounding box
  has the whole snapshot as its neighbourhood. The moments of the whole
  snapshot are summed once per snapshot, over offsets from the snapshot's mean,
  and shared by every such row.

The corner test is exact, not approximate. The kernel's membership test is
``fl(fl(dx²) + fl(dy²)) <= fl(r²)`` with ``dx = fl(x_j - x_i)``. For every
``j`` of the snapshot ``|x_j - x_i| <= X_i = max(x_i - x_min, x_max - x_i)``,
and rounding to nearest is monotone and symmetric, so ``|fl(x_j - x_i)| <=
fl(X_i)``, ``fl(dx²) <= fl(fl(X_i)²)`` and likewise for ``y`` and the sum: the
corner's rounded squared distance bounds every member's, and ``corner <= r²``
implies that every point passes the test as written. No fused multiply-add is
allowed (numba does not contract without ``fastmath``), so both sides round
the same way.

The functions take the rows sorted by snapshot (``starts``, ``sizes``) and
write into the caller's output arrays; rows with ``wanted[i]`` false are left
untouched.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["dense_moments", "dense_deci", "row_entropy"]

ENTROPY_CONSTANT = (2.0 * np.pi * np.e) ** 2
"""``C = (2 π e)^2``, as :data:`service.engine.ENTROPY_CONSTANT` (the same double)."""

EPS = float(np.finfo(np.float64).eps)


@numba.njit(cache=True, nogil=True, error_model="numpy")  # type: ignore[untyped-decorator,unused-ignore]
def row_entropy(k: int, sx: float, sy: float, sxx: float, syy: float, sxy: float, r: float, s: float) -> float:
    """``h`` of one row from its moments: :func:`service.engine.entropy_from_moments` for one point.

    The same operations in the same order (including the resolved
    determinant of :func:`service.engine._resolved_det` and the noise term
    ``det Σ + s (tr Σ + s)``), so that the same moments give the same bits.
    """
    if k < 2 or not r > 0.0:
        return 0.0
    kl = float(k)
    mx = sx / kl
    my = sy / kl
    cxx = (sxx - sx * mx) / (kl - 1.0)
    cyy = (syy - sy * my) / (kl - 1.0)
    cxy = (sxy - sx * my) / (kl - 1.0)
    trace = cxx + cyy
    gamma = 2.0 * (kl + 4.0) * EPS / (kl - 1.0)
    exx = gamma * sxx
    eyy = gamma * syy
    exy = gamma * np.sqrt(sxx * syy)
    det = cxx * cyy - cxy * cxy
    bound = np.abs(cyy) * exx + np.abs(cxx) * eyy + 2.0 * np.abs(cxy) * exy
    if not det > bound:
        det = 0.0
    if s > 0.0:
        det = det + s * (trace + s)
        trace = trace + 2.0 * s
    arg = trace * trace if k == 2 else det
    return 0.5 * np.log1p(ENTROPY_CONSTANT * arg)


@numba.njit(cache=True, nogil=True, error_model="numpy")  # type: ignore[untyped-decorator,unused-ignore]
def dense_deci(
    x: np.ndarray, y: np.ndarray, r: np.ndarray, r2: np.ndarray, noise_var: np.ndarray,
    starts: np.ndarray, sizes: np.ndarray, wanted: np.ndarray,
    k: np.ndarray, h: np.ndarray, v: np.ndarray,
) -> None:
    """``k``, ``h`` and ``deci`` of every wanted row: :func:`dense_moments`, then :func:`row_entropy`.

    ``noise_var`` is the per-row ``s = σ²`` (zeros for the thesis's index).
    Outputs are written in place (``k`` int64, ``h`` and ``v`` float64); rows
    not wanted are left untouched.
    """
    total = x.shape[0]
    sx = np.zeros(total)
    sy = np.zeros(total)
    sxx = np.zeros(total)
    syy = np.zeros(total)
    sxy = np.zeros(total)
    dense_moments(x, y, r, r2, starts, sizes, wanted, k, sx, sy, sxx, syy, sxy)
    for i in range(total):
        if wanted[i]:
            hi = row_entropy(k[i], sx[i], sy[i], sxx[i], syy[i], sxy[i], r[i], noise_var[i])
            h[i] = hi
            v[i] = 1.0 / hi if hi > 0.0 else 0.0


@numba.njit(cache=True, nogil=True, error_model="numpy")  # type: ignore[untyped-decorator,unused-ignore]
def dense_moments(  # noqa: PLR0913, PLR0912, PLR0915  (one flat loop nest on purpose)
    x: np.ndarray, y: np.ndarray, r: np.ndarray, r2: np.ndarray,
    starts: np.ndarray, sizes: np.ndarray, wanted: np.ndarray,
    k: np.ndarray, sx: np.ndarray, sy: np.ndarray, sxx: np.ndarray, syy: np.ndarray, sxy: np.ndarray,
) -> None:
    """Moments ``k, sx, sy, sxx, syy, sxy`` of every wanted row, snapshot by snapshot.

    Parameters
    ----------
    x, y : ndarray of float64, shape (N,)
        Coordinates, rows sorted by snapshot.
    r, r2 : ndarray of float64, shape (N,)
        Radii and their squares ``r * r`` (computed by the caller, as the numpy
        kernels compute them).
    starts, sizes : ndarray of int64, shape (m,)
        First row and number of rows of each snapshot.
    wanted : ndarray of bool, shape (N,)
        Rows to compute.
    k, sx, sy, sxx, syy, sxy : ndarray, shape (N,)
        Outputs (int64 for ``k``). ``k`` is the neighbourhood size; the sums
        run over offsets from ``p_i`` for a partial neighbourhood, over
        offsets from the snapshot's mean for the whole snapshot, and are 0
        where ``r_i <= 0``.
    """
    for s in range(starts.shape[0]):
        a = starts[s]
        n = sizes[s]
        b = a + n
        x_min = x[a]
        x_max = x[a]
        y_min = y[a]
        y_max = y[a]
        for t in range(a + 1, b):
            x_min = min(x_min, x[t])
            x_max = max(x_max, x[t])
            y_min = min(y_min, y[t])
            y_max = max(y_max, y[t])
        whole_done = False
        w_sx = 0.0
        w_sy = 0.0
        w_sxx = 0.0
        w_syy = 0.0
        w_sxy = 0.0
        for i in range(a, b):
            if not wanted[i]:
                continue
            xi = x[i]
            yi = y[i]
            ri2 = r2[i]
            if not r[i] > 0.0:
                # h = 0 by the method: only the neighbourhood size is reported.
                count = 0
                for j in range(a, b):
                    dx = x[j] - xi
                    dy = y[j] - yi
                    if dx * dx + dy * dy <= ri2:
                        count += 1
                k[i] = count
                sx[i] = 0.0
                sy[i] = 0.0
                sxx[i] = 0.0
                syy[i] = 0.0
                sxy[i] = 0.0
                continue
            far_x = max(xi - x_min, x_max - xi)
            far_y = max(yi - y_min, y_max - yi)
            if far_x * far_x + far_y * far_y <= ri2:
                if not whole_done:
                    mean_x = 0.0
                    mean_y = 0.0
                    for j in range(a, b):
                        mean_x += x[j]
                        mean_y += y[j]
                    mean_x /= n
                    mean_y /= n
                    for j in range(a, b):
                        ux = x[j] - mean_x
                        uy = y[j] - mean_y
                        w_sx += ux
                        w_sy += uy
                        w_sxx += ux * ux
                        w_syy += uy * uy
                        w_sxy += ux * uy
                    whole_done = True
                k[i] = n
                sx[i] = w_sx
                sy[i] = w_sy
                sxx[i] = w_sxx
                syy[i] = w_syy
                sxy[i] = w_sxy
                continue
            count = 0
            a_x = 0.0
            a_y = 0.0
            a_xx = 0.0
            a_yy = 0.0
            a_xy = 0.0
            for j in range(a, b):
                dx = x[j] - xi
                dy = y[j] - yi
                # The mask as a factor 0 or 1, as the numpy kernels apply it: no branch to
                # mispredict, and the same products (adding a zero leaves a sum unchanged).
                m = 1.0 if dx * dx + dy * dy <= ri2 else 0.0
                dxm = dx * m
                dym = dy * m
                count += int(m)
                a_x += dxm
                a_y += dym
                a_xx += dxm * dx
                a_yy += dym * dy
                a_xy += dxm * dy
            k[i] = count
            sx[i] = a_x
            sy[i] = a_y
            sxx[i] = a_xx
            syy[i] = a_yy
            sxy[i] = a_xy
