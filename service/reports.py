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
* the busiest and quietest hours of the day and days, ship counts, and the
  ingest quality figures of the ``ingest_stats`` table.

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
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import UTC, date, datetime, timedelta
from pathlib import Path
from typing import Any, Literal
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd

from ingest.errors import InputError, NotFound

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
    ingest: dict[str, Any] | None = None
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
    ships: pd.DataFrame | None = None,
    ingest_stats: pd.DataFrame | None = None,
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
        period=period,
        monthly=monthly,
        hourly=hourly,
        hour_points=hour_points,
        minutes=in_period,
        distinct_mmsi=distinct,
        ingest=summarise_ingest(ingest_stats) if ingest_stats is not None else None,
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
    return data_from_rows(
        minutes,
        area=area,
        timezone=a.timezone,
        period=period,
        coord_mode=settings.coord_mode_of(a),
        ships=ships if len(ships) else None,
        ingest_stats=stats,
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
        period=period,
        monthly=_typed(pd.DataFrame(monthly, columns=["month", "max", "min", "mean", "minutes"]), {"minutes": "int64"}),
        hourly=_typed(pd.DataFrame(hourly, columns=["month", "hour", "mean", "minutes"]),
                      {"hour": "int64", "minutes": "int64"}),
        hour_points=_typed(hour_points, {"hour": "int64", "n_ships": "int64"}),
        minutes=minutes,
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
        period=period,
        monthly=_typed(monthly, {"minutes": "int64"}),
        hourly=_typed(hourly, {"hour": "int64", "minutes": "int64"}),
        hour_points=_typed(hour_points, {"hour": "int64", "n_ships": "int64"}),
        minutes=minutes,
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

    def top(frame: pd.DataFrame, key: str, label: str, largest: bool) -> list[dict]:
        ordered = frame.sort_values([key, label], ascending=[not largest, True], kind="stable").head(TOP_N)
        return [
            {label: (int(r[label]) if label == "hour" else r[label]), "mean": float(r[key]), "minutes": int(r["minutes"])}
            for _, r in ordered.iterrows()
        ]

    hours_frame = by_hour.reset_index()[["hour", "mean", "minutes"]]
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
        "scale": "ln DECI: natural log of the per-minute DECI; a minute with DECI = 0 counts as 0",
        "first_minute": _iso(m["minute"].iloc[0].to_pydatetime()),
        "last_minute": _iso(m["minute"].iloc[-1].to_pydatetime()),
        "table10": table10,
        "total": total,
        "hour_of_day": hour_of_day,
        "hour_of_day_by_month": profiles,
        "busiest_hours": top(hours_frame, "mean", "hour", True),
        "quietest_hours": top(hours_frame, "mean", "hour", False),
        "busiest_days": top(days, "mean", "date", True),
        "quietest_days": top(days, "mean", "date", False),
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
    pts = summary["hour_points"]
    t = [datetime.fromisoformat(p["minute"]).astimezone(tz).replace(tzinfo=None) for p in pts]
    days = summary["daily"]
    dt = [datetime.fromisoformat(d["date"]) + timedelta(hours=12) for d in days]
    long_period = len(summary["months"]) > 1
    ax2 = ax.twinx()
    if long_period:   # a year: daily mean ships, hourly values faint
        ax2.fill_between(dt, [d["mean_n_ships"] for d in days], step="mid", color="#9ecae1", alpha=0.6,
                         linewidth=0, label="ships (daily mean n_ships)", zorder=1)
    else:
        ax2.fill_between(t, [p["n_ships"] for p in pts], step="mid", color="#9ecae1", alpha=0.6, linewidth=0,
                         label="ships (n_ships)", zorder=1)
    ax2.set_ylim(bottom=0)
    ax2.set_ylabel("ships in the area (count)")
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    ax.plot(t, [p["ln_deci"] for p in pts], color="#c0392b", linewidth=0.5 if long_period else 0.9,
            alpha=0.45 if long_period else 1.0, marker="" if long_period else ".", markersize=2.5,
            label="ln DECI at the first minute of each hour")
    ax.plot(dt, [d["mean"] for d in days], color="black", linewidth=1.8, label="daily mean ln DECI")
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


def render_html(summary: Mapping[str, Any], svgs: Mapping[str, str], png_paths: Mapping[str, Path]) -> str:
    """One self-contained page: tables, and the charts inline (SVG, with a base64 PNG fallback link)."""
    e = html.escape
    tot = summary["total"]

    def table(head: list[str], rows: Iterable[list[str]]) -> str:
        h = "".join(f"<th>{e(x)}</th>" for x in head)
        body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
        return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"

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
    busy = table(
        ["", "busiest", "mean ln DECI", "quietest", "mean ln DECI"],
        [[f"hour #{i + 1}", f"{b['hour']:02d}:00", _num(b["mean"]), f"{q['hour']:02d}:00", _num(q["mean"])]
         for i, (b, q) in enumerate(zip(summary["busiest_hours"], summary["quietest_hours"], strict=False))]
        + [[f"day #{i + 1}", e(b["date"]), _num(b["mean"]), e(q["date"]), _num(q["mean"])]
           for i, (b, q) in enumerate(zip(summary["busiest_days"], summary["quietest_days"], strict=False))],
    )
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

    def chart(stem: str, caption: str) -> str:
        svg = re.sub(r"^<\?xml[^>]*>\s*(<!DOCTYPE[^>]*>\s*)?", "", svgs[stem])
        png = base64.b64encode(png_paths[stem].read_bytes()).decode("ascii")
        return (f"<figure>{svg}<figcaption>{e(caption)} "
                f"<a download='{stem}.png' href='data:image/png;base64,{png}'>PNG</a></figcaption></figure>")

    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>DECI report {e(summary['area'])} {e(summary['period'])}</title>
<style>
body{{font-family:system-ui,sans-serif;margin:1.5rem auto;max-width:70rem;padding:0 1rem;color:#222}}
table{{border-collapse:collapse;margin:.5rem 0 1.2rem}} th,td{{border:1px solid #ccc;padding:.25rem .6rem;text-align:right}}
th{{background:#f3f3f3}} td:first-child{{text-align:left}} figure{{margin:1rem 0}} figure svg{{max-width:100%;height:auto}}
.note{{color:#555;font-size:.9rem}} .cols{{display:flex;flex-wrap:wrap;gap:2rem}}
</style></head><body>
<h1>DECI report: {e(summary['area'])}, {e(summary['period'])}</h1>
<p>Minutes {e(summary['first_minute'])} to {e(summary['last_minute'])} (UTC);
months, days and hours in {e(summary['timezone'])}; coordinates: {e(summary['coord_mode'])}.
{tot['minutes']} of {tot['minutes_in_period']} minutes covered ({100 * tot['coverage']:.1f} %).</p>
<p class="note">ln DECI is the natural logarithm of the per-minute DECI; a minute with DECI = 0 counts as 0.
Means are means of ln DECI over the stored minutes (minutes with no ship have no row).
ln of the period's mean DECI (linear scale): {_num(tot['ln_of_mean_deci'])}.</p>
<h2>Monthly ln DECI (Table 10)</h2>{t10}
<h2>Busiest and quietest</h2>{busy}
<h2>Ships</h2>{ships}
<h2>Ingest quality</h2>{ingest}
<h2>Charts</h2>
{chart('hourly_profile', 'Mean ln DECI by hour of day (Figure 20).')}
{chart('daily_trend', 'ln DECI and ship count at the first minute of each hour, with the daily mean (Figure 22).')}
{chart('distribution', 'Distribution of per-minute ln DECI.')}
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
