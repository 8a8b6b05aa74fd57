"""Why a minute's DECI is what it is: each ship's share, neighbours and nearest ship.

DECI is the mean of per-ship ``1/h`` and heavy-tailed: one ship can carry
almost all of a minute's index. For one snapshot (the stored ``ships`` rows of
an area and minute):

* ``share_i = deci_i / Σ_j deci_j`` (0 for every ship when the sum is 0);
* ``neighbours_i``: the MMSIs of the other ships inside ship ``i``'s search
  radius, **exactly** as :mod:`service.engine` counts ``k_i``: in the
  engine's coordinates (``x_deg``, ``y_deg``), ``(x_j - x_i)² + (y_j - y_i)²
  <= r_i²`` with the same floating-point operations (inclusive; ``r = inf``
  takes every ship). So ``k_i = len(neighbours_i) + 1`` for every ship. For a
  ship with ``r = 0`` (not moving, or unknown speed or length) the engine still
  stores ``k`` = 1 + the ships at exactly its position (``d² <= 0``), though
  its ``h`` and ``deci`` are 0; ``neighbours`` lists those same ships, so the
  identity holds there too;
* ``nearest_m``: great-circle distance (haversine on a sphere of
  :data:`ingest.units.EARTH_RADIUS_M`) from ``(lon, lat)`` to the nearest
  other ship; ``None`` for a ship alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from ingest.errors import InputError
from ingest.units import EARTH_RADIUS_M

FloatArray = npt.NDArray[np.float64]

TOP_N: int = 5
"""Ships in ``top`` by default."""

SENTENCE_SHARE: float = 0.9
"""The sentence names the fewest top ships that carry at least this share."""


def haversine_m(lon1_deg, lat1_deg, lon2_deg, lat2_deg, *, earth_radius_m: float = EARTH_RADIUS_M):
    """Great-circle distance in metres (haversine), elementwise.

    >>> round(float(haversine_m(0.0, 0.0, 1.0, 0.0)), 3)
    111194.927
    """
    lon1, lat1, lon2, lat2 = (np.radians(np.asarray(a, dtype=np.float64)) for a in (lon1_deg, lat1_deg, lon2_deg, lat2_deg))
    a = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    return 2.0 * earth_radius_m * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def shares(deci: npt.ArrayLike) -> FloatArray:
    """``deci_i / Σ deci`` (all 0 when the sum is 0).

    >>> shares([1.0, 3.0, 0.0]).tolist()
    [0.25, 0.75, 0.0]
    """
    d = np.asarray(deci, dtype=np.float64)
    total = math.fsum(d.tolist())
    return d / total if total > 0 else np.zeros_like(d)


def neighbour_indices(
    x: npt.ArrayLike, y: npt.ArrayLike, radius: npt.ArrayLike, *, rows: Sequence[int] | None = None
) -> list[npt.NDArray[np.int64]]:
    """For each point (or each of ``rows``), the indices of the other points its ``k`` counts (engine rule,
    itself excluded).

    Parameters
    ----------
    x, y : array_like, shape (n,)
        Engine coordinates (``x_deg``, ``y_deg``).
    radius : array_like, shape (n,)
        Search radii in the same unit (``inf`` allowed).
    rows : sequence of int, optional
        Only these points (default: every one), in this order.

    Returns
    -------
    list of ndarray
        Sorted indices ``j != i`` with ``(x_j - x_i)² + (y_j - y_i)² <= r_i²``, one array per point (of ``rows``).
    """
    xs = np.asarray(x, dtype=np.float64)
    ys = np.asarray(y, dtype=np.float64)
    r = np.asarray(radius, dtype=np.float64)
    n = xs.shape[0]
    if ys.shape != (n,) or r.shape != (n,):
        raise InputError("x, y and radius must have the same shape (n,)", details={"shapes": [xs.shape, ys.shape, r.shape]})
    out: list[npt.NDArray[np.int64]] = []
    if n == 0:
        return out
    if rows is None and n <= DENSE_MAX_POINTS:
        return _dense_neighbours(xs, ys, r)
    tree = cKDTree(np.column_stack((xs, ys)))
    everyone = np.arange(n, dtype=np.int64)
    for i in range(n) if rows is None else rows:
        if math.isinf(r[i]):
            cand = everyone
        else:
            # Candidates with a margin, then the engine's exact test on the same offsets.
            cand = np.asarray(tree.query_ball_point((xs[i], ys[i]), r[i] * (1.0 + 1e-9)), dtype=np.int64)
        dx = xs[cand] - xs[i]
        dy = ys[cand] - ys[i]
        d2 = dx * dx
        d2 += dy * dy
        hit = cand[(d2 <= r[i] * r[i]) & (cand != i)]
        out.append(np.sort(hit))
    return out


DENSE_MAX_POINTS = 1024
"""Up to this many points, :func:`neighbour_indices` of every point tests every pair in blocks of rows
(the same arithmetic, so the same answer, without a tree query and a few array operations per point)."""
_DENSE_BLOCK_PAIRS = 1 << 20


def _dense_neighbours(xs: FloatArray, ys: FloatArray, r: FloatArray) -> list[npt.NDArray[np.int64]]:
    """:func:`neighbour_indices` of every point by the engine's test on every pair, a block of rows at a time.

    ``dx = x_j - x_i``, ``d2 = dx * dx + dy * dy`` and ``d2 <= r_i * r_i``,
    element by element as the per-point path computes them, so the hits are
    the same bits' answers (an infinite radius takes every point).
    """
    n = xs.shape[0]
    out: list[npt.NDArray[np.int64]] = []
    step = max(1, _DENSE_BLOCK_PAIRS // n)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        dx = xs[None, :] - xs[lo:hi, None]
        dy = ys[None, :] - ys[lo:hi, None]
        d2 = dx * dx
        d2 += dy * dy
        rb = r[lo:hi]
        hit = d2 <= (rb * rb)[:, None]
        hit[np.arange(hi - lo), np.arange(lo, hi)] = False
        i, j = np.nonzero(hit)  # row by row, columns ascending
        out.extend(np.split(j.astype(np.int64, copy=False), np.searchsorted(i, np.arange(1, hi - lo))))
    return out


def nearest_m(lon_deg: npt.ArrayLike, lat_deg: npt.ArrayLike, *, earth_radius_m: float = EARTH_RADIUS_M) -> FloatArray:
    """Great-circle metres from each ship to its nearest other ship (NaN for a ship alone)."""
    lon = np.asarray(lon_deg, dtype=np.float64)
    lat = np.asarray(lat_deg, dtype=np.float64)
    n = lon.shape[0]
    out = np.full(n, np.nan)
    if n < 2:
        return out
    # Nearest by chord on the unit sphere (monotonic in the great-circle distance), then haversine.
    lo, la = np.radians(lon), np.radians(lat)
    xyz = np.column_stack((np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)))
    _, idx = cKDTree(xyz).query(xyz, k=2)
    other = np.where(idx[:, 0] == np.arange(n), idx[:, 1], idx[:, 0])
    out[:] = haversine_m(lon, lat, lon[other], lat[other], earth_radius_m=earth_radius_m)
    return out


def _opt(x: Any) -> Any:
    if x is None:
        return None
    xf = float(x)
    return None if math.isnan(xf) else xf


@dataclass(frozen=True)
class Explanation:
    """The per-ship explanation of one snapshot, aligned with its input rows."""

    mmsi: npt.NDArray[np.int64]
    share: FloatArray
    deci: FloatArray
    k: npt.NDArray[np.int64]
    neighbours: tuple[tuple[int, ...], ...]
    """MMSIs inside each ship's search radius (itself excluded)."""
    nearest_m: FloatArray
    """NaN for a ship alone (``None`` in :meth:`ship_properties` and :meth:`top`)."""
    lon: FloatArray
    lat: FloatArray
    sog_knots: FloatArray
    length_m: FloatArray
    earth_radius_m: float = EARTH_RADIUS_M

    def ship_properties(self, i: int) -> dict[str, Any]:
        """``share``, ``neighbours`` and ``nearest_m`` of row ``i`` (the GeoJSON feature's new properties)."""
        return {
            "share": float(self.share[i]),
            "neighbours": list(self.neighbours[i]),
            "nearest_m": _opt(self.nearest_m[i]),
        }

    def top_indices(self, n: int = TOP_N) -> list[int]:
        """Rows of the up-to-``n`` ships of largest share (ties by MMSI); ships of share 0 are left out."""
        order = np.lexsort((self.mmsi, -self.share))
        return [int(i) for i in order[:n] if self.share[i] > 0]

    def top(self, n: int = TOP_N) -> list[dict[str, Any]]:
        """``[{mmsi, share, deci, k, neighbours, nearest_m, sog_knots, length_m}, ...]``, largest share first (JSON-able)."""
        return [
            {
                "mmsi": int(self.mmsi[i]),
                "share": float(self.share[i]),
                "deci": float(self.deci[i]),
                "k": int(self.k[i]),
                "neighbours": list(self.neighbours[i]),
                "nearest_m": _opt(self.nearest_m[i]),
                "sog_knots": _opt(self.sog_knots[i]),
                "length_m": _opt(self.length_m[i]),
            }
            for i in self.top_indices(n)
        ]

    def sentence(self) -> str:
        """One plain sentence on where this minute's DECI comes from, for the dashboard and the report.

        The fewest top ships (at most five) that carry at least 90 % of the
        DECI: ``"93 % of this minute's DECI comes from 2 ships 85 m apart near
        38.19 N 15.56 E"`` (the largest great-circle distance between them,
        and their mean position).
        """
        if self.mmsi.shape[0] == 0:
            return "No ships in this minute."
        top = self.top_indices(TOP_N)
        if not top:
            return (
                "No ship contributes to this minute's DECI: no moving ship has another within its search radius (DECI 0)."
            )
        chosen: list[int] = []
        carried = 0.0
        for i in top:
            chosen.append(i)
            carried += float(self.share[i])
            if carried >= SENTENCE_SHARE:
                break
        pct = share_in_words(carried)
        lat = float(np.mean(self.lat[chosen]))
        lon = float(np.mean(self.lon[chosen]))
        where = f"near {abs(lat):.2f} {'N' if lat >= 0 else 'S'} {abs(lon):.2f} {'E' if lon >= 0 else 'W'}"
        if len(chosen) == 1:
            text = f"{pct} of this minute's DECI comes from 1 ship (MMSI {int(self.mmsi[chosen[0]])}) {where}"
            return text[0].upper() + text[1:]
        span = max(
            float(haversine_m(self.lon[a], self.lat[a], self.lon[b], self.lat[b], earth_radius_m=self.earth_radius_m))
            for ai, a in enumerate(chosen)
            for b in chosen[ai + 1 :]
        )
        lead = "" if carried >= SENTENCE_SHARE else "the top "
        text = f"{pct} of this minute's DECI comes from {lead}{len(chosen)} ships {_metres(span)} apart {where}"
        return text[0].upper() + text[1:]


def share_in_words(share: float) -> str:
    """``93 %``; ``over 99 %`` just under 1; ``100 %`` only when exact; ``under 1 %`` above 0."""
    if share >= 1.0:
        return "100 %"
    if share > 0.99:
        return "over 99 %"
    if share < 0.01:
        return "under 1 %"
    return f"{math.floor(share * 100)} %"


def _metres(d_m: float) -> str:
    return f"{d_m / 1000:.1f} km" if d_m >= 10_000 else f"{d_m:.0f} m"


def explain_snapshot(
    *,
    mmsi: Sequence[int] | npt.ArrayLike,
    x_deg: npt.ArrayLike,
    y_deg: npt.ArrayLike,
    radius_deg: npt.ArrayLike,
    deci: npt.ArrayLike,
    k: npt.ArrayLike,
    lon: npt.ArrayLike,
    lat: npt.ArrayLike,
    sog_knots: npt.ArrayLike | None = None,
    length_m: npt.ArrayLike | None = None,
    earth_radius_m: float = EARTH_RADIUS_M,
    top_only: bool = False,
) -> Explanation:
    """The explanation of one snapshot (one area and minute) from its per-ship columns.

    Parameters
    ----------
    mmsi, x_deg, y_deg, radius_deg, deci, k, lon, lat : array_like, shape (n,)
        The stored ``ships`` columns of the snapshot (engine coordinates
        ``x_deg``/``y_deg`` and ``radius_deg``, the engine's ``deci`` and ``k``,
        positions ``lon``/``lat`` in degrees).
    sog_knots, length_m : array_like, optional
        For the ``top`` items (NaN = unknown).
    earth_radius_m : float
        Sphere radius for ``nearest_m``.
    top_only : bool
        Find the ``neighbours`` of the ships :meth:`Explanation.top` lists (the
        :data:`TOP_N` of largest share) only; the others' are left empty. Same
        ``top()`` and ``sentence()``, without one Python int per pair of ships
        inside a radius (tens of thousands in a busy minute).

    Returns
    -------
    Explanation
    """
    ids = np.asarray(mmsi, dtype=np.int64)
    n = ids.shape[0]

    def col(v: npt.ArrayLike | None) -> FloatArray:
        arr = np.full(n, np.nan) if v is None else np.asarray(v, dtype=np.float64)
        if arr.shape != (n,):
            raise InputError(f"every column must have shape ({n},) like mmsi, got {arr.shape}")
        return arr

    xs, ys, rs, d, lo, la = (col(v) for v in (x_deg, y_deg, radius_deg, deci, lon, lat))
    kk = np.asarray(k, dtype=np.int64)
    share = shares(d)
    if top_only:
        wanted = [int(i) for i in np.lexsort((ids, -share))[:TOP_N] if share[i] > 0]  # as top_indices()
        found = dict(zip(wanted, neighbour_indices(xs, ys, rs, rows=wanted), strict=True))
        neigh = tuple(tuple(ids[found[i]].tolist()) if i in found else () for i in range(n))
    else:
        neigh = tuple(tuple(ids[js].tolist()) for js in neighbour_indices(xs, ys, rs))
    return Explanation(
        mmsi=ids,
        share=share,
        deci=d,
        k=kk,
        neighbours=neigh,
        nearest_m=nearest_m(lo, la, earth_radius_m=earth_radius_m),
        lon=lo,
        lat=la,
        sog_knots=col(sog_knots),
        length_m=col(length_m),
        earth_radius_m=earth_radius_m,
    )


def explain_ships(ships: Any, *, earth_radius_m: float = EARTH_RADIUS_M, top_only: bool = False) -> Explanation:
    """:func:`explain_snapshot` of a frame of one snapshot's stored ``ships`` rows (``top_only``: see it)."""
    return explain_snapshot(
        mmsi=ships["mmsi"].to_numpy(),
        x_deg=ships["x_deg"].to_numpy(),
        y_deg=ships["y_deg"].to_numpy(),
        radius_deg=ships["radius_deg"].to_numpy(),
        deci=ships["deci"].to_numpy(),
        k=ships["k"].to_numpy(),
        lon=ships["lon"].to_numpy(),
        lat=ships["lat"].to_numpy(),
        sog_knots=ships["sog_knots"].to_numpy(dtype=np.float64) if "sog_knots" in ships else None,
        length_m=ships["length_m"].to_numpy(dtype=np.float64) if "length_m" in ships else None,
        earth_radius_m=earth_radius_m,
        top_only=top_only,
    )
