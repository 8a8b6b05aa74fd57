"""Monthly, hour-of-day and daily aggregates of the per-minute index (docs/method.md §8).

Two sources give the same answers (``source=``):

``summary`` (the default)
    the hour summary ``hour_stats`` (:mod:`service.store.summary`): one row per
    area and local hour with the count, sums, extremes and first minute of its
    stored minutes, kept by every write of minutes in the same transaction. A
    year is 8,760 rows instead of 525,600, so the aggregates stay cheap while a
    worker writes (each write invalidates the API's result cache).
``minutes``
    the recomputation over the ``minutes`` table itself, the reference the
    summary is tested against and the fallback for a ``minutes`` table filled
    by other means than the store.

Both run in SQL (SQLite or PostgreSQL), grouping on the stored ``local_month``
/ ``local_date`` / ``local_hour`` columns (the minute in its area's time
zone). Only minutes that exist count (a minute with no ship has no row); each
result says how many were covered. Counts, extremes and first minutes are
equal from both sources; a mean from the summary is a sum of hourly sums
divided by the count, equal to the scan's mean to rounding (the sums add in
another order).

Two scales
----------
``log`` (the thesis's Table 10 and Figure 20)
    statistics of the per-minute ``ln_deci``: ``max``, ``min``, ``mean``.
``linear``
    statistics of the per-minute ``deci``, then put on the log scale:
    ``mean = ln(mean(deci))``, ``max = ln(max(deci))``, ``min = ln(min(deci))``,
    with the thesis's convention ``ln(0) -> 0``. A mean of logs and a log of
    means differ (Jensen: ``mean(ln) <= ln(mean)``), hence the label.

The logarithm of the few grouped values is taken in Python (``math.log``), the
same on every database; grouping and the sums run in the database.

The context baseline of a minute (:mod:`service.risk.context`) is a mid-rank
percentile among the same local hour's minutes of the last 28 days: a rank
needs the values themselves, which no sum, extreme or count gives, and its
window starts mid-hour, so it keeps reading ``minutes`` (by key range).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

from sqlalchemy import Connection, and_, func, select

from ingest.errors import InputError
from service.engine import ln_deci
from service.store.schema import hour_stats, minutes

Scale = Literal["log", "linear"]
SCALES: tuple[str, ...] = ("log", "linear")

Source = Literal["summary", "minutes"]
SOURCES: tuple[str, ...] = ("summary", "minutes")


@dataclass(frozen=True)
class MonthStats:
    """One month of Table 10. ``max``/``min``/``mean`` on the log scale (see module doc)."""

    month: str
    max: float
    min: float
    mean: float
    minutes: int
    mean_deci: float
    """Mean of the linear ``deci`` over the month (the same on both scales)."""

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class HourStats:
    """One (month, local hour) cell of Figure 20."""

    month: str
    hour: int
    mean: float
    minutes: int
    mean_deci: float

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class HourFirst:
    """Figure 22: the first stored minute of one local hour of a day."""

    hour: int
    minute: object  # datetime, UTC (naive from SQLite: see service.api.params.utc)
    ln_deci: float
    deci: float
    n_ships: int
    n_moving: int

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def ln0(value: float | None) -> float:
    """``ln(value)`` for ``value > 0``, else ``0`` (docs/method.md §2, thesis footnote 9): :func:`ln_deci`."""
    return 0.0 if value is None else ln_deci(value)


def check_scale(scale: str) -> Scale:
    if scale not in SCALES:
        raise InputError(f"scale: {scale!r} is not a scale; use 'log' or 'linear'", details={"parameter": "scale"})
    return scale  # type: ignore[return-value]


def check_source(source: str) -> Source:
    if source not in SOURCES:
        raise InputError(f"source: {source!r} is not a source; use 'summary' or 'minutes'",
                         details={"parameter": "source"})
    return source  # type: ignore[return-value]


def _month_filter(area: str, start_month: str | None, end_month: str | None, table: Any = minutes) -> list:
    conds = [table.c.area == area]
    if start_month is not None:
        conds.append(table.c.local_month >= start_month)
    if end_month is not None:
        conds.append(table.c.local_month <= end_month)
    return conds


def _mean(total: Any, n: Any) -> float:
    return float(total) / int(n)


def monthly(
    conn: Connection,
    area: str,
    *,
    start_month: str | None = None,
    end_month: str | None = None,
    scale: str = "log",
    source: str = "summary",
) -> list[MonthStats]:
    """Max, min and mean of the index per local calendar month (Table 10).

    Parameters
    ----------
    conn : sqlalchemy.Connection
        A connection to the store.
    area : str
        The area's name.
    start_month, end_month : str, optional
        ``YYYY-MM`` bounds, both inclusive, in the area's time zone.
    scale : {"log", "linear"}
        ``log``: statistics of ``ln_deci``. ``linear``: ``ln`` of the max,
        min and mean of ``deci`` (``ln(0) -> 0``).
    source : {"summary", "minutes"}
        Read ``hour_stats`` (the default) or recompute from ``minutes``
        (module docstring).

    Returns
    -------
    list of MonthStats
        One per month with at least one minute, in month order; ``minutes``
        is the number of stored minutes in it.
    """
    scale = check_scale(scale)
    if check_source(source) == "summary":
        h = hour_stats.c
        summed = conn.execute(
            select(h.local_month, func.max(h.max_ln_deci), func.min(h.min_ln_deci), func.sum(h.sum_ln_deci),
                   func.max(h.max_deci), func.min(h.min_deci), func.sum(h.sum_deci), func.sum(h.minutes))
            .where(and_(*_month_filter(area, start_month, end_month, hour_stats)))
            .group_by(h.local_month)
            .order_by(h.local_month)
        ).all()
        rows = [(m, lmax, lmin, _mean(lsum, n), dmax, dmin, _mean(dsum, n), n)
                for m, lmax, lmin, lsum, dmax, dmin, dsum, n in summed]
    else:
        rows = _monthly_from_minutes(conn, area, start_month, end_month)
    out = []
    for month, lmax, lmin, lmean, dmax, dmin, dmean, n in rows:
        if scale == "log":
            vals = (float(lmax), float(lmin), float(lmean))
        else:
            vals = (ln0(dmax), ln0(dmin), ln0(dmean))
        out.append(MonthStats(month, *vals, int(n), float(dmean)))
    return out


def _monthly_from_minutes(conn: Connection, area: str, start_month: str | None, end_month: str | None) -> list:
    c = minutes.c
    stmt = (
        select(
            c.local_month,
            func.max(c.ln_deci),
            func.min(c.ln_deci),
            func.avg(c.ln_deci),
            func.max(c.deci),
            func.min(c.deci),
            func.avg(c.deci),
            func.count(),
        )
        .where(and_(*_month_filter(area, start_month, end_month)))
        .group_by(c.local_month)
        .order_by(c.local_month)
    )
    return list(conn.execute(stmt).all())


def hourly(
    conn: Connection,
    area: str,
    *,
    start_month: str | None = None,
    end_month: str | None = None,
    scale: str = "log",
    source: str = "summary",
) -> list[HourStats]:
    """Mean index for each local hour 0-23 of each month (Figure 20).

    Parameters
    ----------
    conn, area, start_month, end_month, scale, source
        As :func:`monthly`; ``linear`` gives ``ln(mean(deci))`` per cell.

    Returns
    -------
    list of HourStats
        Ordered by month, then hour; cells without minutes are absent.
    """
    scale = check_scale(scale)
    if check_source(source) == "summary":
        h = hour_stats.c
        summed = conn.execute(
            select(h.local_month, h.local_hour, func.sum(h.sum_ln_deci), func.sum(h.sum_deci), func.sum(h.minutes))
            .where(and_(*_month_filter(area, start_month, end_month, hour_stats)))
            .group_by(h.local_month, h.local_hour)
            .order_by(h.local_month, h.local_hour)
        ).all()
        rows = [(m, hr, _mean(lsum, n), _mean(dsum, n), n) for m, hr, lsum, dsum, n in summed]
    else:
        c = minutes.c
        rows = list(conn.execute(
            select(c.local_month, c.local_hour, func.avg(c.ln_deci), func.avg(c.deci), func.count())
            .where(and_(*_month_filter(area, start_month, end_month)))
            .group_by(c.local_month, c.local_hour)
            .order_by(c.local_month, c.local_hour)
        ).all())
    out = []
    for month, hour, lmean, dmean, n in rows:
        mean = float(lmean) if scale == "log" else ln0(dmean)
        out.append(HourStats(month, int(hour), mean, int(n), float(dmean)))
    return out


def daily(conn: Connection, area: str, local_date: str, source: str = "summary") -> list[HourFirst]:
    """For each local hour of one local date, the first stored minute of it (Figure 22).

    Hours are grouped by their number 0-23 in the area's time zone: on the
    night clocks go back, the repeated hour's first minute is the earlier one;
    on the night they go forward, the skipped hour is absent.

    Parameters
    ----------
    conn : sqlalchemy.Connection
    area : str
    local_date : str
        ``YYYY-MM-DD`` in the area's time zone.
    source : {"summary", "minutes"}
        As :func:`monthly`.

    Returns
    -------
    list of HourFirst
        In hour order; hours without any stored minute are absent.
    """
    if check_source(source) == "summary":
        h = hour_stats.c
        stmt = (
            select(h.local_hour, h.first_minute, h.first_ln_deci, h.first_deci, h.first_n_ships, h.first_n_moving)
            .where(h.area == area, h.local_date == local_date)
            .order_by(h.local_hour)
        )
    else:
        stmt = _first_minutes(area, local_date)
    return [
        HourFirst(int(h), m, float(ln), float(d), int(ns), int(nm)) for h, m, ln, d, ns, nm in conn.execute(stmt)
    ]


def _first_minutes(area: str, local_date: str) -> Any:
    c = minutes.c
    first = (
        select(c.local_hour.label("hour"), func.min(c.minute).label("first_minute"))
        .where(c.area == area, c.local_date == local_date)
        .group_by(c.local_hour)
        .subquery()
    )
    stmt = (
        select(first.c.hour, c.minute, c.ln_deci, c.deci, c.n_ships, c.n_moving)
        .join_from(first, minutes, and_(c.area == area, c.minute == first.c.first_minute))
        .order_by(first.c.hour)
    )
    return stmt


DailyPoint = Literal["first", "mean"]
DAILY_POINTS: tuple[str, ...] = ("first", "mean")


@dataclass(frozen=True)
class DayHour:
    """One (local date, local hour) point of the daily series: its first minute's values, or the hour's means."""

    date: str
    hour: int
    minute: object  # datetime, UTC: the first stored minute of the hour (naive from SQLite)
    ln_deci: float
    deci: float
    n_ships: float
    n_moving: float
    minutes: int
    """Stored minutes in the hour."""

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def daily_range(
    conn: Connection, area: str, first_date: str, last_date: str, point: str = "first", source: str = "summary"
) -> list[DayHour]:
    """Hour by hour over local dates ``first_date..last_date`` (inclusive), Figure 22 for each day.

    Parameters
    ----------
    conn : sqlalchemy.Connection
    area : str
    first_date, last_date : str
        ``YYYY-MM-DD`` in the area's time zone, both inclusive.
    point : {"first", "mean"}
        ``first``: the values of the first stored minute of each hour (the
        thesis's Figure 22, as :func:`daily`). ``mean``: the means over the
        hour's stored minutes of ``ln_deci`` (a mean of logs), ``deci``,
        ``n_ships`` and ``n_moving``.
    source : {"summary", "minutes"}
        As :func:`monthly`.

    Returns
    -------
    list of DayHour
        Ordered by date, then hour; hours without any stored minute are
        absent. Hours are grouped by their number 0-23 as in :func:`daily`.
    """
    if point not in DAILY_POINTS:
        raise InputError(f"point: {point!r} is not a point; use 'first' or 'mean'", details={"parameter": "point"})
    if check_source(source) == "summary":
        h = hour_stats.c
        order = (h.local_date, h.local_hour)
        span = and_(h.area == area, h.local_date >= first_date, h.local_date <= last_date)
        if point == "mean":
            summed = conn.execute(
                select(h.local_date, h.local_hour, h.first_minute, h.sum_ln_deci, h.sum_deci, h.sum_n_ships,
                       h.sum_n_moving, h.minutes).where(span).order_by(*order)
            ).all()
            return [
                DayHour(str(d), int(hr), m, _mean(ln, n), _mean(dv, n), _mean(ns, n), _mean(nm, n), int(n))
                for d, hr, m, ln, dv, ns, nm, n in summed
            ]
        firsts = conn.execute(
            select(h.local_date, h.local_hour, h.first_minute, h.first_ln_deci, h.first_deci, h.first_n_ships,
                   h.first_n_moving, h.minutes).where(span).order_by(*order)
        ).all()
        return [
            DayHour(str(d), int(hr), m, float(ln), float(dv), int(ns), int(nm), int(n))
            for d, hr, m, ln, dv, ns, nm, n in firsts
        ]
    c = minutes.c
    where = and_(c.area == area, c.local_date >= first_date, c.local_date <= last_date)
    if point == "mean":
        stmt = (
            select(c.local_date, c.local_hour, func.min(c.minute), func.avg(c.ln_deci), func.avg(c.deci),
                   func.avg(c.n_ships), func.avg(c.n_moving), func.count())
            .where(where)
            .group_by(c.local_date, c.local_hour)
            .order_by(c.local_date, c.local_hour)
        )
        return [
            DayHour(str(d), int(h), m, float(ln), float(dv), float(ns), float(nm), int(n))
            for d, h, m, ln, dv, ns, nm, n in conn.execute(stmt)
        ]
    first = (
        select(c.local_date.label("date"), c.local_hour.label("hour"), func.min(c.minute).label("first_minute"),
               func.count().label("n"))
        .where(where)
        .group_by(c.local_date, c.local_hour)
        .subquery()
    )
    stmt = (
        select(first.c.date, first.c.hour, c.minute, c.ln_deci, c.deci, c.n_ships, c.n_moving, first.c.n)
        .join_from(first, minutes, and_(c.area == area, c.minute == first.c.first_minute))
        .order_by(first.c.date, first.c.hour)
    )
    return [
        DayHour(str(d), int(h), m, float(ln), float(dv), int(ns), int(nm), int(n))
        for d, h, m, ln, dv, ns, nm, n in conn.execute(stmt)
    ]
