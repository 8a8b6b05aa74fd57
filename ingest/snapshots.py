"""The per-minute snapshot: which ships are in an area in a minute, and their radii (docs/method.md §4-6).

:func:`build_snapshots` turns position and static frames into
``SNAPSHOT_COLUMNS`` rows, one per ship of each (area, minute) with at least
one ship, for every minute in ``[start_ms, end_ms)``. It is columnar over all
minutes at once (sorts, ``searchsorted``, prefix sums; the only Python loops
are over areas and over distinct snapshot sizes), and causal, so the live
worker (one minute at a time, with :func:`history_ms` of positions kept) and
a batch backfill (many minutes at once) give the same numbers.

The rules (docs/method.md §6):

* minutes are UTC, ``[m, m + 60 s)``, named by their start;
* a ship is in area ``A`` in minute ``m`` when it has a valid report in the
  minute whose position is inside ``A``; its position, SOG and class come
  from the last such report (ties: the last received, i.e. input order);
* ``hold_s > 0``: a ship with *no* report in minute ``m`` whose last report
  is at most ``hold_s`` before ``m`` is kept in the areas that contain that
  last report, at that position;
* ``length_m`` from the latest static with a length at or before ``m + 60 s``
  (:class:`ingest.vessels.StaticHistory`), else ``default_length_m`` when > 0;
* ``interval_s`` from the trailing window ``[m + 60 s - interval_window_s,
  m + 60 s)`` (:class:`ingest.vessels.PositionHistory`);
* ``x_deg``/``y_deg`` from :meth:`ingest.areas.Area.to_xy` (the area's mode),
  radii from :func:`ingest.radius.radius_terms_batch`.

Choices where the thesis is silent
----------------------------------
* A position with no area is outside every area: it never makes a row, but
  it still counts for the ship's report interval (§5: "whatever area").
* A ship inside two overlapping areas is a ship of both.
* Rows are ordered by area (in the order given), minute, then MMSI; that
  order also fixes the order of the sums in the radius terms.
* Positions are taken as given (valid, duplicates already removed by the
  decoder or the export reader); two reports at one timestamp give no gap.
* ``start_ms`` / ``end_ms`` must be whole minutes. Without them the range is
  every minute from the first report to the last one.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt
import pandas as pd

from ingest import defaults
from ingest.areas import Area
from ingest.errors import InputError
from ingest.radius import radius_terms_batch
from ingest.schema import SNAPSHOT_COLUMNS, empty_frame, with_dtypes
from ingest.units import DAY_MS, EARTH_RADIUS_M, MINUTE_MS, floor_minute_ms
from ingest.vessels import PositionHistory, StaticHistory

IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class SnapshotParams:
    """Parameters of the snapshot and its radii (defaults of docs/method.md §9, :mod:`ingest.defaults`).

    Attributes
    ----------
    hold_s : float
        Keep a silent ship this long at its last position (0 = the thesis's choice).
    interval_window_s : float
        Trailing window of the report interval ``t``.
    max_gap_s : float
        Longer gaps are coverage holes, left out of ``t``.
    min_distance_m : float
        Floor of ``d_min``.
    coeff : float
        The ``c_m`` factor of Eq. 26.
    default_length_m : float
        Length given to ships with no known length (0 = off).
    earth_radius_m : float
        Sphere radius of Eq. 24.
    """

    hold_s: float = defaults.HOLD_S
    interval_window_s: float = defaults.INTERVAL_WINDOW_S
    max_gap_s: float = defaults.MAX_GAP_S
    min_distance_m: float = defaults.MIN_DISTANCE_M
    coeff: float = defaults.COEFF
    default_length_m: float = defaults.DEFAULT_LENGTH_M
    earth_radius_m: float = EARTH_RADIUS_M

    def __post_init__(self) -> None:
        for name in ("hold_s", "default_length_m"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise InputError(f"{name} must be a finite number >= 0, got {v}", details={"parameter": name})
        for name in ("interval_window_s", "max_gap_s", "min_distance_m", "earth_radius_m"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise InputError(f"{name} must be a finite number > 0, got {v}", details={"parameter": name})
        if not math.isfinite(self.coeff) or self.coeff < 0:
            raise InputError(f"coeff must be a finite number >= 0, got {self.coeff}", details={"parameter": "coeff"})

    @classmethod
    def from_settings(cls, snapshot: Mapping[str, object], engine: Mapping[str, object]) -> SnapshotParams:
        """From ``settings.model_dump()["snapshot"]`` and ``["engine"]`` (unknown keys ignored).

        A key that is missing, or not a number, keeps the field's default.
        """
        engine_keys = ("coeff", "earth_radius_m")
        values: dict[str, float] = {}
        for field in fields(cls):
            value = (engine if field.name in engine_keys else snapshot).get(field.name)
            if isinstance(value, int | float):
                values[field.name] = float(value)
        return cls(**values)


def history_ms(params: SnapshotParams) -> int:
    """How much position history before ``start_ms`` :func:`build_snapshots` needs, in ms.

    ``max(interval_window_s, hold_s)``: the report-interval window reaches
    back ``interval_window_s`` from the first minute's end (so this is one
    minute more than needed), and a held ship's last report at most ``hold_s``
    before the first minute. Statics are not bounded by time: keep the latest
    one per ship (:func:`ingest.vessels.latest_statics`).
    """
    return int(math.ceil(max(params.interval_window_s, params.hold_s) * 1000.0))


def _check_minute(name: str, value: int | None) -> int | None:
    if value is None:
        return None
    v = int(value)
    if v % MINUTE_MS:
        raise InputError(f"{name} must be a whole UTC minute in unix ms (a multiple of {MINUTE_MS}), got {v}",
                         details={"parameter": name})
    return v


def _hold_rows(
    codes: IntArray, time_ms: IntArray, minute: IntArray, hold_ms: int, start_ms: int, end_ms: int
) -> tuple[IntArray, IntArray]:
    """(sorted row, minute) pairs of held ships: silent minutes within ``hold_ms`` after a last report."""
    n = codes.shape[0]
    if hold_ms <= 0 or n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    same_next = np.r_[codes[1:] == codes[:-1], False]
    next_minute = np.where(same_next, np.r_[minute[1:], 0], np.iinfo(np.int64).max)
    last_in_minute = ~same_next | (np.r_[minute[1:], 0] != minute)
    # held minutes m: minute + 60 s <= m <= time + hold, m < next report's minute, start <= m < end
    first = np.maximum(minute + MINUTE_MS, start_ms)
    upper = np.minimum.reduce([
        floor_minute_ms(time_ms + hold_ms),
        next_minute - MINUTE_MS,
        np.full(n, end_ms - MINUTE_MS, dtype=np.int64),
    ])
    count = np.where(last_in_minute & (upper >= first), (upper - first) // MINUTE_MS + 1, 0)
    rows = np.repeat(np.arange(n, dtype=np.int64), count)
    if rows.size == 0:
        return rows, rows.copy()
    offsets = np.arange(rows.size, dtype=np.int64) - np.repeat(np.cumsum(count) - count, count)
    return rows, first[rows] + offsets * MINUTE_MS


def build_snapshots(
    positions: pd.DataFrame,
    statics: pd.DataFrame | None,
    areas: Sequence[Area],
    params: SnapshotParams | None = None,
    *,
    start_ms: int | None = None,
    end_ms: int | None = None,
) -> pd.DataFrame:
    """Snapshot rows of every (area, minute) in ``[start_ms, end_ms)`` with at least one ship.

    Parameters
    ----------
    positions : DataFrame
        ``POSITION_COLUMNS`` rows, valid, duplicates removed, in the order
        received (ties in time are broken by it). Include
        :func:`history_ms` of reports before ``start_ms``.
    statics : DataFrame or None
        ``STATIC_COLUMNS`` rows (any history: the latest with a length at or
        before each minute's end is used).
    areas : sequence of Area
    params : SnapshotParams, optional
    start_ms, end_ms : int, optional
        Whole UTC minutes in unix ms; default: the minutes of the first and
        last report.

    Returns
    -------
    DataFrame
        ``SNAPSHOT_COLUMNS``, ordered by area (as given), minute, MMSI.
    """
    params = params or SnapshotParams()
    start = _check_minute("start_ms", start_ms)
    end = _check_minute("end_ms", end_ms)
    if positions.empty or not areas:
        return empty_frame(SNAPSHOT_COLUMNS)
    hist = PositionHistory(positions)
    idx = hist.index
    order = idx.order
    t = idx.time_ms
    if start is None:
        start = floor_minute_ms(int(t.min()))
    if end is None:
        end = floor_minute_ms(int(t.max())) + MINUTE_MS
    if end <= start:
        return empty_frame(SNAPSHOT_COLUMNS)
    hold_ms = int(round(params.hold_s * 1000.0))
    minute = floor_minute_ms(t)

    # reports that can make a row: in a minute of the range, or held into it
    cand = np.flatnonzero((t >= start - hold_ms) & (t < end))
    if cand.size == 0:
        return empty_frame(SNAPSHOT_COLUMNS)
    c_codes = idx.codes[cand]
    c_minute = minute[cand]
    c_rows = order[cand]
    lon_all = positions["lon"].to_numpy(dtype=np.float64)
    lat_all = positions["lat"].to_numpy(dtype=np.float64)
    c_lon, c_lat = lon_all[c_rows], lat_all[c_rows]
    in_range = c_minute >= start
    if hold_ms > 0:
        h_rows, h_minutes = _hold_rows(idx.codes, t, minute, hold_ms, start, end)
        # map held sorted rows to candidate positions (held reports are at >= start - hold)
        h_cand = np.searchsorted(cand, h_rows)
    else:
        h_cand = np.zeros(0, dtype=np.int64)
        h_minutes = np.zeros(0, dtype=np.int64)

    parts_area, parts_minute, parts_cand = [], [], []
    for ai, area in enumerate(areas):
        inside = area.contains(c_lon, c_lat)
        sel = np.flatnonzero(inside & in_range)
        if sel.size:
            k_code, k_min = c_codes[sel], c_minute[sel]
            last = np.r_[(k_code[1:] != k_code[:-1]) | (k_min[1:] != k_min[:-1]), True]
            chosen = sel[last]
            parts_area.append(np.full(chosen.size, ai, dtype=np.int64))
            parts_minute.append(c_minute[chosen])
            parts_cand.append(chosen)
        if h_cand.size:
            keep = inside[h_cand]
            parts_area.append(np.full(int(keep.sum()), ai, dtype=np.int64))
            parts_minute.append(h_minutes[keep])
            parts_cand.append(h_cand[keep])
    if not parts_cand:
        return empty_frame(SNAPSHOT_COLUMNS)
    r_area = np.concatenate(parts_area)
    r_minute = np.concatenate(parts_minute)
    r_cand = np.concatenate(parts_cand)
    # per-ship questions first, while the rows are still mostly in (ship, time) order: the
    # searches of the histories then walk their arrays forwards
    q_mmsi = idx.ships[c_codes[r_cand]]
    q_end = r_minute + MINUTE_MS
    interval = hist.interval_s(q_mmsi, q_end, interval_window_s=params.interval_window_s,
                               max_gap_s=params.max_gap_s)
    length = StaticHistory(statics).length_at(q_mmsi, q_end, default_length_m=params.default_length_m)
    srt = np.lexsort((c_codes[r_cand], r_minute, r_area))  # area, minute, mmsi (codes follow mmsi order)
    r_area, r_minute, r_cand = r_area[srt], r_minute[srt], r_cand[srt]
    interval, length, mmsi = interval[srt], length[srt], q_mmsi[srt]
    rows = c_rows[r_cand]
    lon, lat = lon_all[rows], lat_all[rows]
    x = np.empty(rows.size)
    y = np.empty(rows.size)
    for ai, area in enumerate(areas):
        m = r_area == ai
        if np.any(m):
            x[m], y[m] = area.to_xy(lon[m], lat[m])
    sog = positions["sog_knots"].to_numpy(dtype=np.float64)[rows]
    n_minutes = (end - start) // MINUTE_MS
    keys = r_area * n_minutes + (r_minute - start) // MINUTE_MS
    terms = radius_terms_batch(keys, x, y, sog, interval, length, coeff=params.coeff,
                               min_distance_m=params.min_distance_m, earth_radius_m=params.earth_radius_m)
    names = np.array([a.name for a in areas], dtype=object)
    frame = pd.DataFrame({
        "area": pd.Series(names[r_area], dtype=object),
        "minute": pd.to_datetime(r_minute, unit="ms", utc=True).astype("datetime64[ns, UTC]"),
        "mmsi": mmsi.astype(np.int64),
        "lon": lon,
        "lat": lat,
        "x_deg": x,
        "y_deg": y,
        "sog_knots": sog,
        "ship_class": pd.Series(positions["ship_class"].to_numpy(dtype=object)[rows], dtype=object),
        "length_m": length,
        "interval_s": interval,
        "d_min_deg": terms.d_min_deg,
        "radius_deg": terms.radius_deg,
    })
    return with_dtypes(frame, SNAPSHOT_COLUMNS)


def build_snapshots_chunked(
    positions: pd.DataFrame,
    statics: pd.DataFrame | None,
    areas: Sequence[Area],
    params: SnapshotParams | None = None,
    *,
    start_ms: int | None = None,
    end_ms: int | None = None,
    chunk_ms: int = DAY_MS,
) -> Iterator[pd.DataFrame]:
    """:func:`build_snapshots` a chunk of minutes at a time (bounded memory, same numbers).

    Each chunk ``[c, c + chunk_ms)`` gets the positions of
    ``[c - history_ms(params), c + chunk_ms)``. Empty chunks yield nothing.
    """
    params = params or SnapshotParams()
    if chunk_ms <= 0 or chunk_ms % MINUTE_MS:
        raise InputError(f"chunk_ms must be a positive whole number of minutes in ms, got {chunk_ms}",
                         details={"parameter": "chunk_ms"})
    if positions.empty:
        return
    t = positions["time_ms"].to_numpy(dtype=np.int64)
    by_time = np.argsort(t, kind="stable")
    ts = t[by_time]
    start = _check_minute("start_ms", start_ms)
    end = _check_minute("end_ms", end_ms)
    start = floor_minute_ms(int(ts[0])) if start is None else start
    end = floor_minute_ms(int(ts[-1])) + MINUTE_MS if end is None else end
    back = history_ms(params)
    for c0 in range(start, end, chunk_ms):
        c1 = min(c0 + chunk_ms, end)
        lo, hi = np.searchsorted(ts, [c0 - back, c1], side="left")
        if not np.any(ts[lo:hi] >= c0) and params.hold_s <= 0:
            continue
        # keep input order inside the slice: ties in time are broken by arrival
        rows = np.sort(by_time[lo:hi])
        frame = build_snapshots(positions.iloc[rows], statics, areas, params, start_ms=c0, end_ms=c1)
        if not frame.empty:
            yield frame

