"""Per-ship state over time: the report interval ``t`` and the latest static data (docs/method.md §5, §6).

Both are *causal*: a question asked "at time ``E``" uses only reports before
``E`` (positions) or at or before ``E`` (statics), so a live worker that keeps
the last :func:`ingest.snapshots.history_ms` of positions and the latest
static per ship gets the same numbers as a batch backfill of the whole file.

Everything is columnar: a :class:`PositionHistory` or :class:`StaticHistory`
is built once from a frame (sorted by ship, then time, then arrival, with a
stable sort so that ties keep the order received) and answers many
``(mmsi, time)`` questions with :func:`numpy.searchsorted` on a combined
``(ship, time)`` key and prefix sums.

Choices where the thesis is silent
----------------------------------
* A gap counts when both its reports have timestamps in the window
  ``[E - interval_window_s, E)``; a gap is used when ``0 < gap <= max_gap_s``
  (equal timestamps give no gap; a gap of exactly ``max_gap_s`` is kept).
* The nominal fallback uses the ship's last report before ``E`` (ties: the
  last received), wherever it was.
* Unknown SOG in the fallback: Class A at anchor or moored (nav status 1 or
  5) gets 180 s, other Class A 10 s (the 0-14 kn rate, the most common);
  Class B 30 s (its moving rate). Such a ship has ``r = 0`` anyway (unknown
  speed), so the choice only shows in the stored ``interval_s``.
  A report with no class (neither "A" nor "B") is treated as Class A.
* Length (docs/method.md §6): the most recent *length report* at or before ``E``:
  a static with a length, or one that sends dimensions (``to_bow`` and
  ``to_stern``) even if they are 0, which then means "unknown" and does
  replace an older length. A static that carries no dimensions at all (a
  type 24 part A, an export row with an empty Length) is not a length
  report and leaves the known length as it is. ``default_length_m > 0`` is
  given to ships whose length is unknown.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt
import pandas as pd

from ingest.errors import InputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

MOORED_NAV_STATUS = (1, 5)
"""ITU-R M.1371 navigational status: 1 at anchor, 5 moored."""


def nominal_interval_s(
    ship_class: npt.ArrayLike, sog_knots: npt.ArrayLike, nav_status: npt.ArrayLike
) -> FloatArray:
    """Nominal reporting interval of ITU-R M.1371 (docs/method.md §5), vectorised.

    Parameters
    ----------
    ship_class : array_like of str, shape (n,)
        ``"A"`` or ``"B"`` (anything else is taken as Class A).
    sog_knots : array_like, shape (n,)
        Speed over ground, NaN unknown.
    nav_status : array_like of int, shape (n,)
        Navigational status, -1 unknown.

    Returns
    -------
    ndarray, shape (n,)
        Seconds: Class A at anchor/moored and SOG <= 3 kn: 180; SOG <= 14: 10;
        <= 23: 6; above: 2. Class B: SOG <= 2: 180, else 30.

    Examples
    --------
    >>> nominal_interval_s(["A", "A", "A", "A", "B", "B"], [0.5, 12, 20, 30, 1, 8], [1, 0, 0, 0, -1, -1]).tolist()
    [180.0, 10.0, 6.0, 2.0, 180.0, 30.0]
    """
    cls = np.asarray(ship_class, dtype=object)
    sog = np.asarray(sog_knots, dtype=np.float64)
    nav = np.asarray(nav_status, dtype=np.int64)
    is_b = cls == "B"
    moored = np.isin(nav, MOORED_NAV_STATUS)
    unknown = np.isnan(sog)
    with np.errstate(invalid="ignore"):
        a = np.select(
            [moored & (unknown | (sog <= 3.0)), unknown | (sog <= 14.0), sog <= 23.0],
            [180.0, 10.0, 6.0],
            default=2.0,
        )
        b = np.where(~unknown & (sog <= 2.0), 180.0, 30.0)
    return np.where(is_b, b, a).astype(np.float64)


class _ShipTimeIndex:
    """Rows sorted by (ship, time, arrival) with a combined int64 search key."""

    def __init__(self, mmsi: npt.ArrayLike, time_ms: npt.ArrayLike) -> None:
        mmsi_a = np.asarray(mmsi, dtype=np.int64)
        time_a = np.asarray(time_ms, dtype=np.int64)
        if mmsi_a.shape != time_a.shape or mmsi_a.ndim != 1:
            raise InputError("mmsi and time_ms must be 1-D arrays of one length", details={"parameter": "mmsi"})
        self.ships, codes = np.unique(mmsi_a, return_inverse=True)
        self.n = mmsi_a.shape[0]
        if self.n:
            self.t0 = int(time_a.min())
            self.stride = int(time_a.max()) - self.t0 + 2
        else:
            self.t0, self.stride = 0, 2
        if len(self.ships) and (len(self.ships) + 1) * self.stride >= 2**62:
            raise InputError(
                "time span times ship count too large for one history: build it per chunk of time",
                details={"parameter": "time_ms"},
            )
        key = codes.astype(np.int64) * self.stride + (time_a - self.t0)
        self.order = np.argsort(key, kind="stable")
        self.key = key[self.order]
        self.codes = codes[self.order].astype(np.int64)
        self.time_ms = time_a[self.order]

    def code_of(self, mmsi: npt.ArrayLike) -> IntArray:
        """Ship code of each MMSI, -1 when the ship has no row."""
        m = np.asarray(mmsi, dtype=np.int64)
        if not len(self.ships):
            return np.full(m.shape, -1, dtype=np.int64)
        pos = np.searchsorted(self.ships, m)
        pos_c = np.minimum(pos, len(self.ships) - 1)
        return np.where(self.ships[pos_c] == m, pos_c, -1).astype(np.int64)

    def search(self, codes: IntArray, time_ms: npt.ArrayLike, side: Literal["left", "right"]) -> IntArray:
        """``searchsorted`` of ``(code, time)``; the time is clipped into the ship's block.

        Offsets of stored rows are in ``[0, stride - 2]``, so a query offset
        clipped to ``-1`` (before every row) or ``stride - 1`` (after every
        row) still lands at the start or the end of the ship's own block.
        """
        q = np.clip(np.asarray(time_ms, dtype=np.int64) - self.t0, -1, self.stride - 1)
        return np.searchsorted(self.key, np.maximum(codes, 0) * self.stride + q, side=side).astype(np.int64)

    def block_start(self, codes: IntArray) -> IntArray:
        return np.searchsorted(self.key, np.maximum(codes, 0) * self.stride, side="left").astype(np.int64)


class PositionHistory:
    """Valid position reports of many ships, for report intervals at many times.

    Parameters
    ----------
    positions : DataFrame
        ``POSITION_COLUMNS`` rows (at least ``time_ms``, ``mmsi``,
        ``sog_knots``, ``nav_status``, ``ship_class``), duplicates already
        removed (equal timestamps give no gap anyway).
    """

    def __init__(self, positions: pd.DataFrame) -> None:
        self.index = _ShipTimeIndex(positions["mmsi"].to_numpy(), positions["time_ms"].to_numpy())
        self.positions = positions
        idx = self.index
        t = idx.time_ms
        gap = np.zeros(idx.n, dtype=np.int64)
        if idx.n > 1:
            gap[1:] = np.where(idx.codes[1:] == idx.codes[:-1], t[1:] - t[:-1], 0)
        self._gap_ms = gap

    @property
    def order(self) -> IntArray:
        """Row positions of ``positions`` in (ship, time, arrival) order."""
        return self.index.order

    def last_before(self, mmsi: npt.ArrayLike, end_ms: npt.ArrayLike) -> IntArray:
        """Sorted position of each ship's last report with ``time_ms < end_ms`` (ties: last received), -1 if none."""
        idx = self.index
        codes = idx.code_of(mmsi)
        hi = idx.search(codes, end_ms, "left")
        found = (codes >= 0) & (hi > idx.block_start(codes))
        return np.where(found, hi - 1, -1)

    def interval_s(
        self,
        mmsi: npt.ArrayLike,
        end_ms: npt.ArrayLike,
        *,
        interval_window_s: float = 600.0,
        max_gap_s: float = 600.0,
        fallback: bool = True,
    ) -> FloatArray:
        """Mean report interval ``t`` of each ship at each time (docs/method.md §5).

        Parameters
        ----------
        mmsi, end_ms : array_like of int, shape (q,)
            The ships and the ends ``E`` (unix ms) of their trailing windows
            ``[E - interval_window_s, E)``.
        interval_window_s, max_gap_s : float
            Window length and the longest gap that still counts, in seconds.
        fallback : bool, optional
            With no usable gap, give the nominal ITU-R M.1371 interval of the
            ship's last report before ``E`` (default); else NaN.

        Returns
        -------
        ndarray, shape (q,)
            Seconds; NaN for a ship with no report before ``E`` (or no gap
            and ``fallback=False``).
        """
        if interval_window_s <= 0 or max_gap_s <= 0:
            raise InputError("interval_window_s and max_gap_s must be > 0", details={"parameter": "interval_window_s"})
        idx = self.index
        end = np.asarray(end_ms, dtype=np.int64)
        codes = idx.code_of(mmsi)
        window_ms = int(round(interval_window_s * 1000))
        lo = idx.search(codes, end - window_ms, "left")
        hi = idx.search(codes, end, "left")
        gap = self._gap_ms
        usable = (gap > 0) & (gap <= max_gap_s * 1000.0)
        csum = np.concatenate(([0], np.cumsum(np.where(usable, gap, 0))))
        ccnt = np.concatenate(([0], np.cumsum(usable)))
        # gaps j with lo < j < hi have both ends in the window
        first = np.minimum(lo + 1, hi)
        total = csum[hi] - csum[first]
        count = ccnt[hi] - ccnt[first]
        out = np.full(end.shape, np.nan)
        has = (codes >= 0) & (count > 0)
        out[has] = total[has] / count[has] / 1000.0
        if fallback:
            need = (codes >= 0) & ~has
            if np.any(need):
                last = self.last_before(np.asarray(mmsi, dtype=np.int64)[need], end[need])
                ok = last >= 0
                rows = idx.order[last[ok]]
                pos = self.positions
                nominal = nominal_interval_s(
                    pos["ship_class"].to_numpy()[rows],
                    pos["sog_knots"].to_numpy(dtype=np.float64)[rows],
                    pos["nav_status"].to_numpy(dtype=np.int64)[rows],
                )
                vals = np.full(int(need.sum()), np.nan)
                vals[ok] = nominal
                out[need] = vals
        return out


class StaticHistory:
    """Static reports of many ships, for the ship length at many times.

    Parameters
    ----------
    statics : DataFrame
        ``STATIC_COLUMNS`` rows (at least ``time_ms``, ``mmsi``, ``length_m``).
        Rows that are not length reports (see :func:`length_reports`) are ignored.
    """

    def __init__(self, statics: pd.DataFrame | None) -> None:
        if statics is None or statics.empty:
            mmsi = np.zeros(0, dtype=np.int64)
            time_ms = np.zeros(0, dtype=np.int64)
            length = np.zeros(0)
        else:
            length_all = statics["length_m"].to_numpy(dtype=np.float64)
            keep = length_reports(statics)
            length_all = np.where(length_all > 0, length_all, np.nan)
            mmsi = statics["mmsi"].to_numpy(dtype=np.int64)[keep]
            time_ms = statics["time_ms"].to_numpy(dtype=np.int64)[keep]
            length = length_all[keep]
        self.index = _ShipTimeIndex(mmsi, time_ms)
        self._length = length[self.index.order]

    def length_at(self, mmsi: npt.ArrayLike, at_ms: npt.ArrayLike, *, default_length_m: float = 0.0) -> FloatArray:
        """Length of each ship from its latest length report at or before ``at_ms``.

        Returns NaN where unknown, or ``default_length_m`` when that is > 0.
        """
        m = np.asarray(mmsi, dtype=np.int64)
        out = np.full(m.shape, np.nan)
        idx = self.index
        if idx.n:
            codes = idx.code_of(m)
            hi = idx.search(codes, at_ms, "right")
            found = (codes >= 0) & (hi > idx.block_start(codes))
            out[found] = self._length[hi[found] - 1]
        if default_length_m > 0:
            out[np.isnan(out)] = float(default_length_m)
        return out


def length_reports(statics: pd.DataFrame) -> npt.NDArray[np.bool_]:
    """Which static rows report a length: a positive ``length_m``, or dimensions sent (0 = unknown)."""
    length = statics["length_m"].to_numpy(dtype=np.float64)
    sent = np.isfinite(length) & (length > 0)
    if "to_bow_m" in statics and "to_stern_m" in statics:
        sent |= np.isfinite(statics["to_bow_m"].to_numpy(dtype=np.float64)) & np.isfinite(
            statics["to_stern_m"].to_numpy(dtype=np.float64))
    return sent


def latest_statics(statics: pd.DataFrame, at_ms: int | None = None) -> pd.DataFrame:
    """One row per ship: its latest length report (at or before ``at_ms``).

    What a live worker keeps of the statics between minutes: the builder
    needs nothing older (see :class:`StaticHistory`).
    """
    if statics.empty:
        return statics
    keep = length_reports(statics)
    if at_ms is not None:
        keep &= statics["time_ms"].to_numpy(dtype=np.int64) <= at_ms
    s = statics.loc[keep]
    s = s.sort_values(["mmsi", "time_ms"], kind="stable")
    return s.drop_duplicates("mmsi", keep="last")
