"""Aggregates of docs/method.md §8: ``/monthly`` (Table 10), ``/hourly`` (Figure 20), ``/daily`` (Figure 22).

Computed in SQL by :mod:`service.aggregates` (through the store's
:class:`~service.store.read.Reader`) from the hour summary ``hour_stats``, O(hours)
rows, and cached until the store is written again (:class:`service.api.db.ResultCache`).
"""

from __future__ import annotations

from typing import Literal

from fastapi import Query

from service import aggregates
from service.api.context import AREA_PATH, Ctx
from service.api.errors import invalid_parameter
from service.api.params import (
    check_date_range,
    check_month_range,
    check_order,
    iso,
    local_date,
    parse_date,
    parse_month,
)
from service.api.routes import api_router
from service.api.schemas import (
    DailyOut,
    DayHourOut,
    HourlyOut,
    HourOut,
    JSONBytes,
    MonthlyOut,
    MonthOut,
    encode,
)

router = api_router()

SCALE_Q = Query(
    "log",
    description="log: statistics of the per-minute ln_deci (the thesis's); linear: ln of the statistics of DECI "
    "(ln(0) = 0). A mean of logs and a log of means differ.",
)
MONTH_START_Q = Query(None, description="first month YYYY-MM, inclusive, in the area's time zone (an ISO date or "
                      "time is accepted and its month taken)")
MONTH_END_Q = Query(None, description="last month YYYY-MM, inclusive; start..end cover at most api.max_range_days "
                    "days (open bounds: the stored months)")


async def _bounded_months(ctx: Ctx, area: str, timezone: str, m0: str | None, m1: str | None) -> None:
    """Months ``m0..m1`` (open bounds: the area's stored months) within ``api.max_range_days``."""
    max_days = ctx.settings.api.max_range_days
    if m0 is None or m1 is None:
        lo, hi = await ctx.stored_span(area)
        m0 = m0 or parse_month("start", iso(lo), timezone)
        m1 = m1 or parse_month("end", iso(hi), timezone)
    check_month_range("start", m0, "end", m1, max_days)


@router.get(
    "/areas/{area}/monthly",
    response_model=MonthlyOut,
    summary="Monthly max, min, mean (Table 10)",
    description="Per calendar month of the area's time zone: max, min and mean of ln_deci over the stored "
    "minutes, and how many minutes were covered. Months without minutes are absent.",
    tags=["aggregates"],
)
async def monthly(
    ctx: Ctx,
    area: str = AREA_PATH,
    start: str | None = MONTH_START_Q,
    end: str | None = MONTH_END_Q,
    scale: Literal["log", "linear"] = SCALE_Q,
) -> JSONBytes:
    a = ctx.area(area)
    m0, m1 = parse_month("start", start, a.timezone), parse_month("end", end, a.timezone)
    check_order("start", m0, "end", m1)
    await _bounded_months(ctx, area, a.timezone, m0, m1)

    def compute() -> bytes:
        rows = ctx.reader.monthly(area, start_month=m0, end_month=m1, scale=scale)
        return encode(MonthlyOut(area=area, timezone=a.timezone, scale=scale,
                                 items=[MonthOut(**r.as_dict()) for r in rows]))

    return JSONBytes(await ctx.cache.get(("monthly", area, m0, m1, scale), compute, stale_ok=True))


@router.get(
    "/areas/{area}/hourly",
    response_model=HourlyOut,
    summary="Mean by hour of day (Figure 20)",
    description="Mean ln_deci for each hour 0-23 of the area's time zone, for one month (`month`) or each "
    "month of `start`..`end` (all months when none is given), with the minutes covered per cell.",
    tags=["aggregates"],
)
async def hourly(
    ctx: Ctx,
    area: str = AREA_PATH,
    month: str | None = Query(None, description="one month YYYY-MM (not with start/end)"),
    start: str | None = MONTH_START_Q,
    end: str | None = MONTH_END_Q,
    scale: Literal["log", "linear"] = SCALE_Q,
) -> JSONBytes:
    a = ctx.area(area)
    if month is not None and (start is not None or end is not None):
        raise invalid_parameter("month", "give either month or start/end, not both")
    if month is not None:
        m0 = m1 = parse_month("month", month, a.timezone)
    else:
        m0, m1 = parse_month("start", start, a.timezone), parse_month("end", end, a.timezone)
        check_order("start", m0, "end", m1)
        await _bounded_months(ctx, area, a.timezone, m0, m1)

    def compute() -> bytes:
        rows = ctx.reader.hourly(area, start_month=m0, end_month=m1, scale=scale)
        return encode(HourlyOut(area=area, timezone=a.timezone, scale=scale,
                                items=[HourOut(**r.as_dict()) for r in rows]))

    return JSONBytes(await ctx.cache.get(("hourly", area, m0, m1, scale), compute, stale_ok=True))


DATE_START_Q = Query(None, description="first date YYYY-MM-DD, inclusive, in the area's time zone (not with date)")
DATE_END_Q = Query(None, description="last date YYYY-MM-DD, inclusive; start..end cover at most "
                   "api.max_range_days days (an open bound: the area's first or last stored date)")


@router.get(
    "/areas/{area}/daily",
    response_model=DailyOut,
    summary="Day by day, hour by hour (Figure 22)",
    description="For each hour of each date of the area's time zone, one point: with `point=first` (the "
    "default, the thesis's Figure 22) the ln_deci, deci, n_ships and n_moving of the *first* stored minute of "
    "that hour, not a mean; with `point=mean` the means of those over the hour's stored minutes (ln_deci: a mean "
    "of logs). Each point says how many minutes the hour stored. One date (`date`) or the dates `start`..`end` "
    "(both inclusive, as /monthly and /hourly take months; one open bound is the area's first or last stored "
    "date). Hours without minutes are absent; on the night clocks go back the repeated hour is one point (its "
    "first minute the earlier one).",
    tags=["aggregates"],
)
async def daily(
    ctx: Ctx,
    area: str = AREA_PATH,
    date: str | None = Query(None, description="one date YYYY-MM-DD in the area's time zone (not with start/end)",
                             examples=["2026-03-01"]),
    start: str | None = DATE_START_Q,
    end: str | None = DATE_END_Q,
    point: Literal["first", "mean"] = Query("first", description="first: each hour's first stored minute "
                                            "(Figure 22); mean: the means over each hour's stored minutes"),
) -> JSONBytes:
    a = ctx.area(area)
    if date is not None and (start is not None or end is not None):
        raise invalid_parameter("date", "give either date or start/end, not both")
    if date is None and start is None and end is None:
        raise invalid_parameter("date", "give date=YYYY-MM-DD, or start and/or end (dates YYYY-MM-DD)")
    d0: str | None
    d1: str | None
    if date is not None:
        d0 = d1 = parse_date("date", date)
    else:
        d0 = parse_date("start", start) if start is not None else None
        d1 = parse_date("end", end) if end is not None else None
        check_order("start", d0, "end", d1)
        if d0 is None or d1 is None:
            lo, hi = await ctx.stored_span(area)
            if lo is None:  # nothing stored: an empty series of the one bound given
                d0 = d1 = d0 or d1
            else:
                d0 = d0 or local_date(lo, a.timezone)
                d1 = d1 or local_date(hi, a.timezone)
                check_order("start", d0, "end", d1)
    assert d0 is not None and d1 is not None
    first, last = d0, d1
    check_date_range("start", first, "end", last, ctx.settings.api.max_range_days)

    def compute() -> bytes:
        with ctx.reader.connect() as conn:
            rows = aggregates.daily_range(conn, area, first, last, point)
        items = [DayHourOut(**{**r.as_dict(), "minute": iso(r.minute)}) for r in rows]  # type: ignore[arg-type]
        return encode(DailyOut(area=area, timezone=a.timezone, date=first if first == last else None, start=first,
                               end=last, point=point, items=items))

    return JSONBytes(await ctx.cache.get(("daily", area, first, last, point), compute, stale_ok=True))
