"""The monthly (and yearly) report job: numbers, charts and one self-contained HTML page.

A report covers one area and a period of whole calendar months in the area's
time zone (one month, or a year). Its numbers are the aggregates of docs/method.md
§8 over the per-minute ``ln_deci`` of the minutes that exist:

* the thesis's Table 10 row of each month (max, min, mean ``ln_deci`` and the
  minutes covered);
* the 24 hour-of-day means of Figure 20, for the period's months and the
  months before them (the comparison profile);
* the Figure 22 series: for each hour of each day, ``ln_deci`` and
  ``n_ships`` at the first stored minute of the hour;
* the busiest and quietest hours of the day and days (never the same hour or
  day in both lists), ship counts, and the ingest quality figures of the
  ``ingest_stats`` table;
* the alert episodes of the ``alerts`` table that overlap the period (opened,
  closed, rule, peak ln DECI and percentile, the peak minute's top
  contributors, also in words).

A period with fewer stored minutes than it has minutes is *partial*; the page
says so in a banner ("partial: 74 of 44,640 minutes"). The page opens with two
plain sentences on what DECI is and how to read ln DECI, has a print
stylesheet (A4, no chart split across pages, no dark backgrounds) and fits a
phone's width (tables scroll inside their box, charts scale to the width).
The comparison of every area in one month is :mod:`service.reports_areas`.

The numbers come from one of two places, which must agree (a test checks):

* :func:`data_from_rows`: the stored rows, aggregated here with pandas, an
  independent restatement of §8;
* :func:`data_from_api`: the service's own REST API (``/monthly``,
  ``/hourly``, ``/daily``, ``/minutes``), i.e. the SQL aggregates.

:func:`write_report` renders a :class:`ReportData` to ``report.json``,
``report.csv``, three charts as PNG and SVG and ``report.html``. The output is
a pure function of the data (no clock, no random ids), so re-running the job
overwrites the same files with the same bytes.

Log-scale convention throughout: ``ln DECI`` is the natural logarithm of DECI,
and a minute with ``DECI = 0`` is shown as ``0`` (thesis footnote 9).
"""

from __future__ import annotations

import base64
import calendar
import csv
import html
import io
import json
import math
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, date, datetime, timedelta
from itertools import zip_longest
from pathlib import Path
from typing import Any, Literal
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd

from ingest.errors import InputError, NotFound
from service.risk.explain import share_in_words

LN_LABEL = "ln DECI (natural log; DECI = 0 shown as 0)"
"""Axis label of every log-scale quantity in the report."""

REPORT_FILES = (
    "report.json",
    "report.csv",
    "hourly_profile.png",
    "hourly_profile.svg",
    "daily_trend.png",
    "daily_trend.svg",
    "distribution.png",
    "distribution.svg",
    "report.html",
)
"""Every file :func:`write_report` writes (and overwrites) in the output directory."""

COMPARISON_MONTHS = 3
"""How many months before a one-month report its hour-of-day chart compares against."""

TOP_N = 3
"""How many busiest and quietest hours and days the report lists."""

_MONTH_RE = re.compile(r"^(\d{4})-(\d{2})$")


class NoData(NotFound):
    """The period has no stored minute for the area: there is nothing to report."""

    code = "no_data"


# --------------------------------------------------------------------------- periods


@dataclass(frozen=True)
class Period:
    """Whole calendar months ``first_month`` … ``last_month`` (``YYYY-MM``), in an area's time zone."""

    first_month: str
    last_month: str
    label: str

    @classmethod
    def month(cls, text: str) -> Period:
        """One month, ``YYYY-MM``."""
        _month_index(text, "--month")
        return cls(text, text, text)

    @classmethod
    def year(cls, text: str | int) -> Period:
        """The twelve months of a year, ``YYYY``."""
        s = str(text).strip()
        if not re.fullmatch(r"\d{4}", s):
            raise InputError(f"--year: {text!r} is not a year; write four digits, e.g. --year 2016")
        return cls(f"{s}-01", f"{s}-12", s)

    @classmethod
    def previous_month(cls, now: datetime, timezone: str) -> Period:
        """The calendar month before the one ``now`` falls in, in ``timezone``."""
        local = now.astimezone(ZoneInfo(timezone))
        return cls.month(_month_name(_month_index(f"{local.year:04d}-{local.month:02d}") - 1))

    @property
    def months(self) -> list[str]:
        a, b = _month_index(self.first_month), _month_index(self.last_month)
        return [_month_name(i) for i in range(a, b + 1)]

    @property
    def is_year(self) -> bool:
        return len(self.months) > 1

    def comparison_months(self) -> list[str]:
        """Months before the period shown in the hour-of-day chart (none for a year: it has its own)."""
        if self.is_year:
            return []
        i = _month_index(self.first_month)
        return [_month_name(j) for j in range(i - COMPARISON_MONTHS, i)]

    def utc_bounds(self, timezone: str, *, months: Iterable[str] | None = None) -> tuple[datetime, datetime]:
        """``[start, end)`` in UTC of the period (or of ``months``), local midnights of the 1st."""
        names = sorted(months) if months is not None else self.months
        return month_start_utc(names[0], timezone), month_start_utc(_month_name(_month_index(names[-1]) + 1), timezone)

    def dates(self) -> list[str]:
        """Every local date of the period, ``YYYY-MM-DD``."""
        out: list[str] = []
        for m in self.months:
            y, mo = int(m[:4]), int(m[5:])
            out.extend(f"{m}-{d:02d}" for d in range(1, calendar.monthrange(y, mo)[1] + 1))
        return out


def _month_index(text: str, name: str = "month") -> int:
    match = _MONTH_RE.match(str(text))
    if not match or not 1 <= int(match.group(2)) <= 12:
        raise InputError(f"{name}: {text!r} is not a month; write YYYY-MM, e.g. {name} 2016-01, or 'previous'")
    return int(match.group(1)) * 12 + int(match.group(2)) - 1


def _month_name(index: int) -> str:
    return f"{index // 12:04d}-{index % 12 + 1:02d}"


def month_start_utc(month: str, timezone: str) -> datetime:
    """The UTC instant of local midnight on the 1st of ``month`` in ``timezone``."""
    local = datetime(int(month[:4]), int(month[5:]), 1, tzinfo=ZoneInfo(timezone))
    return local.astimezone(UTC)


# --------------------------------------------------------------------------- the data of a report


@dataclass
class ReportData:
    """Everything a report shows, before rendering.

    Attributes
    ----------
    monthly : DataFrame
        ``month, max, min, mean, minutes``: Table 10, one row per month of the
        period that has minutes (``ln_deci``).
    hourly : DataFrame
        ``month, hour, mean, minutes``: Figure 20, for the period's months and
        the comparison months (hours in the area's time zone).
    hour_points : DataFrame
        ``date, hour, minute, ln_deci, n_ships``: Figure 22, the first stored
        minute of each local hour of each day of the period.
    minutes : DataFrame
        ``minute, deci, ln_deci, n_ships, n_moving``: every stored minute of the
        period, sorted (``minute`` UTC-aware).
    distinct_mmsi : int or None
        Ships seen in the period (``None`` when the store keeps no ship rows).
    ingest : dict or None
        Sums of ``ingest_stats`` over the period (every source feeding the store).
    alerts : list of dict
        The ``alerts`` rows of the area that overlap the period, oldest first
        (:meth:`service.store.read.Reader.alerts_overlapping`; times as
        datetimes or ISO 8601 text, ``top`` decoded).
    """

    area: str
    timezone: str
    coord_mode: str
    period: Period
    monthly: pd.DataFrame
    hourly: pd.DataFrame
    hour_points: pd.DataFrame
    minutes: pd.DataFrame
    distinct_mmsi: int | None = None
    position_noise_m: float = 0.0
    """The position noise σ (metres) the area's minutes were computed with (0 = the thesis's index)."""
    ingest: dict[str, Any] | None = None
    alerts: list[dict[str, Any]] = field(default_factory=list)
    source: str = "store"
    extras: dict[str, Any] = field(default_factory=dict)

    def require_data(self) -> None:
        """Raise :class:`NoData` when the period has no minute."""
        if self.minutes.empty:
            raise NoData(
                f"area {self.area!r} has no stored minutes in {self.period.label} "
                f"({self.timezone}); nothing to report. Check the area and the period, "
                "or run the worker/backfill for it first",
                details={"area": self.area, "period": self.period.label},
            )


def _local(minutes: pd.Series, timezone: str) -> pd.Series:
    return pd.to_datetime(minutes, utc=True).dt.tz_convert(ZoneInfo(timezone))


def aggregate_minutes(frame: pd.DataFrame, timezone: str) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Table 10, Figure 20 and Figure 22 of docs/method.md §8 from per-minute rows, with pandas.

    Parameters
    ----------
    frame : DataFrame
        At least ``minute`` (UTC), ``ln_deci`` and ``n_ships``.
    timezone : str
        The area's IANA time zone; months, dates and hours are local.

    Returns
    -------
    monthly, hourly, hour_points : DataFrame
        As the attributes of :class:`ReportData` (empty frames for no rows).
    """
    local = _local(frame["minute"], timezone)
    f = pd.DataFrame(
        {
            "minute": pd.to_datetime(frame["minute"], utc=True),
            "ln_deci": frame["ln_deci"].astype("float64").to_numpy(),
            "n_ships": frame["n_ships"].astype("int64").to_numpy(),
            "month": local.dt.strftime("%Y-%m").to_numpy(),
            "date": local.dt.strftime("%Y-%m-%d").to_numpy(),
            "hour": local.dt.hour.astype("int64").to_numpy(),
        }
    )
    monthly = (
        f.groupby("month", sort=True)["ln_deci"].agg(["max", "min", "mean", "size"]).rename(columns={"size": "minutes"})
    ).reset_index()
    hourly = (
        f.groupby(["month", "hour"], sort=True)["ln_deci"].agg(["mean", "size"]).rename(columns={"size": "minutes"})
    ).reset_index()
    first = f.sort_values("minute", kind="stable").groupby(["date", "hour"], sort=True).head(1)
    hour_points = first[["date", "hour", "minute", "ln_deci", "n_ships"]].sort_values(["date", "hour"])
    for df in (monthly, hourly):
        df["minutes"] = df["minutes"].astype("int64")
    return monthly, hourly.reset_index(drop=True), hour_points.reset_index(drop=True)


def data_from_rows(
    minutes: pd.DataFrame,
    *,
    area: str,
    timezone: str,
    period: Period,
    coord_mode: str = "degrees",
    position_noise_m: float = 0.0,
    ships: pd.DataFrame | None = None,
    ingest_stats: pd.DataFrame | None = None,
    alerts: Iterable[Mapping[str, Any]] = (),
) -> ReportData:
    """A report's data from stored rows, aggregated with pandas (docs/method.md §8).

    Parameters
    ----------
    minutes : DataFrame
        Stored minute rows of the area, at least over the period and the
        comparison months (``minute, deci, ln_deci, n_ships, n_moving``).
    ships : DataFrame, optional
        Ship rows (``minute, mmsi``) of the period, for the distinct MMSIs.
    ingest_stats : DataFrame, optional
        ``ingest_stats`` rows of the period.
    alerts : iterable of dict, optional
        ``alerts`` rows of the area overlapping the period.
    """
    rows = _minutes_frame(minutes)
    start, end = period.utc_bounds(timezone)
    in_period = rows[(rows["minute"] >= start) & (rows["minute"] < end)].reset_index(drop=True)
    wanted = set(period.months) | set(period.comparison_months())
    monthly, hourly, hour_points = aggregate_minutes(rows, timezone)
    monthly = monthly[monthly["month"].isin(period.months)].reset_index(drop=True)
    hourly = hourly[hourly["month"].isin(wanted)].reset_index(drop=True)
    hour_points = hour_points[hour_points["minute"].between(start, end, inclusive="left")].reset_index(drop=True)
    distinct = None
    if ships is not None and len(ships.columns):
        s = ships[(pd.to_datetime(ships["minute"], utc=True) >= start) & (pd.to_datetime(ships["minute"], utc=True) < end)]
        distinct = int(s["mmsi"].nunique())
    return ReportData(
        area=area,
        timezone=timezone,
        coord_mode=coord_mode,
        position_noise_m=position_noise_m,
        period=period,
        monthly=monthly,
        hourly=hourly,
        hour_points=hour_points,
        minutes=in_period,
        distinct_mmsi=distinct,
        ingest=summarise_ingest(ingest_stats) if ingest_stats is not None else None,
        alerts=[dict(a) for a in alerts],
        source="store",
    )


def _minutes_frame(frame: pd.DataFrame) -> pd.DataFrame:
    if frame is None or frame.empty:
        return pd.DataFrame(
            {
                "minute": pd.Series([], dtype="datetime64[ns, UTC]"),
                "deci": pd.Series([], dtype="float64"),
                "ln_deci": pd.Series([], dtype="float64"),
                "n_ships": pd.Series([], dtype="int64"),
                "n_moving": pd.Series([], dtype="int64"),
                "n_no_length": pd.Series([], dtype="int64"),
                "n_no_interval": pd.Series([], dtype="int64"),
            }
        )
    out = pd.DataFrame(
        {
            "minute": pd.to_datetime(frame["minute"], utc=True),
            "deci": frame["deci"].astype("float64"),
            "ln_deci": frame["ln_deci"].astype("float64"),
            "n_ships": frame["n_ships"].astype("int64"),
            "n_moving": frame["n_moving"].astype("int64"),
            **{k: frame[k].astype("int64") for k in ("n_no_length", "n_no_interval") if k in frame},
        }
    )
    return out.sort_values("minute", kind="stable").reset_index(drop=True)


def summarise_ingest(stats: pd.DataFrame) -> dict[str, Any]:
    """Sums of the ``ingest_stats`` rows: messages, positions, statics, duplicates, late, rejects by reason."""
    counts = ("messages", "positions", "statics", "duplicates", "late", "rejected")
    out: dict[str, Any] = {k: int(stats[k].sum()) if k in stats and len(stats) else 0 for k in counts}
    reasons: dict[str, int] = {}
    if "rejects_json" in stats:
        for text in stats["rejects_json"].dropna():
            for reason, n in (json.loads(text) if isinstance(text, str) else dict(text)).items():
                reasons[reason] = reasons.get(reason, 0) + int(n)
    out["rejects_by_reason"] = dict(sorted(reasons.items()))
    warnings: dict[str, int] = {}
    for text in stats["warnings_json"].dropna() if "warnings_json" in stats else ():
        for reason, n in (json.loads(text) if isinstance(text, str) else dict(text)).items():
            warnings[reason] = warnings.get(reason, 0) + int(n)
    out["warnings_by_reason"] = dict(sorted(warnings.items()))  # field warnings: reports kept, a field nulled
    out["sources"] = sorted(map(str, stats["source"].unique())) if "source" in stats and len(stats) else []
    out["reject_rate"] = out["rejected"] / out["messages"] if out["messages"] else None
    return out


# --------------------------------------------------------------------------- reading the stores


def require_store(settings: Any) -> None:
    """Raise :class:`NoData` when the configured store does not exist (instead of creating an empty one)."""
    from sqlalchemy.engine import make_url

    url = make_url(settings.store.database_url)
    if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
        path = Path(url.database)
        if not path.is_file():
            raise NoData(
                f"no store at {path} (store.database_url {settings.store.database_url!r}); nothing to report. "
                "Check --config, or fill the store with `deci backfill` or `deci ingest` first",
                details={"database": str(path)},
            )


def _reader(settings: Any) -> Any:
    """The store's :class:`~service.store.read.Reader`; a database that cannot be reached is a :class:`SourceError`."""
    import sqlalchemy as sa

    from ingest.errors import SourceError
    from service.store.read import Reader

    require_store(settings)
    reader = Reader.from_settings(settings)
    try:
        reader.ping()
    except sa.exc.OperationalError as exc:
        reader.close()
        raise SourceError(
            f"store.database_url: cannot open the store ({str(exc.orig).strip() or type(exc.orig).__name__}); "
            "check the URL, that the database runs and that this user may read it"
        ) from None
    return reader


def read_store_rows(settings: Any, area: str, start: datetime, end: datetime) -> dict[str, pd.DataFrame | None]:
    """The stored minutes, ship counts and ``ingest_stats`` rows in ``[start, end)``, for the SQL path.

    Minute rows and ingest counters come through :class:`service.store.Store`
    (its fast columnar SQL reads); the distinct MMSIs are counted in SQL
    (``ships``: ``n_distinct`` and ``rows``) instead of reading every ship row.
    """
    from service.store import open_store
    from service.store.read import SERIES_COLUMNS

    with _reader(settings) as reader:
        if not reader.has_store():
            return {"minutes": None, "ships": None, "ingest_stats": None}
        n_distinct, n_rows = reader.ship_counts(area, start, end)
        with open_store(settings, create=False) as store:  # the reader's engine: one pool
            minutes = store.read_minutes(area, start, end)[list(SERIES_COLUMNS)]
            stats = store.read_stats(start=start, end=end)
    ships = pd.DataFrame({"n_distinct": [int(n_distinct)], "rows": [int(n_rows)]})
    return {"minutes": minutes, "ships": ships, "ingest_stats": stats}


def read_alerts(settings: Any, area: str, start: datetime, end: datetime) -> list[dict[str, Any]]:
    """The ``alerts`` rows of ``area`` that overlap ``[start, end)``, oldest first (empty without a store)."""
    with _reader(settings) as reader:
        if not reader.has_store():
            return []
        return reader.alerts_overlapping(area, start, end)


def data_from_store(settings: Any, area: str, period: Period, *,
                    source: Literal["sql", "parquet"] = "sql") -> ReportData:
    """A report's data from the store's rows, aggregated here with pandas (:func:`data_from_rows`).

    Parameters
    ----------
    source : {"sql", "parquet"}
        Which backend of :class:`service.store.Store` to read the rows from.
    """
    from service.store import open_store

    a = settings.area(area)
    months = period.months + period.comparison_months()
    start, end = period.utc_bounds(a.timezone, months=months)
    p_start, p_end = period.utc_bounds(a.timezone)
    require_store(settings)
    with open_store(settings, create=False) as store:
        minutes = store.read_minutes(area, start, end, source=source)
        ships = store.read_ships(area, start=p_start, end=p_end, source=source)
        stats = store.read_stats(start=p_start, end=p_end)
    alerts = read_alerts(settings, area, p_start, p_end)
    return data_from_rows(
        minutes,
        area=area,
        timezone=a.timezone,
        period=period,
        coord_mode=settings.coord_mode_of(a),
        position_noise_m=settings.position_noise_m_of(a),
        ships=ships if len(ships) else None,
        ingest_stats=stats,
        alerts=alerts,
    )


def _add_store_extras(data: ReportData, settings: Any, rows_period: dict | None) -> None:
    """Distinct MMSIs and ingest figures of the period, from the store (the API does not serve them)."""
    start, end = data.period.utc_bounds(data.timezone)
    rows = rows_period or read_store_rows(settings, data.area, start, end)
    ships = rows["ships"]
    if ships is not None and int(ships["rows"].iloc[0]) > 0:
        data.distinct_mmsi = int(ships["n_distinct"].iloc[0])
    stats = rows["ingest_stats"]
    if stats is not None:
        data.ingest = summarise_ingest(stats)


# --------------------------------------------------------------------------- the SQL aggregates as a source


def data_from_aggregates(settings: Any, area: str, period: Period) -> ReportData:
    """A report's data from :mod:`service.aggregates` (the SQL the API runs) on the store.

    The per-minute rows of the period are read too, for the distribution,
    ship counts and daily means.
    """
    a = settings.area(area)
    start, end = period.utc_bounds(a.timezone)
    rows = read_store_rows(settings, area, start, end)
    minutes = _minutes_frame(rows["minutes"])
    months = period.comparison_months() + period.months
    with _reader(settings) as reader:
        if not reader.has_store():
            monthly, hourly, points = [], [], []
        else:
            monthly = [m.as_dict() for m in reader.monthly(
                area, start_month=period.first_month, end_month=period.last_month)]
            hourly = [h.as_dict() for h in reader.hourly(area, start_month=months[0], end_month=months[-1])]
            dates = sorted(set(_local(minutes["minute"], a.timezone).dt.strftime("%Y-%m-%d"))) if len(minutes) else []
            points = [
                {"date": d, **p.as_dict()} for d, day in reader.daily_of_dates(area, dates).items() for p in day
            ]
    hour_points = pd.DataFrame(points, columns=["date", "hour", "minute", "ln_deci", "n_ships"])
    if not hour_points.empty:
        hour_points["minute"] = pd.to_datetime(hour_points["minute"], utc=True)
    data = ReportData(
        area=area,
        timezone=a.timezone,
        coord_mode=settings.coord_mode_of(a),
        position_noise_m=settings.position_noise_m_of(a),
        period=period,
        monthly=_typed(pd.DataFrame(monthly, columns=["month", "max", "min", "mean", "minutes"]), {"minutes": "int64"}),
        hourly=_typed(pd.DataFrame(hourly, columns=["month", "hour", "mean", "minutes"]),
                      {"hour": "int64", "minutes": "int64"}),
        hour_points=_typed(hour_points, {"hour": "int64", "n_ships": "int64"}),
        minutes=minutes,
        alerts=read_alerts(settings, area, start, end),
        source="sql",
    )
    _add_store_extras(data, settings, rows_period=rows)
    return data


# --------------------------------------------------------------------------- the API as a source


def _get(client: Any, path: str, params: Mapping[str, Any] | None = None) -> Any:
    resp = client.get(path, params=dict(params or {}))
    if resp.status_code == 404:
        raise NotFound(f"GET {path}: 404 {resp.text[:200]}")
    if resp.status_code >= 400:
        raise InputError(f"GET {path} {dict(params or {})}: HTTP {resp.status_code}: {resp.text[:300]}")
    return resp.json()


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).isoformat().replace("+00:00", "Z")


def _api_minutes(client: Any, area: str, start: datetime, end: datetime) -> pd.DataFrame:
    items: list[dict] = []
    params: dict[str, Any] = {"start": _iso(start), "end": _iso(end)}
    for _ in range(100_000):
        page = _get(client, f"/api/v1/areas/{area}/minutes", params)
        items.extend(page["items"])
        cursor = page.get("next_cursor")
        if not cursor:
            break
        params = {"start": _iso(start), "end": _iso(end), "cursor": cursor}
    from service.store.read import SERIES_COLUMNS

    frame = pd.DataFrame(items, columns=list(SERIES_COLUMNS))
    return frame


def _api_alerts(client: Any, area: str, start: datetime, end: datetime) -> list[dict[str, Any]]:
    """``GET /api/v1/alerts`` of ``area`` overlapping ``[start, end)``, every page, oldest first."""
    items: list[dict] = []
    params: dict[str, Any] = {"area": area, "since": _iso(start), "until": _iso(end)}
    for _ in range(100_000):
        page = _get(client, "/api/v1/alerts", params)
        items.extend(page["items"])
        cursor = page.get("next_cursor")
        if not cursor:
            break
        params = {"area": area, "since": _iso(start), "until": _iso(end), "cursor": cursor}
    return sorted(items, key=lambda a: (_utc_of(a["opened_minute"]), a["id"]))


def data_from_api(client: Any, area: str, period: Period, *, settings: Any = None) -> ReportData:
    """A report's data from the REST API (the SQL aggregates the dashboard shows).

    Parameters
    ----------
    client : httpx.Client or starlette TestClient
        With ``base_url`` set to the service (``get(path, params=...)``).
    settings : Settings, optional
        When given, distinct MMSIs and ingest figures (which the API does not
        serve) are read from its store.
    """
    areas = _get(client, "/api/v1/areas")
    meta = next((a for a in areas if a["name"] == area), None)
    if meta is None:
        raise NotFound(f"area {area!r} is not served by the API; it serves {', '.join(a['name'] for a in areas)}")
    tz = meta.get("timezone") or "UTC"
    start, end = period.utc_bounds(tz)
    minutes = _minutes_frame(_api_minutes(client, area, start, end))

    monthly = pd.DataFrame(
        _get(client, f"/api/v1/areas/{area}/monthly", {"start": period.first_month, "end": period.last_month})["items"],
        columns=["month", "max", "min", "mean", "minutes"],
    )
    monthly = monthly[monthly["month"].isin(period.months) & (monthly["minutes"] > 0)].reset_index(drop=True)

    months = period.comparison_months() + period.months
    hourly = pd.DataFrame(
        _get(client, f"/api/v1/areas/{area}/hourly", {"start": months[0], "end": months[-1]})["items"],
        columns=["month", "hour", "mean", "minutes"],
    )
    hourly = hourly[(hourly["minutes"].fillna(0) > 0) & hourly["month"].isin(months)]
    hourly = hourly.sort_values(["month", "hour"]).reset_index(drop=True)

    points: list[dict] = []
    if not minutes.empty:
        local_dates = set(_local(minutes["minute"], tz).dt.strftime("%Y-%m-%d"))
        for d in sorted(local_dates):
            for item in _get(client, f"/api/v1/areas/{area}/daily", {"date": d})["items"]:
                if item.get("minute") is not None and item.get("ln_deci") is not None:
                    points.append({"date": d, **item})
    hour_points = pd.DataFrame(points, columns=["date", "hour", "minute", "ln_deci", "n_ships"])
    if not hour_points.empty:
        hour_points["minute"] = pd.to_datetime(hour_points["minute"], utc=True)
        hour_points = hour_points.sort_values(["date", "hour"]).reset_index(drop=True)

    data = ReportData(
        area=area,
        timezone=tz,
        coord_mode=meta.get("coord_mode", "degrees"),
        position_noise_m=float(meta.get("position_noise_m") or 0.0),
        period=period,
        monthly=_typed(monthly, {"minutes": "int64"}),
        hourly=_typed(hourly, {"hour": "int64", "minutes": "int64"}),
        hour_points=_typed(hour_points, {"hour": "int64", "n_ships": "int64"}),
        minutes=minutes,
        alerts=_api_alerts(client, area, start, end),
        source="api",
    )
    if settings is not None:
        _add_store_extras(data, settings, rows_period=None)
    return data


def _typed(frame: pd.DataFrame, types: Mapping[str, str]) -> pd.DataFrame:
    for col, dtype in types.items():
        if col in frame:
            frame[col] = frame[col].astype(dtype)
    return frame


# --------------------------------------------------------------------------- the numbers of a report


def _f(x: Any) -> float | None:
    if x is None:
        return None
    v = float(x)
    return None if math.isnan(v) else v


def _utc_of(value: Any) -> datetime:
    """A stored or served time (aware or naive UTC datetime, ISO 8601 text) as an aware UTC datetime."""
    ts = pd.Timestamp(value)
    ts = ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")
    out: datetime = ts.to_pydatetime()
    return out


def _ship_words(t: Mapping[str, Any]) -> str:
    parts = [share_in_words(float(t.get("share") or 0.0))]
    sog = _f(t.get("sog_knots"))
    if sog is not None:
        parts.append(f"{sog:.1f} kn")
    length = _f(t.get("length_m"))
    if length is not None:
        parts.append(f"{length:.0f} m long")
    n = len(t.get("neighbours") or [])
    parts.append(f"{n} ship{'' if n == 1 else 's'} within its search radius")
    near = _f(t.get("nearest_m"))
    if near is not None:
        parts.append(f"nearest ship {near / 1000:.1f} km away" if near >= 10_000 else f"nearest ship {near:.0f} m away")
    return f"MMSI {int(t['mmsi'])} ({', '.join(parts)})"


def contributors_in_words(top: Iterable[Mapping[str, Any]]) -> str:
    """The peak minute's top contributors of an alert as one plain sentence.

    Names the fewest of the top ships that carry at least
    :data:`service.risk.explain.SENTENCE_SHARE` of the minute's DECI (all of
    them when they carry less), each with its share, speed, length, the
    ships inside its search radius and its nearest ship.

    >>> print(contributors_in_words([{"mmsi": 1, "share": 0.93, "sog_knots": 0.5, "neighbours": [2, 3], "nearest_m": 85.0}]))
    1 ship carries 93 % of the peak minute's DECI: MMSI 1 (93 %, 0.5 kn, 2 ships within its search radius, nearest ship 85 m away).
    """
    from service.risk.explain import SENTENCE_SHARE

    ships = [t for t in top if float(t.get("share") or 0.0) > 0]
    if not ships:
        return "No contributing ship was recorded for the peak minute."
    chosen: list[Mapping[str, Any]] = []
    carried = 0.0
    for t in ships:
        chosen.append(t)
        carried += float(t["share"])
        if carried >= SENTENCE_SHARE:
            break
    n = len(chosen)
    who = f"{n} ship{'' if n == 1 else 's'} carr{'ies' if n == 1 else 'y'}"
    if carried < SENTENCE_SHARE:
        who = f"the top {n} ships carry" if n > 1 else "the top ship carries"
    listed = [_ship_words(t) for t in chosen]
    names = listed[0] if n == 1 else ", ".join(listed[:-1]) + " and " + listed[-1]
    text = f"{who} {share_in_words(min(carried, 1.0))} of the peak minute's DECI: {names}."
    return text[0].upper() + text[1:]


def alert_item(row: Mapping[str, Any]) -> dict[str, Any]:
    """One ``alerts`` row (the store's or the API's) as a report item: times as ISO 8601 UTC, the episode's
    length in minutes (``closed_minute - opened_minute``; None while open) and its contributors in words."""
    opened = _utc_of(row["opened_minute"])
    closed = None if row.get("closed_minute") is None else _utc_of(row["closed_minute"])
    top = [dict(t) for t in row.get("top") or []]
    return {
        "id": str(row["id"]),
        "rule": str(row["rule"]),
        "state": str(row["state"]),
        "opened_minute": _iso(opened),
        "closed_minute": None if closed is None else _iso(closed),
        "duration_minutes": None if closed is None else int((closed - opened) / timedelta(minutes=1)),
        "peak_minute": _iso(_utc_of(row["peak_minute"])),
        "peak_ln_deci": float(row["peak_ln_deci"]),
        "peak_percentile": _f(row.get("peak_percentile")),
        "top": top,
        "contributors": contributors_in_words(top),
    }


def split_extremes(frame: pd.DataFrame, key: str, label: str, n: int = TOP_N) -> tuple[list[dict], list[dict]]:
    """The busiest and the quietest rows of ``frame`` by ``key`` (ties by ``label``), never the same row in both.

    With ``m`` rows, the busiest list has ``min(n, ceil(m / 2))`` rows and the
    quietest ``min(n, m - len(busiest))`` of the others: one day of data is a
    busiest day and no quietest one.

    >>> f = pd.DataFrame({"date": ["2016-02-01"], "mean": [1.5], "minutes": [10]})
    >>> [len(x) for x in split_extremes(f, "mean", "date")]
    [1, 0]
    """
    m = len(frame)
    n_busy = min(n, (m + 1) // 2)
    n_quiet = min(n, m - n_busy)
    busy = frame.sort_values([key, label], ascending=[False, True], kind="stable").head(n_busy)
    rest = frame.drop(index=busy.index)
    quiet = rest.sort_values([key, label], ascending=[True, True], kind="stable").head(n_quiet)

    def rows(part: pd.DataFrame) -> list[dict]:
        return [
            {label: (int(r[label]) if label == "hour" else r[label]), "mean": float(r[key]), "minutes": int(r["minutes"])}
            for _, r in part.iterrows()
        ]

    return rows(busy), rows(quiet)


def summarise(data: ReportData) -> dict[str, Any]:
    """The report's numbers as one JSON-ready dict (what ``report.json`` holds)."""
    data.require_data()
    m = data.minutes
    local = _local(m["minute"], data.timezone)
    period_minutes = int(sum(
        (month_start_utc(_month_name(_month_index(mo) + 1), data.timezone) - month_start_utc(mo, data.timezone))
        / timedelta(minutes=1)
        for mo in data.period.months
    ))

    table10 = [
        {"month": r.month, "max": _f(r.max), "min": _f(r.min), "mean": _f(r.mean), "minutes": int(r.minutes)}
        for r in data.monthly.itertuples(index=False)
    ]
    ln = m["ln_deci"].to_numpy()
    total = {
        "max": float(ln.max()),
        "min": float(ln.min()),
        "mean": float(ln.mean()),
        "minutes": len(m),
        "minutes_in_period": period_minutes,
        "coverage": len(m) / period_minutes,
        "ln_of_mean_deci": math.log(float(m["deci"].mean())) if float(m["deci"].mean()) > 0 else 0.0,
    }

    h = data.hourly
    in_period = h[h["month"].isin(data.period.months)]
    weight = in_period["mean"] * in_period["minutes"]
    by_hour = (
        pd.DataFrame({"hour": in_period["hour"], "w": weight, "minutes": in_period["minutes"]})
        .groupby("hour")[["w", "minutes"]]
        .sum()
    )
    by_hour["mean"] = by_hour["w"] / by_hour["minutes"]
    hour_of_day = [
        {"hour": int(hr), "mean": float(row["mean"]), "minutes": int(row["minutes"])} for hr, row in by_hour.iterrows()
    ]
    profiles = {
        month: {int(r.hour): float(r.mean) for r in g.itertuples(index=False)}
        for month, g in h.groupby("month", sort=True)
    }

    day = pd.DataFrame({"date": local.dt.strftime("%Y-%m-%d"), "ln_deci": ln, "n_ships": m["n_ships"].to_numpy()})
    days = day.groupby("date").agg(mean=("ln_deci", "mean"), minutes=("ln_deci", "size"), mean_ships=("n_ships", "mean"))
    days = days.reset_index()

    hours_frame = by_hour.reset_index()[["hour", "mean", "minutes"]]
    busiest_hours, quietest_hours = split_extremes(hours_frame, "mean", "hour")
    busiest_days, quietest_days = split_extremes(days, "mean", "date")
    all_dates = data.period.dates()
    with_data = set(days["date"])
    ships_at_max = m.loc[m["n_ships"].idxmax()]
    ships = {
        "mean_n_ships": float(m["n_ships"].mean()),
        "max_n_ships": int(m["n_ships"].max()),
        "max_n_ships_minute": _iso(ships_at_max["minute"].to_pydatetime()),
        "mean_n_moving": float(m["n_moving"].mean()),
        "max_n_moving": int(m["n_moving"].max()),
        "distinct_mmsi": data.distinct_mmsi,
        "ship_minutes": int(m["n_ships"].sum()),
        **{f"{k}_ship_minutes": int(m[k].sum()) if k in m else None for k in ("n_no_length", "n_no_interval")},
    }
    return {
        "area": data.area,
        "period": data.period.label,
        "months": data.period.months,
        "timezone": data.timezone,
        "coord_mode": data.coord_mode,
        "position_noise_m": data.position_noise_m,
        "scale": "ln DECI: natural log of the per-minute DECI; a minute with DECI = 0 counts as 0",
        "partial": total["minutes"] < period_minutes,
        "days_in_period": len(all_dates),
        "days_with_data": len(with_data),
        "missing_days": [d for d in all_dates if d not in with_data],
        "first_minute": _iso(m["minute"].iloc[0].to_pydatetime()),
        "last_minute": _iso(m["minute"].iloc[-1].to_pydatetime()),
        "table10": table10,
        "total": total,
        "hour_of_day": hour_of_day,
        "hour_of_day_by_month": profiles,
        "busiest_hours": busiest_hours,
        "quietest_hours": quietest_hours,
        "busiest_days": busiest_days,
        "quietest_days": quietest_days,
        "daily": [
            {"date": r.date, "mean": float(r.mean), "minutes": int(r.minutes), "mean_n_ships": float(r.mean_ships)}
            for r in days.itertuples(index=False)
        ],
        "hour_points": [
            {"date": r.date, "hour": int(r.hour), "minute": _iso(r.minute.to_pydatetime()),
             "ln_deci": float(r.ln_deci), "n_ships": int(r.n_ships)}
            for r in data.hour_points.itertuples(index=False)
        ],
        "ships": ships,
        "ingest": data.ingest,
        "alerts": [alert_item(a) for a in data.alerts],
    }


# --------------------------------------------------------------------------- rendering


def _csv_rows(summary: Mapping[str, Any]) -> Iterator[tuple[str, str, str, Any, str]]:
    """``section, key, sub, value, unit`` rows of report.csv."""
    ln = "ln DECI"
    for row in summary["table10"]:
        for k in ("max", "min", "mean"):
            yield "table10", row["month"], k, row[k], ln
        yield "table10", row["month"], "minutes", row["minutes"], "minutes"
    tot = summary["total"]
    for k in ("max", "min", "mean", "ln_of_mean_deci"):
        yield "total", summary["period"], k, tot[k], ln
    yield "total", summary["period"], "minutes", tot["minutes"], "minutes"
    yield "total", summary["period"], "minutes_in_period", tot["minutes_in_period"], "minutes"
    yield "total", summary["period"], "coverage", tot["coverage"], "fraction"
    for row in summary["hour_of_day"]:
        yield "hour_of_day", f"{row['hour']:02d}", "mean", row["mean"], ln
        yield "hour_of_day", f"{row['hour']:02d}", "minutes", row["minutes"], "minutes"
    for name in ("busiest_hours", "quietest_hours"):
        for i, row in enumerate(summary[name], 1):
            yield name, str(i), f"hour {row['hour']:02d}", row["mean"], ln
    for name in ("busiest_days", "quietest_days"):
        for i, row in enumerate(summary[name], 1):
            yield name, str(i), row["date"], row["mean"], ln
    for row in summary["daily"]:
        yield "daily", row["date"], "mean", row["mean"], ln
        yield "daily", row["date"], "mean_n_ships", row["mean_n_ships"], "ships"
    units = {"distinct_mmsi": "ships", "max_n_ships_minute": "UTC", "ship_minutes": "ship-minutes",
             "n_no_length_ship_minutes": "ship-minutes", "n_no_interval_ship_minutes": "ship-minutes"}
    for k, v in summary["ships"].items():
        yield "ships", k, "", v, units.get(k, "ships")
    yield "total", summary["period"], "days_with_data", summary["days_with_data"], "days"
    yield "total", summary["period"], "days_in_period", summary["days_in_period"], "days"
    units = {"opened_minute": "UTC", "closed_minute": "UTC", "peak_minute": "UTC", "duration_minutes": "minutes",
             "peak_ln_deci": ln, "peak_percentile": "percent"}
    for a in summary["alerts"]:
        for k in ("rule", "state", "opened_minute", "closed_minute", "duration_minutes", "peak_minute",
                  "peak_ln_deci", "peak_percentile", "contributors"):
            yield "alerts", a["id"], k, a[k], units.get(k, "")
        yield "alerts", a["id"], "top_mmsi", " ".join(str(t["mmsi"]) for t in a["top"]), "MMSI"
    ing = summary["ingest"]
    if ing:
        for k in ("messages", "positions", "statics", "duplicates", "late", "rejected"):
            yield "ingest", k, "", ing[k], "messages"
        yield "ingest", "reject_rate", "", ing["reject_rate"], "fraction"
        for reason, n in ing["rejects_by_reason"].items():
            yield "ingest", "rejected", reason, n, "messages"
        for reason, n in ing.get("warnings_by_reason", {}).items():
            yield "ingest", "field_warning", reason, n, "messages"


def _of(n: int | None, total: int) -> str:
    """``n of total (share)`` for the ingest table; "–" when not counted."""
    if n is None:
        return "–"
    return f"{n} of {total} ({100 * n / total:.1f} %)" if total else str(n)


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def render_csv(summary: Mapping[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["area", "period", "section", "key", "sub", "value", "unit"])
    for section, key, sub, value, unit in _csv_rows(summary):
        w.writerow([summary["area"], summary["period"], section, key, sub, _fmt(value), unit])
    return buf.getvalue()


def _figure(width_in: float = 8.0, height_in: float = 4.2):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def chart_hourly(summary: Mapping[str, Any]):
    """Figure 20: mean ln DECI by local hour, the period's month(s) against the months before."""
    fig = _figure()
    ax = fig.add_subplot()
    profiles = summary["hour_of_day_by_month"]
    current = set(summary["months"])
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    ordered = sorted(profiles)
    for i, month in enumerate(ordered):
        prof = profiles[month]
        hours = sorted(prof)
        ys = [prof[h] for h in hours]
        if month in current and len(current) == 1:
            ax.plot(hours, ys, color="#c0392b", linewidth=2.6, marker="o", markersize=4, label=f"{month} (this report)", zorder=3)
        else:
            color = cmap(i / max(len(ordered) - 1, 1)) if len(current) > 1 else "0.55"
            style = "-" if len(current) > 1 else "--"
            ax.plot(hours, ys, style, color=color, linewidth=1.3, marker=".", label=month)
    ax.set_xlim(-0.5, 23.5)
    ax.set_xticks(range(0, 24, 2))
    ax.set_xlabel(f"hour of day ({summary['timezone']})")
    ax.set_ylabel(f"mean {LN_LABEL}")
    ax.set_title(f"{summary['area']}: mean ln DECI by hour of day, {summary['period']}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", ncols=2 if len(ordered) > 6 else 1)
    return fig


def chart_daily(summary: Mapping[str, Any]):
    """Figure 22 over the period: ln DECI and ships at the first minute of each hour, with daily means."""
    fig = _figure(9.0, 4.4)
    ax = fig.add_subplot()
    tz = ZoneInfo(summary["timezone"])
    t, ln_pts, ships_pts = _hour_series(summary["hour_points"], tz)
    dt, day_mean, day_ships = _day_series(summary)
    long_period = len(summary["months"]) > 1
    ax2 = ax.twinx()
    if long_period:   # a year: daily mean ships, hourly values faint
        ax2.fill_between(dt, day_ships, step="mid", color="#9ecae1", alpha=0.6,
                         linewidth=0, label="ships (daily mean n_ships)", zorder=1)
    else:
        ax2.fill_between(t, ships_pts, step="mid", color="#9ecae1", alpha=0.6, linewidth=0,
                         label="ships (n_ships)", zorder=1)
    ax2.set_ylim(bottom=0)
    ax2.set_ylabel("ships in the area (count)")
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    ax.plot(t, ln_pts, color="#c0392b", linewidth=0.5 if long_period else 0.9,
            alpha=0.45 if long_period else 1.0, marker="" if long_period else ".", markersize=2.5,
            label="ln DECI at the first minute of each hour")
    ax.plot(dt, day_mean, color="black", linewidth=1.8, marker="" if long_period else "o", markersize=3,
            label="daily mean ln DECI")
    first = datetime.fromisoformat(summary["months"][0] + "-01")
    last = datetime.fromisoformat(_month_name(_month_index(summary["months"][-1]) + 1) + "-01")
    ax.set_xlim(first, last)   # the whole period, whatever part of it has data
    ax.set_xlabel(f"local time ({summary['timezone']})")
    ax.set_ylabel(LN_LABEL)
    ax.set_title(f"{summary['area']}: ln DECI and ships, {summary['period']}")
    ax.grid(alpha=0.3)
    import matplotlib.dates as mdates

    locator = mdates.AutoDateLocator(maxticks=10)
    ax.xaxis.set_major_locator(locator)
    ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(locator))
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize="small", loc="upper left")
    return fig


def _hour_series(points: Sequence[Mapping[str, Any]], tz: ZoneInfo) -> tuple[list[datetime], list[float], list[float]]:
    """Local times, ln DECI and ships of the hour points, with a NaN point inside every gap of a whole hour or
    more with no stored minute (so that the lines break there)."""
    t: list[datetime] = []
    ln: list[float] = []
    ships: list[float] = []
    for p in points:
        at = datetime.fromisoformat(p["minute"]).astimezone(tz).replace(tzinfo=None)
        if t and at.replace(minute=0, second=0, microsecond=0) - t[-1].replace(minute=0, second=0, microsecond=0) > timedelta(hours=1):
            t.append(t[-1] + (at - t[-1]) / 2)
            ln.append(math.nan)
            ships.append(math.nan)
        t.append(at)
        ln.append(float(p["ln_deci"]))
        ships.append(float(p["n_ships"]))
    return t, ln, ships


def _day_series(summary: Mapping[str, Any]) -> tuple[list[datetime], list[float], list[float]]:
    """Noon of every local date of the period, its mean ln DECI and mean ships (NaN on a day with no minute)."""
    by_date = {d["date"]: d for d in summary["daily"]}
    dates: list[str] = []
    for m in summary["months"]:
        y, mo = int(m[:4]), int(m[5:])
        dates.extend(f"{m}-{d:02d}" for d in range(1, calendar.monthrange(y, mo)[1] + 1))
    noon = [datetime.fromisoformat(d) + timedelta(hours=12) for d in dates]
    mean = [float(by_date[d]["mean"]) if d in by_date else math.nan for d in dates]
    ships = [float(by_date[d]["mean_n_ships"]) if d in by_date else math.nan for d in dates]
    return noon, mean, ships


def chart_distribution(summary: Mapping[str, Any], ln_values: np.ndarray):
    """The distribution of the per-minute ln DECI of the period."""
    fig = _figure()
    ax = fig.add_subplot()
    bins = min(60, max(10, int(np.sqrt(len(ln_values)))))
    ax.hist(ln_values, bins=bins, color="#3182bd", edgecolor="white", linewidth=0.4)
    mean = summary["total"]["mean"]
    ax.axvline(mean, color="#c0392b", linewidth=1.6, label=f"mean {mean:.3f}")
    zero = int(np.count_nonzero(ln_values == 0.0))
    ax.set_xlabel(f"per-minute {LN_LABEL}")
    ax.set_ylabel("minutes (count)")
    ax.set_title(f"{summary['area']}: distribution of per-minute ln DECI, {summary['period']} "
                 f"({len(ln_values)} minutes, {zero} at DECI = 0)", fontsize="medium")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return fig


def _save(fig, out: Path, stem: str) -> str:
    """Write ``stem.png`` and ``stem.svg`` deterministically; return the SVG text for the HTML."""
    import matplotlib

    with matplotlib.rc_context({"svg.hashsalt": f"deci-{stem}", "svg.fonttype": "path"}):
        fig.savefig(out / f"{stem}.png", format="png", metadata={"Software": None})
        fig.set_layout_engine("none")   # the layout is settled: do not solve it again for the SVG
        buf = io.StringIO()
        fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    svg = buf.getvalue()
    (out / f"{stem}.svg").write_text(svg, encoding="utf-8")
    return svg


def _write_text(path: Path, text: str) -> None:
    path.write_text(text, encoding="utf-8")


def _num(v: Any, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return html.escape(str(v))


PAGE_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5rem auto;max-width:70rem;padding:0 1rem;color:#222;background:#fff}
h1{font-size:1.6rem;overflow-wrap:anywhere} p{overflow-wrap:break-word}
.scroll{overflow-x:auto;max-width:100%;margin:.5rem 0 1.2rem}
table{border-collapse:collapse} th,td{border:1px solid #ccc;padding:.25rem .6rem;text-align:right}
th{background:#f3f3f3} td:first-child{text-align:left} td.text{text-align:left;min-width:16rem}
figure{margin:1rem 0;max-width:100%} figure h3{font-size:1rem;margin:0 0 .3rem}
figure svg{display:block;width:100%;max-width:100%;height:auto}
.lead{font-size:1.05rem;line-height:1.45} .note{color:#555;font-size:.9rem}
.banner{border:2px solid #b7791f;background:#fff8e1;color:#5f370e;padding:.5rem .8rem;font-weight:600}
.caveat{border-left:4px solid #b7791f;padding:.3rem .8rem;background:#fffdf5}
.cols{display:flex;flex-wrap:wrap;gap:2rem} .cols>div{max-width:100%}
@media print{
@page{size:A4;margin:14mm 12mm}
body{max-width:none;margin:0;padding:0;color:#000;background:#fff;font-size:10pt}
.scroll{overflow:visible} table{font-size:8pt} th,td{padding:.1rem .3rem}
th,.banner,.caveat{background:#fff;color:#000}
h2,h3{break-after:avoid;page-break-after:avoid} tr{break-inside:avoid;page-break-inside:avoid}
figure{break-inside:avoid;page-break-inside:avoid} figure svg{max-height:230mm}
figcaption a{display:none} .cols{display:block}
}
"""
"""The stylesheet of every report page: screen, phone (tables scroll in their box, charts scale to the
width) and print (A4, no chart split across pages, no dark backgrounds)."""

INTRO_HTML = (
    '<p class="lead" id="what-is-deci">DECI, the Differential Entropy-based Compactness Index, measures how '
    "compact the traffic in a sea area is each minute: the closer the ships are to one another for their "
    "speed and size, the higher it is, and the higher the risk. "
    "It is shown as ln DECI, its natural logarithm, where each step of 1 means about 2.7 times the DECI; read "
    "a value against the same area's other minutes, since the usual range depends on the area.</p>"
)
"""The two plain sentences every report opens with (what DECI is, how to read ln DECI)."""

def thesis_note(tail: str) -> str:
    """The page's one reference to the thesis the method comes from, ending with ``tail``."""
    return (
        '<p class="note" id="method">Method: sections 3.2 and 3.4 of the doctoral thesis <i>Differential '
        f"entropy-based analysis of point clouds: novel applications and methods</i>; {html.escape(tail)}.</p>"
    )


THESIS_HTML = thesis_note("the monthly table and the hour-of-day chart follow its Table 10 and Figure 20")
"""The thesis reference of the single-area report (once per page)."""


def html_table(head: Iterable[str], rows: Iterable[Iterable[str]], *, text_columns: Iterable[int] = ()) -> str:
    """A table inside a box that scrolls sideways on a narrow screen; cells are HTML (escape them first)."""
    e = html.escape
    wide = set(text_columns)
    h = "".join(f"<th>{e(x)}</th>" for x in head)
    body = "".join(
        "<tr>" + "".join(f"<td class='text'>{c}</td>" if i in wide else f"<td>{c}</td>" for i, c in enumerate(r)) + "</tr>"
        for r in rows
    )
    return f"<div class='scroll'><table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table></div>"


def html_chart(stem: str, title: str, caption: str, svg: str, png_path: Path) -> str:
    """A chart as a figure: a title, the SVG inline, a caption with a base64 PNG download link."""
    e = html.escape
    body = re.sub(r"^<\?xml[^>]*>\s*(<!DOCTYPE[^>]*>\s*)?", "", svg)
    png = base64.b64encode(png_path.read_bytes()).decode("ascii")
    return (f"<figure id='chart-{e(stem)}'><h3>{e(title)}</h3>{body}<figcaption>{e(caption)} "
            f"<a download='{e(stem)}.png' href='data:image/png;base64,{png}'>PNG</a></figcaption></figure>")


def local_text(iso: str | None, timezone: str) -> str:
    """``2016-02-03 11:15 CET``: an ISO 8601 UTC minute on the area's wall clock (``–`` for None)."""
    if iso is None:
        return "–"
    t = datetime.fromisoformat(iso).astimezone(ZoneInfo(timezone))
    return f"{t:%Y-%m-%d %H:%M} {t.tzname()}"


def partial_banner(summary: Mapping[str, Any]) -> str:
    """The "partial: N of M minutes" banner of a period with fewer stored minutes than minutes ("" otherwise)."""
    if not summary["partial"]:
        return ""
    tot = summary["total"]
    return (
        f"<p class='banner' role='status' id='partial'>partial: {tot['minutes']:,} of {tot['minutes_in_period']:,} "
        f"minutes ({100 * tot['coverage']:.1f} %), on {summary['days_with_data']} of {summary['days_in_period']} days. "
        "Minutes with no ship in the area are not stored, and the feed may not have covered the whole period; "
        "the figures below are of the stored minutes only.</p>"
    )


def alerts_table(items: Sequence[Mapping[str, Any]], timezone: str, *, area_column: bool = False) -> str:
    """The alert episodes as a table (or a sentence when there is none)."""
    e = html.escape
    if not items:
        return "<p class='note'>No alert episode is stored for this period.</p>"
    head = (["area"] if area_column else []) + [
        f"opened ({timezone})" if not area_column else "opened (local)", "closed", "rule",
        "peak ln DECI", "peak percentile", "top contributors at the peak"]
    rows = []
    for a in items:
        tz = a.get("timezone", timezone)
        closed = "still open" if a["closed_minute"] is None else e(local_text(a["closed_minute"], tz))
        pct = "–" if a["peak_percentile"] is None else f"{a['peak_percentile']:.1f}"
        rows.append(([e(a["area"])] if area_column else []) + [
            e(local_text(a["opened_minute"], tz)), closed, e(a["rule"]), _num(a["peak_ln_deci"]), pct, e(a["contributors"])])
    return html_table(head, rows, text_columns=[len(head) - 1])


def render_html(summary: Mapping[str, Any], svgs: Mapping[str, str], png_paths: Mapping[str, Path]) -> str:
    """One self-contained page: tables, and the charts inline (SVG, with a base64 PNG fallback link)."""
    e = html.escape
    tot = summary["total"]
    table = html_table

    t10 = table(
        ["month", "max ln DECI", "min ln DECI", "mean ln DECI", "minutes covered"],
        [[e(r["month"]), _num(r["max"]), _num(r["min"]), _num(r["mean"]), str(r["minutes"])] for r in summary["table10"]]
        + ([["<b>period</b>", _num(tot["max"]), _num(tot["min"]), _num(tot["mean"]), str(tot["minutes"])]]
           if len(summary["table10"]) > 1 else []),
    )
    hod = table(
        ["hour (" + summary["timezone"] + ")", "mean ln DECI", "minutes"],
        [[f"{r['hour']:02d}:00", _num(r["mean"]), str(r["minutes"])] for r in summary["hour_of_day"]],
    )
    none = "–"
    busy_rows = []
    for i, (b, q) in enumerate(zip_longest(summary["busiest_hours"], summary["quietest_hours"])):
        busy_rows.append([f"hour #{i + 1}", f"{b['hour']:02d}:00" if b else none, _num(b["mean"]) if b else none,
                          f"{q['hour']:02d}:00" if q else none, _num(q["mean"]) if q else none])
    for i, (b, q) in enumerate(zip_longest(summary["busiest_days"], summary["quietest_days"])):
        busy_rows.append([f"day #{i + 1}", e(b["date"]) if b else none, _num(b["mean"]) if b else none,
                          e(q["date"]) if q else none, _num(q["mean"]) if q else none])
    busy = table(["", "busiest", "mean ln DECI", "quietest", "mean ln DECI"], busy_rows)
    if summary["days_with_data"] == 1:
        busy += "<p class='note'>Only one day has data: it is the busiest day, and there is no quietest day.</p>"
    s = summary["ships"]
    ships = table(
        ["mean ships per minute", "max ships in a minute", "mean moving ships", "distinct MMSIs"],
        [[_num(s["mean_n_ships"], 1), f"{s['max_n_ships']} ({e(s['max_n_ships_minute'])})",
          _num(s["mean_n_moving"], 1), _num(s["distinct_mmsi"])]],
    )
    ing = summary["ingest"]
    if ing:
        reasons = ", ".join(f"{e(k)}: {v}" for k, v in ing["rejects_by_reason"].items()) or "none"
        rate = "–" if ing["reject_rate"] is None else f"{100 * ing['reject_rate']:.2f} %"
        ingest = table(
            ["messages", "positions", "statics", "duplicates", "late", "rejected", "reject rate", "rejects by reason",
             "field warnings", "ship-minutes without length", "without interval"],
            [[str(ing["messages"]), str(ing["positions"]), str(ing["statics"]), str(ing["duplicates"]),
              str(ing["late"]), str(ing["rejected"]), rate, reasons,
              ", ".join(f"{e(k)}: {v}" for k, v in ing.get("warnings_by_reason", {}).items()) or "none",
              _of(s["n_no_length_ship_minutes"], s["ship_minutes"]),
              _of(s["n_no_interval_ship_minutes"], s["ship_minutes"])]],
        ) + f"<p class='note'>Sources: {e(', '.join(ing['sources']) or 'none')} (all sources feeding the store, not only this area).</p>"
    else:
        ingest = "<p class='note'>No ingest statistics are stored for this period.</p>"
    alerts = alerts_table(summary["alerts"], summary["timezone"])
    missing = summary["missing_days"]
    gaps = (f" {len(missing)} of {summary['days_in_period']} days have no stored minute; they are gaps in the chart."
            if missing else "")

    def chart(stem: str, title: str, caption: str) -> str:
        return html_chart(stem, title, caption, svgs[stem], png_paths[stem])

    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>DECI report {e(summary['area'])} {e(summary['period'])}</title>
<style>{PAGE_CSS}</style></head><body>
<h1>DECI report: {e(summary['area'])}, {e(summary['period'])}</h1>
{INTRO_HTML}
{partial_banner(summary)}
<p>Minutes {e(summary['first_minute'])} to {e(summary['last_minute'])} (UTC);
months, days and hours in {e(summary['timezone'])}; coordinates: {e(summary['coord_mode'])};
position noise σ: {summary.get('position_noise_m', 0.0):g} m{' (off)' if not summary.get('position_noise_m') else ''}.
{tot['minutes']} of {tot['minutes_in_period']} minutes covered ({100 * tot['coverage']:.1f} %).</p>
<p class="note">ln DECI is the natural logarithm of the per-minute DECI; a minute with DECI = 0 counts as 0.
Means are means of ln DECI over the stored minutes (minutes with no ship have no row).
ln of the period's mean DECI (linear scale): {_num(tot['ln_of_mean_deci'])}.</p>
{THESIS_HTML}
<h2>Monthly ln DECI</h2>{t10}
<h2>Alert episodes</h2>{alerts}
<h2>Busiest and quietest</h2>{busy}
<h2>Ships</h2>{ships}
<h2>Ingest quality</h2>{ingest}
<h2>Charts</h2>
{chart('hourly_profile', 'Mean ln DECI by hour of day', 'Mean ln DECI by local hour of day, this period against the months before.')}
{chart('daily_trend', 'ln DECI and ships over the period', 'ln DECI and ship count at the first minute of each hour, with the daily mean, over the whole period.' + gaps)}
{chart('distribution', 'Distribution of per-minute ln DECI', 'Distribution of per-minute ln DECI.')}
<div class="cols"><div><h2>Hour of day</h2>{hod}</div></div>
</body></html>
"""


def write_report(data: ReportData, out_dir: str | Path) -> dict[str, Any]:
    """Write every file of :data:`REPORT_FILES` into ``out_dir`` and return the summary.

    Raises
    ------
    NoData
        When the period has no stored minute (nothing is written).
    """
    summary = summarise(data)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _write_text(out / "report.json", json.dumps(summary, indent=2, sort_keys=False, allow_nan=False) + "\n")
    _write_text(out / "report.csv", render_csv(summary))
    charts = {
        "hourly_profile": chart_hourly(summary),
        "daily_trend": chart_daily(summary),
        "distribution": chart_distribution(summary, data.minutes["ln_deci"].to_numpy()),
    }
    svgs = {stem: _save(fig, out, stem) for stem, fig in charts.items()}
    pngs = {stem: out / f"{stem}.png" for stem in charts}
    _write_text(out / "report.html", render_html(summary, svgs, pngs))
    return summary


def output_dir(template: str, *, area: str, period: Period) -> Path:
    """``--out`` with ``{area}`` and ``{period}`` filled in (so one schedule line serves every month)."""
    try:
        return Path(template.format(area=area, period=period.label))
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError(f"--out: {template!r} may only use the placeholders {{area}} and {{period}} ({exc})") from None


def today_utc() -> date:
    return datetime.now(UTC).date()
