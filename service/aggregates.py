"""Monthly, hour-of-day and daily aggregates of the per-minute index (docs/method.md §8).

All aggregates run in SQL over the ``minutes`` table (SQLite or PostgreSQL),
grouping on the stored ``local_month`` / ``local_date`` / ``local_hour``
columns (the minute in its area's time zone), so a year of minutes is one
indexed scan rather than a transfer of every row. Only minutes that exist
count (a minute with no ship has no row); each result says how many were
covered.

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
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

from sqlalchemy import Connection, and_, func, select

from ingest.errors import InputError
from service.engine import ln_deci
from service.store.schema import minutes

Scale = Literal["log", "linear"]
SCALES: tuple[str, ...] = ("log", "linear")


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


def _month_filter(area: str, start_month: str | None, end_month: str | None) -> list:
    conds = [minutes.c.area == area]
    if start_month is not None:
        conds.append(minutes.c.local_month >= start_month)
    if end_month is not None:
        conds.append(minutes.c.local_month <= end_month)
    return conds


def monthly(
    conn: Connection,
    area: str,
    *,
    start_month: str | None = None,
    end_month: str | None = None,
    scale: str = "log",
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

    Returns
    -------
    list of MonthStats
        One per month with at least one minute, in month order; ``minutes``
        is the number of stored minutes in it.
    """
    scale = check_scale(scale)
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
    out = []
    for month, lmax, lmin, lmean, dmax, dmin, dmean, n in conn.execute(stmt):
        if scale == "log":
            vals = (float(lmax), float(lmin), float(lmean))
        else:
            vals = (ln0(dmax), ln0(dmin), ln0(dmean))
        out.append(MonthStats(month, *vals, int(n), float(dmean)))
    return out


def hourly(
    conn: Connection,
    area: str,
    *,
    start_month: str | None = None,
    end_month: str | None = None,
    scale: str = "log",
) -> list[HourStats]:
    """Mean index for each local hour 0-23 of each month (Figure 20).

    Parameters
    ----------
    conn, area, start_month, end_month, scale
        As :func:`monthly`; ``linear`` gives ``ln(mean(deci))`` per cell.

    Returns
    -------
    list of HourStats
        Ordered by month, then hour; cells without minutes are absent.
    """
    scale = check_scale(scale)
    c = minutes.c
    stmt = (
        select(c.local_month, c.local_hour, func.avg(c.ln_deci), func.avg(c.deci), func.count())
        .where(and_(*_month_filter(area, start_month, end_month)))
        .group_by(c.local_month, c.local_hour)
        .order_by(c.local_month, c.local_hour)
    )
    out = []
    for month, hour, lmean, dmean, n in conn.execute(stmt):
        mean = float(lmean) if scale == "log" else ln0(dmean)
        out.append(HourStats(month, int(hour), mean, int(n), float(dmean)))
    return out


def daily(conn: Connection, area: str, local_date: str) -> list[HourFirst]:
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

    Returns
    -------
    list of HourFirst
        In hour order; hours without any stored minute are absent.
    """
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
    return [
        HourFirst(int(h), m, float(ln), float(d), int(ns), int(nm)) for h, m, ln, d, ns, nm in conn.execute(stmt)
    ]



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


def daily_range(conn: Connection, area: str, first_date: str, last_date: str, point: str = "first") -> list[DayHour]:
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

    Returns
    -------
    list of DayHour
        Ordered by date, then hour; hours without any stored minute are
        absent. Hours are grouped by their number 0-23 as in :func:`daily`.
    """
    if point not in DAILY_POINTS:
        raise InputError(f"point: {point!r} is not a point; use 'first' or 'mean'", details={"parameter": "point"})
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
