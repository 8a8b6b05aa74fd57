"""DEDA: the entropy-based deviation analysis of two 3-D point clouds (docs/method.md §12).

For a reference (model) cloud ``A`` and a test cloud ``B`` in the same length
unit, and one search radius ``r`` (same unit):

* ``N_i = {j : ||p_j - p_i|| <= r}`` (inclusive, ``i`` included), ``k_i = |N_i|``;
* ``Σ_i`` is the 3 × 3 sample covariance (divisor ``k - 1``) of ``N_i``;
* ``h_i = ½ log1p((2 π e)³ det Σ_i)`` (Eq. 17, ``N = 3``), and ``h_i = 0``
  when ``k_i <= 3`` (Eq. 18) or when ``det Σ_i`` is within its rounding-error
  bound of 0 (a planar neighbourhood);
* ``H(P) = Σ_i h_i`` (Eq. 12); ``H_sep = (H(A) + H(B)) / (|A| + |B|)`` with each
  cloud's ``h_i`` taken within that cloud alone (Eq. 13);
  ``H_J = H(A ∪ B) / |A ∪ B|`` (Eq. 14); ``Q = H_J - H_sep`` (Eq. 15);
* per joint point ``q_i = h_i(joint) - h_i(own cloud)`` (Eq. 16); a point
  present in both clouds has as "own" entropy the mean of its two.

``A ∪ B`` is the union of multisets: a point present in both clouds (the same
three coordinates, exactly) appears once; a point repeated ``a`` times in ``A``
and ``b`` times in ``B`` appears ``max(a, b)`` times. Each cloud is then exactly
the joint rows it is a member of, so one enumeration of the joint cloud's
neighbour pairs gives all three sets of neighbourhoods, and a cloud compared
with itself gives ``Q = 0`` and every ``q_i = 0`` bit for bit.

Numerics
--------
As in the 2-D engine (:mod:`service.engine`): moments are sums over the
offsets ``u_j = p_j - p_i`` from the point itself, never over raw
coordinates, and a determinant that is not larger than a bound on its own
floating-point error is 0 (see :func:`_resolved_det3`). ``log1p`` keeps a tiny
``C det Σ``. The 3-D kernel is separate from the 2-D one: DECI's kernel is
specialised to five named moment arrays and dense stacked blocks of 20-40
ships; a dimension-generic kernel would add array indirection to that hot
path, and DEDA's neighbourhoods come from k-d tree pairs only.

Layout
------
The joint cloud is put in the leaf order of a :class:`scipy.spatial.cKDTree`
(nearby points are nearby in memory), then processed in chunks of
consecutive points: each chunk's pairs within ``r`` come from a dual-tree
search against the whole cloud, and its moments from ``np.bincount``. Memory
stays at a few hundred MiB whatever the cloud's size.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from ingest.errors import InputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

ENTROPY_CONSTANT_3D: float = (2.0 * math.pi * math.e) ** 3
"""``C = (2 π e)^3``, the 3-D normal-entropy constant of Eq. 17."""

PAIRS_PER_CHUNK: int = 2_000_000
"""Neighbour pairs aimed at per chunk (bounds the memory of one step)."""

MODEL, TEST, BOTH = 1, 2, 3
"""Values of :attr:`DedaResult.origin`: bit 1 = in the model, bit 2 = in the test cloud."""

Moments3 = tuple[IntArray, FloatArray, FloatArray]
"""``k`` (n,), ``s`` (n, 3) sums of offsets, ``S`` (n, 6) sums of products xx, yy, zz, xy, xz, yz."""


@dataclass(frozen=True)
class DedaResult:
    """DEDA of a test cloud against a model cloud at one radius.

    Attributes
    ----------
    radius : float
        Search radius, in the clouds' length unit.
    Q : float
        Quality index ``H_J - H_sep`` (Eq. 15), nats per point; 0 is a perfect match.
    h_sep, h_joint : float
        ``H_sep`` (Eq. 13) and ``H_J`` (Eq. 14), nats per point.
    n_model, n_test, n_joint : int
        Points of the model, of the test cloud and of their union.
    total_model, total_test, total_joint : float
        ``H(A)``, ``H(B)``, ``H(A ∪ B)`` (Eq. 12), nats.
    points : ndarray, shape (n_joint, 3)
        The joint cloud.
    origin : ndarray of uint8, shape (n_joint,)
        ``MODEL`` (1), ``TEST`` (2) or ``BOTH`` (3) per joint point.
    entropy_joint, entropy_own, q : ndarray, shape (n_joint,)
        Per joint point ``h_i`` in the joint cloud, in its own cloud (mean of
        the two for a point in both), and ``q_i`` (Eq. 16), nats.
    neighbours_joint : ndarray of int64, shape (n_joint,)
        ``k_i`` in the joint cloud (the point itself included).
    entropy_model, entropy_test : ndarray, shapes (n_model,), (n_test,)
        ``h_i`` of every input point within its own cloud, in input order.
    model_row, test_row : ndarray of int64, shapes (n_model,), (n_test,)
        The joint row of every input point.
    """

    radius: float
    Q: float
    h_sep: float
    h_joint: float
    n_model: int
    n_test: int
    n_joint: int
    total_model: float
    total_test: float
    total_joint: float
    points: FloatArray
    origin: npt.NDArray[np.uint8]
    entropy_joint: FloatArray
    entropy_own: FloatArray
    q: FloatArray
    neighbours_joint: IntArray
    entropy_model: FloatArray
    entropy_test: FloatArray
    model_row: IntArray
    test_row: IntArray

    @property
    def q_test(self) -> FloatArray:
        """``q_i`` of every test point, in input order (the joint row's ``q``)."""
        return self.q[self.test_row]

    def summary(self) -> dict[str, float | int]:
        """The JSON line of ``deci deda``: radius, Q, H_sep, H_joint, n_model, n_test."""
        return {
            "radius": self.radius, "Q": self.Q, "H_sep": self.h_sep, "H_joint": self.h_joint,
            "n_model": self.n_model, "n_test": self.n_test,
        }


# --------------------------------------------------------------------------- validation


def check_cloud(points: npt.ArrayLike, name: str) -> FloatArray:
    """``points`` as a C-contiguous ``(n, 3)`` float64 array, ``n >= 1``, all finite; else InputError."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        hint = " (2-D points: DEDA needs x, y and z)" if arr.ndim == 2 and arr.shape[1] == 2 else ""
        raise InputError(
            f"{name} must be an (n, 3) array of x, y, z; got shape {arr.shape}{hint}",
            details={"parameter": name, "shape": list(arr.shape)},
        )
    if arr.shape[0] == 0:
        raise InputError(f"{name} is empty: DEDA needs at least one point", details={"parameter": name})
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise InputError(
            f"{name} must be finite; {bad.size} row(s) hold NaN or infinity (first: row {int(bad[0])})",
            details={"parameter": name, "bad_rows": int(bad.size)},
        )
    return np.ascontiguousarray(arr)


def check_radius(radius: float) -> float:
    """A finite radius ``> 0``; else InputError."""
    try:
        r = float(radius)
    except (TypeError, ValueError):
        raise InputError(f"radius must be a number, got {radius!r}", details={"parameter": "radius"}) from None
    if not math.isfinite(r) or r <= 0:
        raise InputError(f"radius must be finite and > 0, got {radius!r}", details={"parameter": "radius"})
    return r


# --------------------------------------------------------------------------- the formula


def entropy_from_moments3(k: IntArray, s: FloatArray, S: FloatArray) -> FloatArray:
    """Per-point ``h`` (nats) from the moments of offsets ``p_j - p_i`` (Eq. 17-18, ``N = 3``).

    Parameters
    ----------
    k : ndarray of int, shape (n,)
        Neighbourhood sizes.
    s : ndarray, shape (n, 3)
        Sums of the offsets ``dx, dy, dz``.
    S : ndarray, shape (n, 6)
        Sums of ``dx², dy², dz², dx·dy, dx·dz, dy·dz``.

    Returns
    -------
    ndarray
        ``½ log1p(C det Σ)`` where ``k >= 4`` and ``det Σ`` is resolved, else 0.

    Examples
    --------
    Four corners of a unit tetrahedron: ``det Σ = det(I - J/4) / 3³ = 1/108``.

    >>> u = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> s = u.sum(axis=0)[None, :]
    >>> S = np.array([[1.0, 1.0, 1.0, 0.0, 0.0, 0.0]])
    >>> h = entropy_from_moments3(np.array([4]), s, S)
    >>> bool(np.isclose(h[0], 0.5 * math.log1p(ENTROPY_CONSTANT_3D / 108)))
    True
    """
    h = np.zeros(k.shape, dtype=np.float64)
    live = k >= 4
    if not np.any(live):
        return h
    kl = k[live].astype(np.float64)
    sl = s[live]
    Sl = S[live]
    m = sl / kl[:, None]
    d = kl - 1.0
    cxx = (Sl[:, 0] - sl[:, 0] * m[:, 0]) / d
    cyy = (Sl[:, 1] - sl[:, 1] * m[:, 1]) / d
    czz = (Sl[:, 2] - sl[:, 2] * m[:, 2]) / d
    cxy = (Sl[:, 3] - sl[:, 0] * m[:, 1]) / d
    cxz = (Sl[:, 4] - sl[:, 0] * m[:, 2]) / d
    cyz = (Sl[:, 5] - sl[:, 1] * m[:, 2]) / d
    det = _resolved_det3(kl, Sl, cxx, cyy, czz, cxy, cxz, cyz)
    h[live] = 0.5 * np.log1p(ENTROPY_CONSTANT_3D * det)
    return h


def _resolved_det3(
    kl: FloatArray, S: FloatArray,
    cxx: FloatArray, cyy: FloatArray, czz: FloatArray, cxy: FloatArray, cxz: FloatArray, cyz: FloatArray,
) -> FloatArray:
    """``det Σ``, or 0 where it is not larger than its own rounding-error bound.

    As in 2-D (:func:`service.engine._resolved_det`), entry ``(a, b)`` of
    ``Σ`` carries an absolute error of at most ``e_ab = γ sqrt(S_aa S_bb)``
    with ``γ = 2 (k + 4) ε / (k - 1)``. The determinant is the signed sum of
    six products of three entries, ``cxx cyy czz + 2 cxy cxz cyz - cxx cyz² -
    cyy cxz² - czz cxy²``; each product ``c1 c2 c3`` moves by at most
    ``(|c1| + e1)(|c2| + e2)(|c3| + e3) - |c1 c2 c3|`` under those errors
    (exactly, not only to first order, so a collinear neighbourhood, whose
    cofactors vanish too, is covered), and evaluating the sum rounds by at
    most ``8 ε`` times the sum of the products' magnitudes. A determinant not
    above the total is 0: the neighbourhood is planar as far as the data can
    say, and Eq. 18 gives it ``h = 0``. A negative one is 0 for the same reason.
    """
    eps = np.finfo(np.float64).eps
    gamma = 2.0 * (kl + 4.0) * eps / (kl - 1.0)
    rx, ry, rz = np.sqrt(S[:, 0]), np.sqrt(S[:, 1]), np.sqrt(S[:, 2])
    exx, eyy, ezz = gamma * S[:, 0], gamma * S[:, 1], gamma * S[:, 2]
    exy, exz, eyz = gamma * rx * ry, gamma * rx * rz, gamma * ry * rz
    axx, ayy, azz, axy, axz, ayz = (np.abs(c) for c in (cxx, cyy, czz, cxy, cxz, cyz))
    terms = (
        (1.0, (axx, exx), (ayy, eyy), (azz, ezz)),
        (2.0, (axy, exy), (axz, exz), (ayz, eyz)),
        (1.0, (axx, exx), (ayz, eyz), (ayz, eyz)),
        (1.0, (ayy, eyy), (axz, exz), (axz, exz)),
        (1.0, (azz, ezz), (axy, exy), (axy, exy)),
    )
    bound = np.zeros_like(cxx)
    for weight, (a1, e1), (a2, e2), (a3, e3) in terms:
        exact = a1 * a2 * a3
        bound += weight * (((a1 + e1) * (a2 + e2) * (a3 + e3) - exact) + 8.0 * eps * exact)
    det = cxx * (cyy * czz - cyz * cyz) - cxy * (cxy * czz - cyz * cxz) + cxz * (cxy * cyz - cyy * cxz)
    return np.where(det > bound, det, 0.0)


# --------------------------------------------------------------------------- the union


@dataclass(frozen=True)
class _Joint:
    points: FloatArray  # (n, 3), in k-d tree leaf order
    in_model: BoolArray
    in_test: BoolArray
    model_row: IntArray
    test_row: IntArray
    tree: cKDTree


def _union(model: FloatArray, test: FloatArray) -> _Joint:
    """Multiset union of the two clouds (exact duplicates matched once), in k-d tree leaf order."""
    na, nb = model.shape[0], test.shape[0]
    pts = np.concatenate((model, test))
    label = np.r_[np.zeros(na, dtype=np.int64), np.ones(nb, dtype=np.int64)]
    order = np.lexsort((np.arange(na + nb), label, pts[:, 2], pts[:, 1], pts[:, 0]))
    sp = pts[order]
    sl = label[order]
    new_point = np.r_[True, np.any(sp[1:] != sp[:-1], axis=1)]
    group = np.cumsum(new_point) - 1
    new_run = new_point | np.r_[True, sl[1:] != sl[:-1]]
    run_start = np.maximum.accumulate(np.where(new_run, np.arange(sp.shape[0]), 0))
    rank = np.arange(sp.shape[0]) - run_start
    # rows with the same point and the same rank within their cloud are one joint point
    order2 = np.lexsort((sl, rank, group))
    g2, r2 = group[order2], rank[order2]
    new_row = np.r_[True, (g2[1:] != g2[:-1]) | (r2[1:] != r2[:-1])]
    row = np.cumsum(new_row) - 1
    n = int(row[-1]) + 1
    src = order[order2]  # index into pts of each element in this order
    joint = pts[src[new_row]]
    lab2 = sl[order2]
    in_model = np.zeros(n, dtype=bool)
    in_test = np.zeros(n, dtype=bool)
    in_model[row[lab2 == 0]] = True
    in_test[row[lab2 == 1]] = True
    owner = np.empty(na + nb, dtype=np.int64)
    owner[src] = row

    tree0 = cKDTree(joint)
    leaf = np.asarray(tree0.indices, dtype=np.int64)
    inverse = np.empty(n, dtype=np.int64)
    inverse[leaf] = np.arange(n)
    points = np.ascontiguousarray(joint[leaf])
    return _Joint(
        points=points, in_model=in_model[leaf], in_test=in_test[leaf],
        model_row=inverse[owner[:na]], test_row=inverse[owner[na:]], tree=cKDTree(points),
    )


# --------------------------------------------------------------------------- the kernel


def _accumulate(i: IntArray, u: FloatArray, n: int) -> Moments3:
    """``k, s, S`` of ``n`` rows from pairs: row index ``i`` and offset ``u`` (m, 3)."""
    k = np.bincount(i, minlength=n).astype(np.int64)
    s = np.empty((n, 3))
    S = np.empty((n, 6))
    ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
    for c, w in enumerate((ux, uy, uz)):
        s[:, c] = np.bincount(i, weights=w, minlength=n)
    for c, w in enumerate((ux * ux, uy * uy, uz * uz, ux * uy, ux * uz, uy * uz)):
        S[:, c] = np.bincount(i, weights=w, minlength=n)
    return k, s, S


def _first_step(joint: _Joint, search: float) -> int:
    """Points of the first chunk: ``PAIRS_PER_CHUNK`` over the largest neighbourhood of a spread sample.

    Later chunks follow the pairs per point actually met, so a radius that takes
    in much of the cloud makes small chunks instead of a pair list too large
    for memory.
    """
    n = joint.points.shape[0]
    sample = joint.points[np.linspace(0, n - 1, num=min(n, 512)).astype(np.int64)]
    counts = np.asarray(joint.tree.query_ball_point(sample, search, return_length=True))
    return int(max(1, min(n, PAIRS_PER_CHUNK // max(1, int(counts.max())))))


def _entropies(
    joint: _Joint, radius: float, progress: Callable[[int], None] | None = None
) -> tuple[FloatArray, IntArray, FloatArray, FloatArray]:
    """Per joint row: ``h`` in the joint cloud, its ``k``, ``h`` in the model, ``h`` in the test cloud."""
    pts = joint.points
    n = pts.shape[0]
    r2 = radius * radius
    search = radius * (1.0 + 1e-9)  # candidates; the inclusive test below decides
    h_joint = np.zeros(n)
    k_joint = np.zeros(n, dtype=np.int64)
    h_model = np.zeros(n)
    h_test = np.zeros(n)
    start = 0
    step = _first_step(joint, search)
    while start < n:
        stop = min(n, start + step)
        chunk = cKDTree(pts[start:stop])
        pairs = chunk.sparse_distance_matrix(joint.tree, search, output_type="ndarray")
        i = pairs["i"].astype(np.int64)
        j = pairs["j"].astype(np.int64)
        u = pts[j] - pts[start + i]
        keep = np.einsum("ij,ij->i", u, u) <= r2
        if not keep.all():
            i, j, u = i[keep], j[keep], u[keep]
        m = stop - start
        k, s, S = _accumulate(i, u, m)
        h_joint[start:stop] = entropy_from_moments3(k, s, S)
        k_joint[start:stop] = k
        for member, out in ((joint.in_model, h_model), (joint.in_test, h_test)):
            sel = member[start + i] & member[j]
            own = member[start:stop]
            if sel.all():
                k2, s2, S2 = k, s, S
            else:
                k2, s2, S2 = _accumulate(i[sel], u[sel], m)
            out[start:stop] = np.where(own, entropy_from_moments3(k2, s2, S2), 0.0)
        if progress is not None:
            progress(m)
        start = stop
        per_point = max(1.0, i.shape[0] / m)
        step = int(max(1, min(n, PAIRS_PER_CHUNK / per_point)))
    return h_joint, k_joint, h_model, h_test


# --------------------------------------------------------------------------- public API


def deviation_sweep(
    model: npt.ArrayLike, test: npt.ArrayLike, radii: Sequence[float],
    *, progress: Callable[[int], None] | None = None,
) -> list[DedaResult]:
    """:func:`deviation` at several radii, sharing the union and the k-d tree.

    ``progress``, if given, is called with the number of joint points done,
    chunk by chunk (``len(radii) * n_joint`` in all).
    """
    a = check_cloud(model, "model")
    b = check_cloud(test, "test")
    rs = [check_radius(r) for r in radii]
    if not rs:
        raise InputError("radii: give at least one radius", details={"parameter": "radii"})
    joint = _union(a, b)
    origin = (joint.in_model.astype(np.uint8) * MODEL) | (joint.in_test.astype(np.uint8) * TEST)
    out = []
    for r in rs:
        h_j, k_j, h_m, h_t = _entropies(joint, r, progress)
        both = joint.in_model & joint.in_test
        own = np.where(both, 0.5 * (h_m + h_t), np.where(joint.in_model, h_m, h_t))
        ent_model = h_m[joint.model_row]
        ent_test = h_t[joint.test_row]
        # in joint order like total_joint (non-members hold 0), so a self-comparison is exact
        total_model = float(np.sum(h_m))
        total_test = float(np.sum(h_t))
        total_joint = float(np.sum(h_j))
        na, nb, nj = a.shape[0], b.shape[0], joint.points.shape[0]
        h_sep = (total_model + total_test) / (na + nb)
        h_joint = total_joint / nj
        out.append(DedaResult(
            radius=r, Q=h_joint - h_sep, h_sep=h_sep, h_joint=h_joint,
            n_model=na, n_test=nb, n_joint=nj,
            total_model=total_model, total_test=total_test, total_joint=total_joint,
            points=joint.points, origin=origin, entropy_joint=h_j, entropy_own=own, q=h_j - own,
            neighbours_joint=k_j, entropy_model=ent_model, entropy_test=ent_test,
            model_row=joint.model_row, test_row=joint.test_row,
        ))
    return out


def deviation(model: npt.ArrayLike, test: npt.ArrayLike, radius: float) -> DedaResult:
    """DEDA quality index of a test cloud against a model cloud (Eq. 12-16).

    Parameters
    ----------
    model, test : array_like, shape (n, 3)
        Finite x, y, z of the reference and of the produced part's scan, in
        one length unit (millimetres in the thesis). Neither may be empty.
    radius : float
        Search radius in that unit, finite and ``> 0`` (the thesis sweeps
        1.5-3.5 mm).

    Returns
    -------
    DedaResult
        ``Q``, ``h_sep``, ``h_joint`` (nats per point), per joint point ``q``
        and the entropies, and the joint row of every input point.

    Raises
    ------
    InputError
        (a ``ValueError``) for a cloud that is not ``(n, 3)``, empty or not
        finite, or a radius that is not finite and ``> 0``.

    Examples
    --------
    A cloud against itself gives ``Q = 0`` and every ``q_i = 0``:

    >>> rng = np.random.default_rng(0)
    >>> cloud = rng.normal(size=(200, 3))
    >>> same = deviation(cloud, cloud, 1.0)
    >>> same.Q, bool(np.all(same.q == 0)), same.n_joint
    (0.0, True, 200)

    Moved by half a unit, it does not match any more:

    >>> moved = deviation(cloud, cloud + [0.5, 0.0, 0.0], 1.0)
    >>> moved.n_joint, bool(moved.Q > 0.01)
    (400, True)
    """
    return deviation_sweep(model, test, [radius])[0]
