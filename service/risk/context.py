"""Context of a stored minute: its baseline, percentile, level and 15-minute trend.

For area ``A`` and minute ``m`` (epoch milliseconds, UTC start of the minute):

* the **baseline** is the stored minutes of ``A`` whose local hour of day (the
  wall-clock hour in the area's time zone, :mod:`zoneinfo`) equals ``m``'s,
  within ``[m - baseline_days, m)`` (``m`` itself excluded). Around a DST
  change the hour is the local wall clock's: the repeated autumn hour holds the
  minutes of both of its passes, the skipped spring hour holds none that day;
* ``percentile`` is the mid-rank of ``x = ln_deci(m)`` in the baseline,
  ``100 (count(< x) + count(= x) / 2) / N``; ``None`` when ``N = 0``;
* ``level``: per-area fixed thresholds (``high_ln_deci``, ``elevated_ln_deci``)
  decide their level when set (``x >=`` the threshold); a level without a fixed
  threshold is decided by the percentile (``>= levels_high`` is ``"high"``,
  ``>= levels_elevated`` is ``"elevated"``), and while ``N <
  min_baseline_minutes`` such a level cannot be decided: the level is
  ``"unknown"`` unless a fixed threshold already gave one. Otherwise ``"normal"``;
* ``trend_15m`` = ``x`` minus the mean ``ln_deci`` of the stored minutes in the
  15 minutes before ``m``, ``[m - 15 min, m)``; ``None`` when there is none.
  (Minutes with no ships are not stored, so in a quiet stretch fewer than 15
  minutes enter the mean; a stored minute an hour old never does.)

What the store's hour summary (``hour_stats``, :mod:`service.store.summary`) cannot give: the
percentile is a rank among the baseline's values, which no count, sum or extreme of an hour
determines, and the baseline window ``[m - baseline_days, m)`` starts and ends in the middle of
an hour; the trend's 15 minutes are not an hour either. So the context reads the stored minutes
(the baseline by its local hour, :class:`service.api.risk.HourHistory`) or, live, keeps
them in memory (:class:`ContextWindow`); only the aggregates of :mod:`service.aggregates` read
the summary.

Three forms give the same numbers: :func:`minute_context` (direct, over
arrays of the area's stored minutes), :class:`ContextWindow` (in memory, fed
each new stored minute, for ``/live`` and the live worker) and
:func:`context_frame` (many minutes of one area at once, for
``/minutes?context=true`` and the backfill).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any, Literal
from zoneinfo import ZoneInfo

import numpy as np
import numpy.typing as npt
import pandas as pd

from ingest.units import DAY_MS, MINUTE_MS

Level = Literal["unknown", "normal", "elevated", "high"]

LEVEL_CODES: dict[str, int] = {"unknown": -1, "normal": 0, "elevated": 1, "high": 2}
"""The ``deci_area_level`` gauge value of each level."""

TREND_MINUTES: int = 15
"""Length of the trend window in minutes."""

TREND_MS: int = TREND_MINUTES * MINUTE_MS


@dataclass(frozen=True)
class ContextParams:
    """The context settings of one area (``[context]`` merged with the area's overrides)."""

    baseline_days: int = 28
    min_baseline_minutes: int = 60
    levels_elevated: float = 90.0
    levels_high: float = 99.0
    elevated_ln_deci: float | None = None
    high_ln_deci: float | None = None

    @property
    def baseline_ms(self) -> int:
        return int(self.baseline_days) * DAY_MS

    @classmethod
    def from_settings(cls, settings: Any, area: str) -> ContextParams:
        """``settings.context`` with the overrides of ``[[areas]] context = {...}`` of ``area``."""
        base = settings.context
        values: dict[str, Any] = {
            "baseline_days": base.baseline_days,
            "min_baseline_minutes": base.min_baseline_minutes,
            "levels_elevated": base.levels_elevated,
            "levels_high": base.levels_high,
        }
        override = settings.area(area).context
        for key, value in override.model_dump().items():
            if value is not None:
                values[key] = value
        return cls(**values)


@dataclass(frozen=True)
class MinuteContext:
    """Context of one minute: the ``"context"`` object of ``/live`` and ``/minutes``."""

    percentile: float | None
    level: Level
    baseline_minutes: int
    trend_15m: float | None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def level_code(self) -> int:
        """-1 unknown, 0 normal, 1 elevated, 2 high (the ``deci_area_level`` gauge)."""
        return LEVEL_CODES[self.level]


# --------------------------------------------------------------------------- the formulas


def mid_rank_percentile(count_below: int, count_equal: int, n: int) -> float | None:
    """``100 (count_below + count_equal / 2) / n``; ``None`` when ``n = 0``.

    >>> mid_rank_percentile(3, 2, 8)
    50.0
    """
    if n <= 0:
        return None
    return 100.0 * (count_below + 0.5 * count_equal) / n


def level_of(ln_deci: float, percentile: float | None, baseline_minutes: int, params: ContextParams) -> Level:
    """The level of a minute (module docstring: fixed thresholds first, then percentiles).

    >>> level_of(5.0, 99.5, 100, ContextParams())
    'high'
    >>> level_of(5.0, 99.5, 10, ContextParams())
    'unknown'
    >>> level_of(5.0, None, 0, ContextParams(elevated_ln_deci=4.0, high_ln_deci=6.0))
    'elevated'
    """
    known = baseline_minutes >= params.min_baseline_minutes and percentile is not None
    if params.high_ln_deci is not None:
        if ln_deci >= params.high_ln_deci:
            return "high"
    elif known and percentile >= params.levels_high:  # type: ignore[operator]
        return "high"
    if params.elevated_ln_deci is not None:
        if ln_deci >= params.elevated_ln_deci:
            return "elevated"
    elif known and percentile >= params.levels_elevated:  # type: ignore[operator]
        return "elevated"
    if not known and (params.high_ln_deci is None or params.elevated_ln_deci is None):
        return "unknown"
    return "normal"


def local_hour(minute_ms: int, tz: ZoneInfo) -> int:
    """Hour of day (0-23) of the local wall clock in ``tz`` at ``minute_ms``."""
    return datetime.fromtimestamp(minute_ms / 1000, tz=UTC).astimezone(tz).hour


def local_hours(minute_ms: npt.ArrayLike, tz: ZoneInfo) -> npt.NDArray[np.int64]:
    """Vectorised :func:`local_hour`."""
    ms = np.asarray(minute_ms, dtype=np.int64)
    idx = pd.DatetimeIndex(pd.to_datetime(ms, unit="ms", utc=True)).tz_convert(tz)
    return np.asarray(idx.hour, dtype=np.int64)


def _zone(timezone: str | ZoneInfo) -> ZoneInfo:
    return timezone if isinstance(timezone, ZoneInfo) else ZoneInfo(timezone)


def _mean(values: Iterable[float]) -> float | None:
    vals = list(values)
    return math.fsum(vals) / len(vals) if vals else None


def minute_context(
    minute_ms: int,
    ln_deci: float,
    history_minute_ms: npt.ArrayLike,
    history_ln_deci: npt.ArrayLike,
    timezone: str | ZoneInfo,
    params: ContextParams = ContextParams(),
) -> MinuteContext:
    """Context of one minute, computed directly from the area's stored minutes.

    Parameters
    ----------
    minute_ms : int
        The minute (epoch milliseconds of its UTC start).
    ln_deci : float
        Its ``ln_deci``.
    history_minute_ms, history_ln_deci : array_like, shape (n,)
        Stored minutes of the area and their ``ln_deci``, any order; minutes
        outside the baseline and trend windows (``m`` itself included) are
        ignored.
    timezone : str or ZoneInfo
        The area's time zone.
    params : ContextParams
        The area's context settings.

    Returns
    -------
    MinuteContext
    """
    tz = _zone(timezone)
    t = np.asarray(history_minute_ms, dtype=np.int64)
    v = np.asarray(history_ln_deci, dtype=np.float64)
    before = t < minute_ms
    in_window = before & (t >= minute_ms - params.baseline_ms)
    same_hour = local_hours(t, tz) == local_hour(minute_ms, tz) if t.size else np.zeros(0, dtype=bool)
    base = v[in_window & same_hour]
    n = int(base.size)
    below = int(np.count_nonzero(base < ln_deci))
    equal = int(np.count_nonzero(base == ln_deci))
    pct = mid_rank_percentile(below, equal, n)
    recent = v[before & (t >= minute_ms - TREND_MS)]
    mean = _mean(recent.tolist())
    trend = None if mean is None else float(ln_deci) - mean
    return MinuteContext(pct, level_of(ln_deci, pct, n, params), n, trend)


# --------------------------------------------------------------------------- the live window


class _HourBucket:
    """The stored minutes of one local hour: minutes sorted by time and their values sorted."""

    __slots__ = ("minutes", "values")

    def __init__(self) -> None:
        self.minutes: list[int] = []
        self.values: list[float] = []


class ContextWindow:
    """In-memory context of one area: per local hour, the last ``baseline_days`` of stored minutes.

    Each local hour keeps two sorted lists: the minutes (for eviction) and
    their ``ln_deci`` values (for the percentile, two bisections). Insert and
    evict find their place by bisection (``O(log n)`` comparisons plus a list
    shift, for at most ``baseline_days * 60`` entries an hour); a context look-up
    of the newest minute is two bisections. The answers equal
    :func:`minute_context` over the same stored minutes.

    Typical use: ``seed`` with the stored minutes of the last ``baseline_days``
    at start, then ``observe(minute_ms, ln_deci)`` for every newly stored
    minute (context of that minute, then added), and ``latest()`` for
    ``/live``. A minute stored again (an upsert) replaces its old value.
    """

    def __init__(self, timezone: str | ZoneInfo, params: ContextParams = ContextParams()) -> None:
        self.tz = _zone(timezone)
        self.params = params
        self._buckets = [_HourBucket() for _ in range(24)]
        self._value_of: dict[int, float] = {}
        self._hour_of: dict[int, int] = {}
        self._all: list[int] = []  # every kept minute, sorted (for the trend)
        self._latest: tuple[int, float, MinuteContext] | None = None

    def __len__(self) -> int:
        return len(self._all)

    @property
    def newest_ms(self) -> int | None:
        return self._all[-1] if self._all else None

    def seed(self, minute_ms: npt.ArrayLike, ln_deci: npt.ArrayLike) -> None:
        """Add many stored minutes at once (any order), e.g. the last ``baseline_days`` read at start."""
        t = np.asarray(minute_ms, dtype=np.int64)
        v = np.asarray(ln_deci, dtype=np.float64)
        order = np.argsort(t, kind="stable")
        for m, x in zip(t[order].tolist(), v[order].tolist(), strict=True):
            self.add(m, x)

    def add(self, minute_ms: int, ln_deci: float) -> None:
        """Keep a stored minute (replacing its old value if it is stored again)."""
        minute_ms = int(minute_ms)
        ln_deci = float(ln_deci)
        if minute_ms in self._value_of:
            self._remove(minute_ms)
        hour = local_hour(minute_ms, self.tz)
        bucket = self._buckets[hour]
        bisect.insort(bucket.minutes, minute_ms)
        bisect.insort(bucket.values, ln_deci)
        bisect.insort(self._all, minute_ms)
        self._value_of[minute_ms] = ln_deci
        self._hour_of[minute_ms] = hour
        newest = self._all[-1]
        self._evict_before(newest - self.params.baseline_ms)

    def _remove(self, minute_ms: int) -> None:
        bucket = self._buckets[self._hour_of.pop(minute_ms)]
        value = self._value_of.pop(minute_ms)
        del bucket.minutes[bisect.bisect_left(bucket.minutes, minute_ms)]
        del bucket.values[bisect.bisect_left(bucket.values, value)]
        del self._all[bisect.bisect_left(self._all, minute_ms)]

    def _evict_before(self, cutoff_ms: int) -> None:
        # Only minutes older than any future query's baseline go: queries are for the newest minute or later.
        while self._all and self._all[0] < cutoff_ms:
            self._remove(self._all[0])

    def context(self, minute_ms: int, ln_deci: float) -> MinuteContext:
        """Context of ``minute_ms`` against the kept minutes before it.

        Exact (equal to :func:`minute_context`) for a minute at or after the
        newest kept one, the live case; asking it evicts what no later minute
        needs. An older minute is answered from what is still kept.
        """
        minute_ms = int(minute_ms)
        ln_deci = float(ln_deci)
        start = minute_ms - self.params.baseline_ms
        if self._all and minute_ms > self._all[-1]:
            self._evict_before(start)  # no later query needs them
        bucket = self._buckets[local_hour(minute_ms, self.tz)]
        newest_before = not bucket.minutes or (bucket.minutes[-1] < minute_ms and bucket.minutes[0] >= start)
        if newest_before:
            n = len(bucket.values)
            below = bisect.bisect_left(bucket.values, ln_deci)
            equal = bisect.bisect_right(bucket.values, ln_deci) - below
        else:  # an older minute asked again (or one past evictions): count the window's own part
            lo = bisect.bisect_left(bucket.minutes, start)
            hi = bisect.bisect_left(bucket.minutes, minute_ms)
            vals = [self._value_of[m] for m in bucket.minutes[lo:hi]]
            n = len(vals)
            below = sum(1 for x in vals if x < ln_deci)
            equal = sum(1 for x in vals if x == ln_deci)
        pct = mid_rank_percentile(below, equal, n)
        lo = bisect.bisect_left(self._all, minute_ms - TREND_MS)
        hi = bisect.bisect_left(self._all, minute_ms)
        mean = _mean(self._value_of[m] for m in self._all[lo:hi])
        trend = None if mean is None else ln_deci - mean
        return MinuteContext(pct, level_of(ln_deci, pct, n, self.params), n, trend)

    def observe(self, minute_ms: int, ln_deci: float) -> MinuteContext:
        """Context of a newly stored minute, which is then kept (the live worker's one call)."""
        ctx = self.context(minute_ms, ln_deci)
        self.add(minute_ms, ln_deci)
        if self._latest is None or int(minute_ms) >= self._latest[0]:
            self._latest = (int(minute_ms), float(ln_deci), ctx)
        return ctx

    def latest(self) -> tuple[int, float, MinuteContext] | None:
        """``(minute_ms, ln_deci, context)`` of the newest observed minute, for ``/live``."""
        return self._latest


def windows_from_settings(settings: Any) -> dict[str, ContextWindow]:
    """One empty :class:`ContextWindow` per configured area (seed each from the store at start)."""
    return {a.name: ContextWindow(a.timezone, ContextParams.from_settings(settings, a.name)) for a in settings.areas}


# --------------------------------------------------------------------------- many minutes at once

CONTEXT_COLUMNS: dict[str, str] = {
    "minute": "datetime64[ns, UTC]",
    "percentile": "float64",  # NaN where the baseline is empty
    "level": "object",
    "baseline_minutes": "int64",
    "trend_15m": "float64",  # NaN where no minute is in the previous 15
}
"""Columns of :func:`context_frame`."""

_CHUNK = 256


def context_frame(
    minutes: pd.DataFrame,
    timezone: str | ZoneInfo,
    params: ContextParams = ContextParams(),
    *,
    since: pd.Timestamp | datetime | None = None,
) -> pd.DataFrame:
    """Context of many stored minutes of one area at once.

    Parameters
    ----------
    minutes : DataFrame
        Stored minutes of one area with columns ``minute`` (UTC datetimes, or
        int64 epoch milliseconds) and ``ln_deci``; unique minutes, any order.
        To get the context of minutes from ``since`` on, include the
        ``baseline_days`` before ``since`` too.
    timezone : str or ZoneInfo
        The area's time zone.
    params : ContextParams
        The area's context settings.
    since : Timestamp, optional
        Only minutes at or after it are returned (all when omitted).

    Returns
    -------
    DataFrame
        ``CONTEXT_COLUMNS``, one row per returned minute, sorted by minute;
        ``percentile`` and ``trend_15m`` are NaN where :func:`minute_context`
        gives ``None``.

    Notes
    -----
    Within each local hour the minutes are sorted by time, so the baseline of
    each is a contiguous slice (two ``searchsorted``); the counts below and
    equal are taken in blocks of 256 minutes against the union of their
    slices, one masked comparison per block.
    """
    tz = _zone(timezone)
    raw = minutes["minute"]
    if pd.api.types.is_integer_dtype(raw):
        t_all = raw.to_numpy(dtype=np.int64)
    else:
        t_all = pd.DatetimeIndex(raw).tz_convert("UTC").as_unit("ms").asi8.astype(np.int64)
    v_all = minutes["ln_deci"].to_numpy(dtype=np.float64)
    order = np.argsort(t_all, kind="stable")
    t = t_all[order]
    v = v_all[order]
    n_all = t.size
    hours = local_hours(t, tz) if n_all else np.zeros(0, dtype=np.int64)

    count_n = np.zeros(n_all, dtype=np.int64)
    below = np.zeros(n_all, dtype=np.int64)
    equal = np.zeros(n_all, dtype=np.int64)
    for hour in np.unique(hours):
        rows = np.flatnonzero(hours == hour)  # time order
        th = t[rows]
        vh = v[rows]
        lo = np.searchsorted(th, th - params.baseline_ms, side="left")
        hi = np.searchsorted(th, th, side="left")
        count_n[rows] = hi - lo
        for s in range(0, rows.size, _CHUNK):
            e = min(s + _CHUNK, rows.size)
            a, b = int(lo[s]), int(hi[e - 1])
            if b <= a:
                continue
            pos = np.arange(a, b)
            inside = (pos[None, :] >= lo[s:e, None]) & (pos[None, :] < hi[s:e, None])
            window = vh[a:b][None, :]
            x = vh[s:e, None]
            below[rows[s:e]] = np.count_nonzero(inside & (window < x), axis=1)
            equal[rows[s:e]] = np.count_nonzero(inside & (window == x), axis=1)

    # Trend: at most 15 stored minutes precede within 15 minutes (minutes are unique).
    start = np.searchsorted(t, t - TREND_MS, side="left")
    idx = np.arange(n_all)
    total = np.zeros(n_all)
    count = np.zeros(n_all, dtype=np.int64)
    for back in range(1, TREND_MINUTES + 1):
        j = idx - back
        ok = j >= start
        total[ok] += v[j[ok]]
        count[ok] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        trend = np.where(count > 0, v - total / np.maximum(count, 1), np.nan)
        pct = np.where(count_n > 0, 100.0 * (below + 0.5 * equal) / np.maximum(count_n, 1), np.nan)

    keep = np.ones(n_all, dtype=bool)
    if since is not None:
        ts = pd.Timestamp(since)
        ts = ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")
        keep = t >= ts.value // 1_000_000
    levels = [
        level_of(float(x), None if math.isnan(p) else float(p), int(n), params)
        for x, p, n in zip(v[keep], pct[keep], count_n[keep], strict=True)
    ]
    out = pd.DataFrame(
        {
            "minute": pd.to_datetime(t[keep], unit="ms", utc=True),
            "percentile": pct[keep],
            "level": pd.Series(levels, dtype=object),
            "baseline_minutes": count_n[keep],
            "trend_15m": trend[keep],
        }
    )
    return out.astype(CONTEXT_COLUMNS)


def context_of_row(row: pd.Series) -> MinuteContext:
    """A :func:`context_frame` row as a :class:`MinuteContext` (NaN back to ``None``)."""
    pct = float(row["percentile"])
    trend = float(row["trend_15m"])
    return MinuteContext(
        None if math.isnan(pct) else pct,
        row["level"],
        int(row["baseline_minutes"]),
        None if math.isnan(trend) else trend,
    )
