"""The comparison report of every configured area over one period: where the traffic is most often risky.

The thesis's motive for the index is where to spend on vessel traffic
services; this report answers it for the configured areas of one month (or a
year), each in its own time zone:

* the areas **ranked by their minutes at elevated or high level**: each
  stored minute's level is its :mod:`service.risk.context` (computed with
  :func:`service.risk.context.context_frame` over the area's stored minutes,
  the ``baseline_days`` before the period included, with the area's own
  context settings). A level is relative to the area's own baseline, so this
  ranking compares areas of any size;
* the areas **ranked by mean ln DECI** of their stored minutes. Raw ln DECI
  depends on an area's extent (:data:`EXTENT_CAVEAT`, stated on the page), so
  only areas of similar extent compare by value; each area's bounding-box
  extent in km² stands beside it;
* the period's **alert episodes** of each area (the ``alerts`` table);
* **one chart** of the areas' hour-of-day profiles side by side, one panel
  per area on its own ln DECI scale.

:func:`write_comparison` renders it as ``report.json``, ``report.csv``,
``hourly_profiles.png``/``.svg`` and a self-contained ``report.html`` with the
stylesheet of the single-area report (:data:`service.reports.PAGE_CSS`:
phone and print). As there, the output is a pure function of the stored rows.
"""

from __future__ import annotations

import csv
import html
import io
import json
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ingest.units import EARTH_RADIUS_M
from service import reports
from service.reports import NoData, Period

ALL_AREAS = "all-areas"
"""What ``{area}`` of ``--out`` becomes for the comparison report (``reports/all-areas/2016-02``)."""

COMPARISON_FILES = ("report.json", "report.csv", "hourly_profiles.png", "hourly_profiles.svg", "report.html")
"""Every file :func:`write_comparison` writes (and overwrites) in the output directory."""

EXTENT_CAVEAT = (
    "Raw ln DECI depends on an area's extent: the same southern California traffic gives ln DECI 19 to 21 "
    "in the box [-118.5, 33.5, -117.9, 33.9] and 0.1 to 2.8 in the default, much larger socal box "
    "[-121.5, 32.0, -117.0, 34.6]. So only areas of similar extent compare by value; the minutes at elevated "
    "or high level compare any areas, because each area's level is against its own usual range."
)
"""The caveat the comparison page states (measured on the simpleais log of 2016-01-10)."""

LEVELS = ("high", "elevated", "normal", "unknown")


def bbox_extent_km2(bbox: Sequence[float], *, earth_radius_m: float = EARTH_RADIUS_M) -> float:
    """Area in km² of the lon/lat rectangle ``[lon_min, lat_min, lon_max, lat_max]`` on a sphere.

    ``R² · Δλ · (sin φ_max − sin φ_min)``, with ``Δλ`` in radians.

    >>> round(bbox_extent_km2([0.0, -90.0, 360.0 / 2, 90.0]) / bbox_extent_km2([-180.0, -90.0, 180.0, 90.0]), 6)
    0.5
    """
    lon0, lat0, lon1, lat1 = (float(v) for v in bbox)
    r_km = earth_radius_m / 1000.0
    return r_km**2 * math.radians(lon1 - lon0) * (math.sin(math.radians(lat1)) - math.sin(math.radians(lat0)))


def area_bbox(settings: Any, area: Any) -> tuple[float, float, float, float]:
    """The configured bbox of an area, or the bounding box of its GeoJSON polygons."""
    if area.bbox is not None:
        lon0, lat0, lon1, lat1 = area.bbox
        return float(lon0), float(lat0), float(lon1), float(lat1)
    from ingest.areas import Area

    built = Area.from_geojson(settings.geojson_path(area), name=area.name, timezone=area.timezone)
    return built.bbox


# --------------------------------------------------------------------------- the data


@dataclass
class AreaPeriod:
    """One area's stored minutes of the period with their context, and its alert episodes.

    Attributes
    ----------
    minutes : DataFrame
        ``minute`` (UTC), ``ln_deci``, ``level``, ``percentile``: the stored
        minutes of the period, sorted.
    alerts : list of dict
        ``alerts`` rows overlapping the period, oldest first.
    """

    area: str
    timezone: str
    bbox: tuple[float, float, float, float]
    minutes_in_period: int
    minutes: pd.DataFrame
    alerts: list[dict[str, Any]] = field(default_factory=list)


def _period_minutes(period: Period, timezone: str) -> int:
    start, end = period.utc_bounds(timezone)
    return int((end - start) / timedelta(minutes=1))


def area_period(
    history: pd.DataFrame,
    *,
    area: str,
    timezone: str,
    bbox: Sequence[float],
    period: Period,
    params: Any,
    alerts: Iterable[Mapping[str, Any]] = (),
) -> AreaPeriod:
    """An :class:`AreaPeriod` from the area's stored ``minute, ln_deci`` rows (the baseline before the period
    included; rows after it are ignored), with :func:`service.risk.context.context_frame` and ``params``
    (:class:`service.risk.context.ContextParams`)."""
    from service.risk.context import context_frame

    start, end = period.utc_bounds(timezone)
    frame = pd.DataFrame(
        {
            "minute": pd.to_datetime(history["minute"], utc=True),
            "ln_deci": history["ln_deci"].astype("float64"),
        }
    )
    frame = frame[frame["minute"] < end].sort_values("minute", kind="stable").reset_index(drop=True)
    ctx = context_frame(frame, timezone, params, since=pd.Timestamp(start))
    month = frame[frame["minute"] >= start].reset_index(drop=True)
    month["level"] = ctx["level"].to_numpy()
    month["percentile"] = ctx["percentile"].to_numpy()
    return AreaPeriod(
        area=area,
        timezone=timezone,
        bbox=(float(bbox[0]), float(bbox[1]), float(bbox[2]), float(bbox[3])),
        minutes_in_period=_period_minutes(period, timezone),
        minutes=month,
        alerts=[dict(a) for a in alerts],
    )


def areas_from_store(settings: Any, period: Period, areas: Sequence[str] | None = None) -> list[AreaPeriod]:
    """:func:`area_period` of every configured area (or of ``areas``), read from the store.

    Each area's minutes from ``baseline_days`` before the period's start (in the
    area's time zone) to its end (:meth:`service.store.read.Reader.minute_values`),
    and the alerts overlapping the period (:meth:`~service.store.read.Reader.alerts_overlapping`).

    Raises
    ------
    NoData
        When there is no store.
    """
    from service.risk.context import ContextParams

    names = list(areas) if areas is not None else [a.name for a in settings.areas]
    out: list[AreaPeriod] = []
    with reports._reader(settings) as reader:
        stored = reader.has_store()
        for name in names:
            a = settings.area(name)
            params = ContextParams.from_settings(settings, name)
            start, end = period.utc_bounds(a.timezone)
            if stored:
                t, v = reader.minute_values(name, start - timedelta(days=params.baseline_days), end)
                alerts = reader.alerts_overlapping(name, start, end)
            else:
                t, v, alerts = [], [], []
            history = pd.DataFrame({"minute": pd.to_datetime(pd.Series(t, dtype=object), utc=True),
                                    "ln_deci": pd.Series(v, dtype="float64")})
            out.append(area_period(history, area=name, timezone=a.timezone, bbox=area_bbox(settings, a),
                                   period=period, params=params, alerts=alerts))
    return out


# --------------------------------------------------------------------------- the numbers


def _f(x: Any) -> float | None:
    if x is None:
        return None
    v = float(x)
    return None if math.isnan(v) else v


def area_summary(ap: AreaPeriod) -> dict[str, Any]:
    """One area's figures of the period (an item of ``areas`` in ``report.json``)."""
    m = ap.minutes
    counts = {lv: int((m["level"] == lv).sum()) for lv in LEVELS}
    ln = m["ln_deci"].to_numpy(dtype=np.float64)
    local = pd.DatetimeIndex(m["minute"]).tz_convert(ap.timezone) if len(m) else pd.DatetimeIndex([])
    by_hour = (
        pd.DataFrame({"hour": np.asarray(local.hour, dtype=np.int64), "ln_deci": ln})
        .groupby("hour")["ln_deci"].agg(["mean", "size"])
    )
    return {
        "area": ap.area,
        "timezone": ap.timezone,
        "bbox": list(ap.bbox),
        "extent_km2": bbox_extent_km2(ap.bbox),
        "minutes": len(m),
        "minutes_in_period": ap.minutes_in_period,
        "coverage": len(m) / ap.minutes_in_period,
        "partial": len(m) < ap.minutes_in_period,
        "mean": float(ln.mean()) if len(ln) else None,
        "max": float(ln.max()) if len(ln) else None,
        "min": float(ln.min()) if len(ln) else None,
        "levels": counts,
        "elevated_or_high": counts["elevated"] + counts["high"],
        "elevated_or_high_share": (counts["elevated"] + counts["high"]) / len(m) if len(m) else None,
        "hour_of_day": [
            {"hour": int(h), "mean": float(r["mean"]), "minutes": int(r["size"])} for h, r in by_hour.iterrows()
        ],
        "alerts": [reports.alert_item(a) | {"area": ap.area, "timezone": ap.timezone} for a in ap.alerts],
    }


def rank_by_level(items: Sequence[Mapping[str, Any]]) -> list[str]:
    """Areas by minutes at elevated or high level, most first (then by high minutes, then by name);
    areas with no stored minute last, by name."""
    have = [a for a in items if a["minutes"]]
    none = sorted(a["area"] for a in items if not a["minutes"])
    ranked = sorted(have, key=lambda a: (-a["elevated_or_high"], -a["levels"]["high"], a["area"]))
    return [a["area"] for a in ranked] + none


def rank_by_mean(items: Sequence[Mapping[str, Any]]) -> list[str]:
    """Areas by mean ln DECI, highest first (then by name); areas with no stored minute last, by name."""
    have = [a for a in items if a["minutes"]]
    none = sorted(a["area"] for a in items if not a["minutes"])
    return [a["area"] for a in sorted(have, key=lambda a: (-a["mean"], a["area"]))] + none


def summarise_areas(periods: Sequence[AreaPeriod], period: Period) -> dict[str, Any]:
    """The comparison's numbers as one JSON-ready dict (what ``report.json`` holds).

    Raises
    ------
    NoData
        When no area has a stored minute in the period.
    """
    items = [area_summary(ap) for ap in periods]
    if not any(a["minutes"] for a in items):
        raise NoData(
            f"no area has stored minutes in {period.label}; nothing to compare. Check the period, "
            "or run the worker/backfill first",
            details={"period": period.label, "areas": [a["area"] for a in items]},
        )
    by_level = rank_by_level(items)
    by_mean = rank_by_mean(items)
    for a in items:
        a["rank_by_level"] = by_level.index(a["area"]) + 1 if a["minutes"] else None
        a["rank_by_mean"] = by_mean.index(a["area"]) + 1 if a["minutes"] else None
    return {
        "period": period.label,
        "months": period.months,
        "scale": "ln DECI: natural log of the per-minute DECI; a minute with DECI = 0 counts as 0",
        "levels": "each stored minute's level against its area's own baseline (service.risk.context)",
        "caveat": EXTENT_CAVEAT,
        "ranking_by_level": by_level,
        "ranking_by_mean": by_mean,
        "areas": items,
    }


# --------------------------------------------------------------------------- rendering


def _csv_rows(summary: Mapping[str, Any]) -> Iterator[tuple[str, str, str, str, Any, str]]:
    """``area, section, key, sub, value, unit`` rows of report.csv."""
    ln = "ln DECI"
    for a in summary["areas"]:
        name = a["area"]
        yield name, "ranking", "by_level", "", a["rank_by_level"], "rank"
        yield name, "ranking", "by_mean", "", a["rank_by_mean"], "rank"
        for lv in LEVELS:
            yield name, "levels", lv, "", a["levels"][lv], "minutes"
        yield name, "levels", "elevated_or_high", "", a["elevated_or_high"], "minutes"
        yield name, "levels", "elevated_or_high_share", "", a["elevated_or_high_share"], "fraction"
        for k in ("mean", "max", "min"):
            yield name, "ln_deci", k, "", a[k], ln
        yield name, "coverage", "minutes", "", a["minutes"], "minutes"
        yield name, "coverage", "minutes_in_period", "", a["minutes_in_period"], "minutes"
        yield name, "extent", "bbox_km2", "", a["extent_km2"], "km2"
        for r in a["hour_of_day"]:
            yield name, "hour_of_day", f"{r['hour']:02d}", "mean", r["mean"], ln
            yield name, "hour_of_day", f"{r['hour']:02d}", "minutes", r["minutes"], "minutes"
        for al in a["alerts"]:
            for k in ("rule", "state", "opened_minute", "closed_minute", "peak_minute", "peak_ln_deci",
                      "peak_percentile", "contributors"):
                unit = {"peak_ln_deci": ln, "peak_percentile": "percent"}.get(k, "UTC" if k.endswith("minute") else "")
                yield name, "alerts", al["id"], k, al[k], unit


def render_csv(summary: Mapping[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["period", "area", "section", "key", "sub", "value", "unit"])
    for area, section, key, sub, value, unit in _csv_rows(summary):
        w.writerow([summary["period"], area, section, key, sub, reports._fmt(value), unit])
    return buf.getvalue()


def chart_profiles(summary: Mapping[str, Any]):
    """The areas' hour-of-day profiles side by side: one panel per area (its own ln DECI scale), shared hours."""
    items = summary["areas"]
    n = len(items)
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig = reports._figure(min(2.6 * cols + 1.2, 11.0), 2.6 * rows + 0.8)
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= n:
            ax.set_visible(False)
            continue
        a = items[i]
        hours = [r["hour"] for r in a["hour_of_day"]]
        means = [r["mean"] for r in a["hour_of_day"]]
        if hours:
            ax.plot(hours, means, color="#c0392b", linewidth=1.6, marker="o", markersize=3)
        else:
            ax.text(0.5, 0.5, "no stored minute", ha="center", va="center", transform=ax.transAxes, color="0.4")
        ax.set_title(f"{a['area']} ({a['timezone']})", fontsize="small")
        ax.set_xlim(-0.5, 23.5)
        ax.set_xticks(range(0, 24, 6))
        ax.grid(alpha=0.3)
        if i % cols == 0:
            ax.set_ylabel("mean ln DECI", fontsize="small")
        if i // cols == rows - 1 or i + cols >= n:
            ax.set_xlabel("local hour of day", fontsize="small")
    fig.suptitle(f"Mean ln DECI by local hour of day, {summary['period']} (each area on its own scale)",
                 fontsize="medium")
    return fig


def render_html(summary: Mapping[str, Any], svg: str, png_path: Path) -> str:
    """The comparison page: both rankings, the caveat, the alert episodes per area and the profiles chart."""
    e = html.escape
    num = reports._num
    items = {a["area"]: a for a in summary["areas"]}

    def pct(x: float | None) -> str:
        return "–" if x is None else f"{100 * x:.1f} %"

    level_rows = [
        [str(a["rank_by_level"] or "–"), e(a["area"]), str(a["levels"]["high"]), str(a["levels"]["elevated"]),
         str(a["elevated_or_high"]), pct(a["elevated_or_high_share"]), str(a["levels"]["unknown"]),
         f"{a['minutes']:,} of {a['minutes_in_period']:,}"]
        for a in (items[n] for n in summary["ranking_by_level"])
    ]
    by_level = reports.html_table(
        ["rank", "area", "minutes high", "minutes elevated", "elevated or high", "share of stored minutes",
         "unknown (baseline too short)", "stored minutes"], level_rows)
    mean_rows = [
        [str(a["rank_by_mean"] or "–"), e(a["area"]), num(a["mean"]), num(a["max"]), f"{a['extent_km2']:,.0f}",
         e(", ".join(f"{v:g}" for v in a["bbox"]))]
        for a in (items[n] for n in summary["ranking_by_mean"])
    ]
    by_mean = reports.html_table(
        ["rank", "area", "mean ln DECI", "max ln DECI", "extent (bounding box, km²)", "bbox"], mean_rows)
    partial = [a for a in summary["areas"] if a["partial"]]
    banner = ""
    if partial:
        listed = "; ".join(f"{e(a['area'])} {a['minutes']:,} of {a['minutes_in_period']:,} minutes" for a in partial)
        banner = (f"<p class='banner' role='status' id='partial'>partial: {listed}. Minutes with no ship in an area "
                  "are not stored; the figures are of the stored minutes only.</p>")
    alerts = "".join(
        f"<h3>{e(a['area'])}</h3>" + reports.alerts_table(a["alerts"], a["timezone"]) for a in summary["areas"]
    )
    chart = reports.html_chart(
        "hourly_profiles", "Hour-of-day profiles, side by side",
        "Mean ln DECI by local hour of day of each area; each panel has its own scale, as raw values "
        "compare only between areas of similar extent.", svg, png_path)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>DECI comparison of the areas {e(summary['period'])}</title>
<style>{reports.PAGE_CSS}</style></head><body>
<h1>DECI comparison of the areas, {e(summary['period'])}</h1>
{reports.INTRO_HTML}
{banner}
<p class="note">Each area's minutes, months and hours are in its own time zone. The level of a minute
(normal, elevated, high; unknown while the baseline is too short) is its percentile among the same area's
minutes at the same local hour of the days before, so the first ranking compares areas of any size.</p>
<p class="caveat" id="extent-caveat">{e(EXTENT_CAVEAT)}</p>
{reports.thesis_note("comparing areas shows where vessel traffic services are needed most, its motive for the index")}
<h2>Ranked by minutes at elevated or high level</h2>{by_level}
<h2>Ranked by mean ln DECI</h2>{by_mean}
<h2>Alert episodes</h2>{alerts}
<h2>Chart</h2>
{chart}
</body></html>
"""


def write_comparison(periods: Sequence[AreaPeriod], period: Period, out_dir: str | Path) -> dict[str, Any]:
    """Write every file of :data:`COMPARISON_FILES` into ``out_dir`` and return the summary.

    Raises
    ------
    NoData
        When no area has a stored minute in the period (nothing is written).
    """
    summary = summarise_areas(periods, period)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    reports._write_text(out / "report.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    reports._write_text(out / "report.csv", render_csv(summary))
    svg = reports._save(chart_profiles(summary), out, "hourly_profiles")
    reports._write_text(out / "report.html", render_html(summary, svg, out / "hourly_profiles.png"))
    return summary


def output_dir(template: str, *, period: Period, settings: Any) -> Path:
    """``--out`` with ``{area}`` = :data:`ALL_AREAS` and ``{period}`` filled in.

    Raises
    ------
    InputError
        When an area is itself called :data:`ALL_AREAS` and ``{area}`` is in the
        template (the two reports would share a folder): pass another ``--out``.
    """
    from ingest.errors import InputError

    if "{area}" in template and any(a.name == ALL_AREAS for a in settings.areas):
        raise InputError(
            f"--out: an area is called {ALL_AREAS!r}, so {template!r} would put the comparison in its folder; "
            "give --out without {area}"
        )
    return reports.output_dir(template, area=ALL_AREAS, period=period)
